"""The ``pih`` command line: parse, call, print.

Each subcommand lives in ``pih.commands.<name>`` and exposes ``add_parser(subparsers)``, which
registers its arguments and sets ``func`` to a callable taking the parsed namespace and
returning an exit status. Errors the user can fix (:class:`pih.errors.PihError`) print one line
and exit with status 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import sys
import traceback
from typing import NoReturn

REFUSALS = {errno.EACCES: "choose a path you may use", errno.EPERM: "choose a path you may use",
            errno.EROFS: "choose a path you may use", errno.ENAMETOOLONG: "use a shorter name",
            errno.ELOOP: "a symbolic link on the path loops", errno.ENOSPC: "free some space or write elsewhere",
            errno.EDQUOT: "free some space or write elsewhere",
            errno.EFBIG: "a file-size limit (ulimit -f) refused it; raise it or write elsewhere"}
"""What the operating system refuses of a path the user named (errno -> what to do); such an
:class:`OSError` carrying a file name is one line and exit status 2, every other one a traceback."""

COMMANDS = ("collect", "train", "dagger", "eval", "reproduce", "export", "export_dataset", "import_dataset", "doctor",
            "pretrain", "sweep", "compare")
"""Subcommand modules under ``pih.commands``; a command is one module and one entry here (``export_dataset``
registers ``pih export-dataset``)."""

RESUMABLE = ("collect", "train")
"""Commands that continue an interrupted run with ``--resume``."""

CONTINUED_BY_RERUN = ("reproduce", "sweep", "dagger")
"""Commands whose rerun keeps the finished work of an interrupted one (the rest start over)."""


class _Parser(argparse.ArgumentParser):
    """argparse with the project's error shape: a flag argparse itself refuses (an unknown choice,
    a value that is not a number, a missing required flag) is one line and exit status 2, as a
    :class:`pih.errors.PihError` is, instead of the usage block and then the error."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The ``pih`` argument parser with one subcommand per :mod:`pih.commands` module that exists."""
    parser = _Parser(prog="pih", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"pih.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"pih.commands.{name}":
                continue  # command not built yet
            raise
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``pih`` on ``argv`` (default ``sys.argv[1:]``); returns the exit status (a :class:`PihError`: its
    ``exit_code``, one line on stderr; Ctrl-C: 130)."""
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    args = parser.parse_args(argv)
    from pih.errors import PihError

    try:
        return int(args.func(args) or 0)
    except PihError as exc:
        if args.debug:
            traceback.print_exc()
        print(f"pih {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except OSError as exc:
        if exc.errno not in REFUSALS or exc.filename is None:
            raise
        if args.debug:
            traceback.print_exc()
        print(f"pih {args.command}: error: {exc.filename}: {exc.strerror}; {REFUSALS[exc.errno]}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        how = ("rerun with --resume to continue" if args.command in RESUMABLE
               else "rerun the same command to continue" if args.command in CONTINUED_BY_RERUN
               else "rerun the same command to start over")
        print(f"pih {args.command}: interrupted; {how}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
