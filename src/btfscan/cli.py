"""The ``btfscan`` command line: a thin layer over the library API.

Each subpackage contributes its subcommands through a ``_cli`` module with a
``register(subparsers)`` function; every subcommand sets ``func(args) -> int``.
Errors of type :class:`btfscan.BtfscanError` are printed as one clear line and
give a non-zero exit status.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from btfscan import __version__
from btfscan._errors import BtfscanError

# Subpackages whose _cli modules add subcommands, in the order of SPEC §1.
_CLI_MODULES = (
    "btfscan.materials._cli",
    "btfscan.simulate._cli",
    "btfscan.process._cli",
    "btfscan.reconstruct._cli",
    "btfscan.evaluate._cli",
    "btfscan.io._cli",
)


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
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except BtfscanError as exc:
        print(f"btfscan {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"btfscan {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
