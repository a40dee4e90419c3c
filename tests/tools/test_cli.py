"""sgetaichi.cli.run_main: expected errors are one line with exit 2, bugs keep their traceback."""
import pytest

from sgetaichi import cli
from sgetaichi.config import ConfigError
from sgetaichi.data.errors import DatasetError


def run(main, argv=(), **kw):
    with pytest.raises(SystemExit) as info:
        cli.run_main(main, list(argv), prog="tool.py", **kw)
    return info.value.code


@pytest.fixture(autouse=True)
def no_notes():
    cli._failure_notes.clear()
    yield
    cli._failure_notes.clear()


def test_project_errors_are_one_line_with_status_2(capsys):
    def bad_dataset(argv):
        raise DatasetError("data/x/gts/a.npz: missing key 'semantics'\n  (second line)")

    assert run(bad_dataset) == 2
    err = capsys.readouterr().err
    assert err == "tool.py: error: data/x/gts/a.npz: missing key 'semantics' (second line)\n"

    def bad_config(argv):
        raise ConfigError("unknown key 'train.lrr'")

    assert run(bad_config) == 2
    assert "unknown key 'train.lrr'" in capsys.readouterr().err


def test_engine_value_error_is_expected_but_a_library_one_is_a_bug(capsys):
    import engine

    def bad_arch(argv):
        engine.init("tpu")

    assert run(bad_arch) == 2
    err = capsys.readouterr().err
    assert "arch must be one of" in err and "Traceback" not in err

    def numpy_bug(argv):
        import numpy as np

        np.zeros(3) + np.zeros(4)   # a ValueError raised by numpy, not by a check of ours

    assert run(numpy_bug) == 1
    assert "Traceback" in capsys.readouterr().err


def test_bugs_and_debug_keep_the_traceback(capsys):
    def bug(argv):
        return 1 / 0

    assert run(bug) == 1
    assert "ZeroDivisionError" in capsys.readouterr().err

    seen = []

    def bad(argv):
        seen.append(argv)
        raise DatasetError("broken.json")

    assert run(bad, ["a", "--debug", "b"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "broken.json" in err
    assert seen == [["a", "b"]]       # main never sees --debug


def test_missing_file_oserror_and_command_error(capsys, tmp_path):
    def opens(argv):
        open(tmp_path / "nope.txt")

    assert run(opens) == 2
    assert capsys.readouterr().err.strip() == f"tool.py: error: {tmp_path / 'nope.txt'}: No such file or directory"

    def refuses(argv):
        raise cli.CommandError("out/ is not empty")

    assert run(refuses) == 2


def test_exit_status_and_failure_notes(capsys):
    assert run(lambda argv: 3) == 3
    assert run(lambda argv: "a path") == 0

    def partial(argv):
        cli.on_failure(lambda: "wrote 2 of 5 predictions to preds/")
        raise DatasetError("img.jpg: truncated")

    assert run(partial) == 2
    assert capsys.readouterr().err.splitlines() == ["tool.py: error: img.jpg: truncated",
                                                    "wrote 2 of 5 predictions to preds/"]

    def interrupted(argv):
        raise KeyboardInterrupt

    assert run(interrupted) == 130
    assert capsys.readouterr().err == "tool.py: interrupted\n"


def test_debug_flag_is_documented():
    import argparse

    p = argparse.ArgumentParser()
    cli.add_debug_flag(p)
    assert "--debug" in p.format_help()


def test_require_at_least_names_the_first_option_below_its_bound():
    from types import SimpleNamespace

    args = SimpleNamespace(iters=3, batch_size=0, save_every=-1, frames=None)
    cli.require_at_least(args, 0, "iters", "batch_size", "frames")   # None: an unset optional passes
    with pytest.raises(cli.CommandError, match=r"^--batch-size must be >= 1, got 0$"):
        cli.require_at_least(args, 1, "iters", "batch_size", "save_every")


def _python(code, env_extra=None, drop=()):
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = {k: v for k, v in os.environ.items() if k not in drop + ("ENABLE_TAICHI_HEADER_PRINT", "TI_LOG_LEVEL")}
    env.update(env_extra or {})
    root = Path(__file__).resolve().parents[2]
    env["PYTHONPATH"] = str(root)
    return subprocess.run([sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True,
                          timeout=300)


def test_tools_start_taichi_without_its_start_up_lines_but_keep_its_warnings():
    # a tool imports sgetaichi.cli first: no "[Taichi] version" banner, no "Starting on arch" line
    # (stdout wrapped, as in a notebook or under a capturing runner: Taichi then logs "Graphical
    # python shell detected" at info level)
    r = _python("import io, sys\nsys.stdout = io.TextIOWrapper(sys.__stdout__.buffer, line_buffering=True)\n"
                "from sgetaichi import cli\nimport engine\nengine.init('cpu')\n"
                "import taichi as ti\nti._logging.warn('a real warning')\nprint('done')")
    assert r.returncode == 0, r.stderr
    assert [line for line in r.stdout.splitlines() if "[Taichi]" in line] == [], r.stdout
    assert r.stdout.strip().endswith("done")
    assert "Graphical python shell" not in r.stdout + r.stderr and "overridden" not in r.stdout + r.stderr
    assert "a real warning" in r.stdout + r.stderr            # Taichi's warnings still print
    # the library alone keeps Taichi's defaults, and a user's setting wins over the tools' quiet one
    for extra in ({}, {"ENABLE_TAICHI_HEADER_PRINT": "1"}):
        code = ("import engine\nengine.init('cpu')" if not extra else
                "from sgetaichi import cli\nimport engine\nengine.init('cpu')")
        r = _python(code, extra)
        assert r.returncode == 0, r.stderr
        assert "[Taichi] version" in r.stdout and "[Taichi] Starting on arch=" in r.stdout, r.stdout
