"""What the commands (``cuer_jax.train``, ``cuer_jax.experiment``, ``cuer_jax.report``) share
on the terminal and the file system: help that a reader may stop reading (``--help | head``),
and a directory checked for writing before anything is written into it."""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn


def print_stdout(text: str) -> None:
    """Print ``text`` (a help text, a config) to stdout. A reader that stops early
    (``--help | head``) is no error: the rest goes nowhere, without a BrokenPipeError
    traceback."""
    try:
        print(text, flush=True)
    except BrokenPipeError:
        _stdout_to_devnull()


def _stdout_to_devnull() -> None:
    """Point stdout at /dev/null, so that nothing written to the closed pipe later (the
    interpreter's flush at exit) raises again."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    with contextlib.suppress(OSError, ValueError):
        os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)


def exit_with(main: Callable[[], int | None]) -> NoReturn:
    """``sys.exit(main())`` for a command's ``__main__``: stdout is flushed before the exit,
    and a reader that closed it early ends the command quietly (exit code 1, as Python's own
    for EPIPE) instead of with a BrokenPipeError traceback."""
    try:
        try:
            code = main()
        except SystemExit as stop:  # argparse's --help and usage errors
            code = stop.code
        sys.stdout.flush()
    except BrokenPipeError:
        _stdout_to_devnull()
        code = 1
    sys.exit(code)


def unwritable(directory: Path) -> str | None:
    """Why ``directory`` cannot be made (with its parents) and written to, or None when it can.

    Tried for real, as the write would be, and left as it was: the directories this makes
    and its probe file are removed again, so nothing exists afterwards that did not before.
    """
    made: list[Path] = []
    try:
        missing, node = [], Path(os.path.abspath(directory))
        while not node.exists() and node != node.parent:
            missing.append(node)
            node = node.parent
        for part in reversed(missing):
            try:
                part.mkdir()
            except FileExistsError:  # made by another process meanwhile
                continue
            made.append(part)
        probe = Path(directory) / f".write_test_{os.getpid()}"
        probe.write_text("ok")
        probe.unlink()
    except OSError as err:
        return err.strerror or type(err).__name__
    except ValueError as err:  # an embedded NUL byte, say
        return str(err)
    finally:
        for part in reversed(made):
            with contextlib.suppress(OSError):
                part.rmdir()
    return None
