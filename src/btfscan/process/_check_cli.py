"""``btfscan check CAPTURE [--json FILE]``: is a capture folder ready for ``btfscan process``?"""

from __future__ import annotations

import argparse

from btfscan.cli import add_output_options


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "check",
        help="is a capture folder complete and consistent? (in seconds, before processing)",
        description="Check a capture folder (docs/capture-format.md) before processing it: the rig file, every "
        "video it names (it opens, its first and last frames decode, it holds every frame its header declares "
        "and lasts a full turn at gantry.speed_deg_s, its size, frame rate and codec are the rig file's), the "
        "slice list against the videos, the calibration recording and the targets. Prints one line per "
        "problem or warning, naming the file and what to fix, then a summary; exits 0 when nothing stops "
        "processing, 1 otherwise (docs/capture-guide.md, paper §IV-B).",
    )
    p.add_argument("capture", help="capture folder with rig.toml")
    p.add_argument("--json", metavar="FILE", default=None,
                   help="also write the result as JSON to FILE ('-': the JSON on stdout instead of the report)")
    add_output_options(p, what="--json file")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import json
    import sys

    from btfscan.cli import print_output
    from btfscan.io import check_output
    from btfscan.process._check import check_capture

    if args.json and args.json != "-":
        check_output(args.json, force=args.force, kind="file")
    result = check_capture(args.capture, progress=not args.quiet)
    if args.json == "-":
        json.dump(result.to_dict(), sys.stdout, indent=1, ensure_ascii=False)
        print()
    else:
        print(result.format(), flush=True)
        if args.json:
            print_output(result.write_json(args.json, overwrite=args.force))
    return 0 if result.ok else 1
