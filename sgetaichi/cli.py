"""How the command-line tools fail: one line and exit status 2 for expected errors.

Every tool under ``tools/`` ends with::

    from sgetaichi import cli

    def main(argv=None) -> int:
        parser = argparse.ArgumentParser(...)
        cli.add_debug_flag(parser)          # lists --debug in --help
        args = parser.parse_args(argv)
        ...
        return 0

    if __name__ == "__main__":
        cli.run_main(main)

:func:`run_main` calls ``main(argv)`` (``argv`` without ``--debug``) and turns
an *expected* error into ``<tool>: error: <message>`` on one line of stderr and
exit status 2. Expected errors are the project's own (:data:`EXPECTED_ERRORS`:
DatasetError, ConfigError, CheckpointError, BackendUnavailableError,
:class:`CommandError`), a ValueError, TypeError, LookupError or OSError that a
``raise`` statement of ``engine`` or ``sgetaichi`` raised (their input checks),
and an ``OSError`` that names a file (open() of a missing path). Anything else
is a bug and keeps its traceback (exit 1), as do all errors under ``--debug``
(or ``SGETAICHI_DEBUG=1``). Ctrl-C prints one line and exits 130.

A tool that has written part of its output registers :func:`on_failure` with a
callable returning a line ("wrote 12 of 80 predictions ..."): it is printed
after the error line, whatever the error, so a crashed run says how far it got.
Calling ``main(argv)`` directly (as the tests of the package do) raises the
exceptions unchanged.
"""
from __future__ import annotations

import linecache
import os
import sys
import traceback
from pathlib import Path

DEBUG_FLAG = "--debug"
EXIT_EXPECTED = 2          # as argparse's usage errors
EXIT_INTERRUPTED = 130

# (module, class): looked up in sys.modules when an error arrives, so that this
# module imports nothing heavy (torch, taichi) and a class whose module was never
# imported cannot have been raised.
EXPECTED_ERRORS = (
    ("sgetaichi.errors", "DatasetError"),
    ("sgetaichi.errors", "ConfigError"),
    ("sgetaichi.errors", "CheckpointError"),
    ("sgetaichi.errors", "NonFiniteError"),   # a diverged run: its step and first bad parameter
    ("engine._runtime", "BackendUnavailableError"),
    ("sgetaichi.cli", "CommandError"),
)

# Raised by a check of ours (a ``raise`` line in engine/ or sgetaichi/), these are bad input.
_CHECK_TYPES = (ValueError, TypeError, LookupError, OSError)
_PACKAGE_DIRS = tuple(str(Path(__file__).resolve().parents[1] / name) + os.sep for name in ("engine", "sgetaichi"))
_failure_notes: list = []

# Taichi's start-up chatter, set before taichi is imported (every tool imports this module
# first; a value the user gave wins): ENABLE_TAICHI_HEADER_PRINT=0 drops the "[Taichi]
# version ..." banner at import (and engine.init then drops "[Taichi] Starting on arch=..."),
# TI_LOG_LEVEL=warn drops info lines such as "Graphical python shell detected". Taichi's
# warnings and errors still print.
QUIET_TAICHI = {"ENABLE_TAICHI_HEADER_PRINT": "0", "TI_LOG_LEVEL": "warn"}


def quiet_taichi() -> None:
    """Set :data:`QUIET_TAICHI` in the environment where unset (before taichi is imported)."""
    for key, value in QUIET_TAICHI.items():
        os.environ.setdefault(key, value)


quiet_taichi()


class CommandError(Exception):
    """A tool's own expected failure (a bad argument, an output folder that is not empty)."""


def require_at_least(args, minimum: int, *names: str) -> None:
    """A :class:`CommandError` naming the first option among ``names`` (argparse dests, e.g.
    ``"batch_size"`` for ``--batch-size``) whose value is below ``minimum``; None (unset) passes."""
    for name in names:
        value = getattr(args, name)
        if value is not None and value < minimum:
            raise CommandError(f"--{name.replace('_', '-')} must be >= {minimum}, got {value}")


def add_debug_flag(parser) -> None:
    """Add ``--debug`` to an argparse parser (run_main reads it; the parser only documents it)."""
    parser.add_argument(DEBUG_FLAG, action="store_true",
                        help="show the full traceback of an error instead of one line")


def on_failure(note) -> None:
    """Register ``note() -> str | None``: printed to stderr when the tool ends in an error."""
    _failure_notes.append(note)


def _raised_by_project(exc: BaseException) -> bool:
    """True when the innermost frame is a ``raise`` statement in engine/ or sgetaichi/."""
    tb = exc.__traceback__
    if tb is None:
        return False
    while tb.tb_next is not None:
        tb = tb.tb_next
    filename = str(Path(tb.tb_frame.f_code.co_filename).resolve())
    if not filename.startswith(_PACKAGE_DIRS):
        return False
    # Python reports a multi-line raise at its first line, the one holding "raise".
    return linecache.getline(filename, tb.tb_lineno).lstrip().startswith("raise ")


def is_expected(exc: BaseException) -> bool:
    """Whether ``exc`` is a user-facing error (one line, exit 2) rather than a bug."""
    for module, name in EXPECTED_ERRORS:
        cls = getattr(sys.modules.get(module), name, None)
        if cls is not None and isinstance(exc, cls):
            return True
    if isinstance(exc, OSError) and exc.filename is not None:
        return True
    return isinstance(exc, _CHECK_TYPES) and _raised_by_project(exc)


def one_line(exc: BaseException) -> str:
    """The error's message on one line (an OSError as "<file>: <reason>")."""
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        msg = f"{exc.filename}: {exc.strerror}"
    elif isinstance(exc, KeyError) and len(exc.args) == 1:
        msg = str(exc.args[0])             # str(KeyError) would quote the message
    else:
        msg = str(exc) or type(exc).__name__
    return " ".join(msg.split())


def _print_notes() -> None:
    for note in _failure_notes:
        try:
            text = note()
        except Exception as e:  # a broken note must not hide the error itself
            text = f"(could not say how far the run got: {e!r})"
        if text:
            print(text, file=sys.stderr, flush=True)


def run_main(main, argv=None, prog: str | None = None):
    """Run ``main(argv)`` as a tool and exit with its status (see the module docstring).

    Args:
        main: ``main(argv: list[str]) -> int | None``; a non-int return counts as 0.
        argv: the arguments (default ``sys.argv[1:]``); ``--debug`` is removed before
            ``main`` sees them.
        prog: the name on the error line (default the script's file name).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = DEBUG_FLAG in argv or os.environ.get("SGETAICHI_DEBUG", "") not in ("", "0")
    argv = [a for a in argv if a != DEBUG_FLAG]
    prog = prog or Path(sys.argv[0]).name or "sgetaichi"
    _failure_notes.clear()
    try:
        rc = main(argv)
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"{prog}: interrupted", file=sys.stderr, flush=True)
        _print_notes()
        sys.exit(EXIT_INTERRUPTED)
    except SystemExit:
        raise
    except BaseException as exc:
        if debug or not is_expected(exc):
            traceback.print_exc()
            sys.stderr.flush()
            _print_notes()
            sys.exit(1)
        print(f"{prog}: error: {one_line(exc)}", file=sys.stderr, flush=True)
        _print_notes()
        sys.exit(EXIT_EXPECTED)
    sys.exit(rc if isinstance(rc, int) else 0)
