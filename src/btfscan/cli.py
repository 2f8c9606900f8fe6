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
    "btfscan.process._check_cli",
    "btfscan.process._cli",
    "btfscan.reconstruct._cli",
    "btfscan.tile._cli",
    "btfscan.evaluate._cli",
    "btfscan.render._cli",
    "btfscan.io._cli",
    "btfscan.studies._cli",
    "btfscan.batch._cli",
    "btfscan.web._cli",
    "btfscan.web._study_cli",
    "btfscan.demo._cli",
)

#: Every command with the ``_cli`` module that registers it and its one-line help: ``btfscan
#: --help`` lists them, and ``btfscan CMD`` imports only CMD's module, so that starting the command
#: line imports no stage's dependencies (tests/test_cli.py checks that this table and the modules
#: agree). A module of ``_CLI_MODULES`` that is missing here is imported for every command.
_COMMANDS: tuple[tuple[str, str, str], ...] = (
    ("materials", "btfscan.materials._cli", "list the procedural reference materials"),
    ("reference", "btfscan.materials._cli", "write the dense 81x81 BTF of a material patch"),
    ("sparse", "btfscan.simulate._cli", "sample the rig's eight slices (240 images) from a material or a dense BTF"),
    ("simulate", "btfscan.simulate._cli",
     "record the eight slice videos of a material on the virtual gantry (a capture folder)"),
    ("check", "btfscan.process._check_cli",
     "is a capture folder complete and consistent? (in seconds, before processing)"),
    ("process", "btfscan.process._cli",
     "capture folder (8 videos + calibration + targets) -> registered, calibrated slice set"),
    ("reconstruct", "btfscan.reconstruct._cli", "reconstruct the 81×81 BTF from a slice set"),
    ("tile", "btfscan.tile._cli", "cut the smallest seamless repetitive tile of a BTF"),
    ("evaluate", "btfscan.evaluate._cli", "PSNR and SSIM of a BTF against a reference BTF"),
    ("render", "btfscan.render._cli",
     "render a BTF on a shape (plane, sphere, cylinder, cloth, OBJ/PLY) to PNG or EXR"),
    ("export", "btfscan.io._cli",
     "write a BTF store as a UTIA BTF folder (tvTTT_pvPPP/tlTTT_plPPP_tvTTT_pvPPP.png|.exr)"),
    ("compress", "btfscan.io._cli",
     "factorise a BTF store into ABRDF eigen-vectors x eigen-images (a compact BTF store)"),
    ("import", "btfscan.io._cli", "read a UTIA BTF folder or a Bonn UBO2014 .btf file into a BTF store"),
    ("light-study", "btfscan.studies._cli",
     "how well the light calibration recording measures LEDs that are off their nominal directions"),
    ("quality-table", "btfscan.studies._cli",
     "reference -> sparse slices -> reconstruction -> evaluate, for every material and method"),
    ("compare-methods", "btfscan.studies._cli", "compare every reconstruction method against exact references"),
    ("design-study", "btfscan.studies._cli", "sweep the rig's arm offset α (and elevations): quality against α"),
    ("process-accuracy", "btfscan.studies._cli", "check a processed slice set against a simulated capture's truth"),
    ("batch", "btfscan.batch._cli", "process and reconstruct many captures on a Dask cluster"),
    ("view", "btfscan.web._cli", "view one or two BTFs or slice sets in the browser (WebGL2)"),
    ("study", "btfscan.web._study_cli", "the paper's 2AFC realism study in the browser: create, serve, results"),
    ("demo", "btfscan.demo._cli", "the whole pipeline on a built-in material, with the paper's figures in report.html"),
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


def build_parser(command: str | None = None, *, lazy: bool = False) -> argparse.ArgumentParser:
    """The ``btfscan`` parser with every command registered by its module (the default), or, with
    ``lazy``, only ``command``'s module imported and the other commands listed by name and help
    (:data:`_COMMANDS`) without importing theirs; what ``main`` uses, for a quick start."""
    parser = argparse.ArgumentParser(
        prog="btfscan",
        description="Approximate BTF acquisition with a portable gantry: simulate, process, reconstruct, evaluate.",
    )
    parser.add_argument("--version", action="version", version=f"btfscan {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    listed = {name: module for name, module, _ in _COMMANDS}
    if lazy:
        wanted = {m for m in _CLI_MODULES if m not in listed.values() or listed.get(command) == m}
    else:
        wanted = set(_CLI_MODULES)
    for module in _CLI_MODULES:
        if module in wanted:
            importlib.import_module(module).register(sub)
        else:
            for name, mod, text in _COMMANDS:
                if mod == module and name not in sub.choices:
                    sub.add_parser(name, help=text, add_help=False)
    return parser


def _command_word(argv: Sequence[str]) -> str | None:
    """The command named in ``argv``: its first word that is not an option (the top level has no
    option that takes a value)."""
    for word in argv:
        if word == "--":
            return None
        if not word.startswith("-"):
            return word
    return None


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    command = "btfscan"
    program = argv is None
    try:
        argv = list(sys.argv[1:] if argv is None else argv)
        parser = build_parser(_command_word(argv), lazy=True)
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
        if program:  # the program itself: end now, before the interpreter's shutdown waits for
            # I/O threads whose interrupted work would print tracebacks (a .partial stays by design)
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(130)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
