"""The frame of every command (`hil ...` and each `python -m hil...` module).

A `HilError` is something the user can act on: it is printed as one line and the exit code is 2.
So is an OSError that names a file (an output directory that is a file, a full disk, a path
without permission): it is the user's machine, not the bench, that has to change. Ctrl-C exits
130. Anything else is a bug: Python prints its traceback and exits 1.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Callable

from hil.errors import HilError


def call(prog: str, func: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    try:
        return func(args)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except HilError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        if exc.filename is None:
            raise
        print(f"{prog}: error: {describe_os_error(exc)}", file=sys.stderr)
        return 2


def describe_os_error(exc: OSError) -> str:
    """One line naming the file: `path: what is wrong`."""
    what = exc.strerror or type(exc).__name__
    if isinstance(exc, FileExistsError):
        what = "a file is there, where a directory is wanted"
    elif isinstance(exc, NotADirectoryError):
        what = "a file is on this path, where a directory is wanted"
    other = f" -> {exc.filename2}" if exc.filename2 else ""
    return f"{exc.filename}{other}: {what}"


def module_main(prog: str, description: str, add_arguments: Callable, run: Callable,
                argv: list[str] | None = None) -> int:
    """`main()` of a module that has `add_arguments(parser)` and `run(args)`."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    add_arguments(parser)
    return call(prog, run, parser.parse_args(argv))


def exit_now(code: int) -> None:
    """Leave without the interpreter's teardown (slow with zenoh and numpy loaded), for a process
    a supervisor waits for: by then its files are written and closed, its bus and session too."""
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
