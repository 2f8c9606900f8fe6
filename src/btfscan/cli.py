"""The ``btfscan`` command line: a thin layer over the library API.

Each subpackage contributes its subcommands through a ``_cli`` module with a
``register(subparsers)`` function; every subcommand sets ``func(args) -> int``.

One style for every command (CONTRIBUTING.md, "Command-line style"): ``--quiet``
silences progress bars and messages, ``--force`` lets a writing command replace
an output that btfscan wrote (:func:`add_output_options`), the output path goes
to stdout and messages to stderr (:func:`say`, :func:`print_output`). Exit
status: 0 done, 1 bad input data (a :class:`btfscan.BtfscanError`, printed as one
line), 2 a usage error, 130 interrupted (Ctrl-C); a closed stdout pipe
(``btfscan materials | head -1``) ends the command quietly with 0.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

from btfscan import __version__
from btfscan._errors import BtfscanError

# Subpackages whose _cli modules add subcommands, in pipeline order (CONTRIBUTING.md, "Layout").
_CLI_MODULES = (
    "btfscan.materials._cli",
    "btfscan.simulate._cli",
    "btfscan.process._cli",
    "btfscan.reconstruct._cli",
    "btfscan.tile._cli",
    "btfscan.evaluate._cli",
    "btfscan.render._cli",
    "btfscan.io._cli",
    "btfscan.studies._cli",
    "btfscan.demo._cli",
)


def command_line(
    parser: argparse.ArgumentParser, args: argparse.Namespace, *, omit: Sequence[str] = ()
) -> str:
    """The command line that reproduces ``args`` of the (sub)command ``parser``, for provenance.

    Built from the parsed values, not ``sys.argv``: positionals, then every option in the order the
    parser defines them with its value (defaults included, so that the record does not depend on
    later changes of a default); flags when set; options whose value is None and those whose
    ``dest`` is in ``omit`` are left out. Numbers are written with ``:g``; words are shell-quoted.

    >>> p = argparse.ArgumentParser(prog="btfscan demo")
    >>> _ = p.add_argument("src"); _ = p.add_argument("--size", type=int, default=12)
    >>> _ = p.add_argument("--alphas", type=float, nargs="+", default=[90.0])
    >>> _ = p.add_argument("--fast", action="store_true")
    >>> _ = p.add_argument("--json", default=None)
    >>> command_line(p, p.parse_args(["a b", "--alphas", "90", "120.5", "--fast"]))
    "btfscan demo 'a b' --size 12 --alphas 90 120.5 --fast"
    """
    import shlex

    def word(v: object) -> str:
        return f"{v:g}" if isinstance(v, float) else str(v)

    parts = parser.prog.split()
    options: list[str] = []
    for action in parser._actions:
        if action.dest in ("help", "version") or action.dest in omit or action.dest is argparse.SUPPRESS:
            continue
        v = getattr(args, action.dest, None)
        if action.nargs == 0:  # a flag (store_true, store_false, store_const): written when set
            if v != action.default:
                options.append(action.option_strings[-1])
            continue
        if v is None:
            continue
        values = [word(x) for x in v] if isinstance(v, (list, tuple)) else [word(v)]
        if action.option_strings:
            options += [action.option_strings[-1], *values]
        else:
            parts += values
    return " ".join(shlex.quote(w) for w in parts + options)


def add_output_options(parser: argparse.ArgumentParser, *, writes: bool = True, what: str = "output") -> None:
    """Add the options every command shares: ``--quiet``, and ``--force`` when it writes ``what``."""
    if writes:
        parser.add_argument("--force", action="store_true",
                            help=f"replace an existing {what} that btfscan wrote (anything else is never replaced)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars or messages on stderr")


def say(args: argparse.Namespace, message: str) -> None:
    """A message for the user on stderr, unless ``--quiet``."""
    if not getattr(args, "quiet", False):
        print(message, file=sys.stderr, flush=True)


def print_output(path: object) -> None:
    """The command's result on stdout: the path it wrote (printed even with ``--quiet``)."""
    print(path, flush=True)


def _stdout_closed() -> int:
    # the reader went away (``| head``): send what is still buffered nowhere, so that the
    # interpreter's final flush does not report a broken pipe either
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="btfscan",
        description="Approximate BTF acquisition with a portable gantry: simulate, process, reconstruct, evaluate.",
    )
    parser.add_argument("--version", action="version", version=f"btfscan {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in _CLI_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    command = "btfscan"
    try:
        parser = build_parser()
        try:
            args = parser.parse_args(argv)
        except SystemExit as exc:  # --help, --version (0) and usage errors (2), already printed
            sys.stdout.flush()
            return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
        command = f"btfscan {args.command}"
        status = int(args.func(args) or 0)
        sys.stdout.flush()
        return status
    except BrokenPipeError:
        return _stdout_closed()
    except BtfscanError as exc:  # UsageError included: 2, other bad input: 1
        print(f"{command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"\n{command}: interrupted", file=sys.stderr)
        if argv is None:  # the program itself: end now, before the interpreter's shutdown waits for
            # I/O threads whose interrupted work would print tracebacks (a .partial stays by design)
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(130)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
