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
