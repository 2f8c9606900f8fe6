"""`btfscan study create | serve | results`: the paper's 2AFC realism study in the browser (``docs/study.md``)."""

from __future__ import annotations

import argparse
import sys

DEFAULT_SCENES = ("sphere-point", "cloth-studio")  # btfscan.web.DEFAULT_SCENES, kept here for a fast --help


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "study", help="the paper's 2AFC realism study in the browser: create, serve, results",
        description="Two renderings of a material side by side, 'Which of the two renderings looks more "
        "realistic?' (paper §V): create the stimuli, run the study on a local web page with answers "
        "stored in SQLite, and summarise the answers (docs/study.md).")
    p.add_argument("--quiet", action="store_true", help="no progress bars or messages on stderr (also after STEP)")
    sub = p.add_subparsers(dest="study_command", metavar="STEP")
    sub.required = True

    def common(q: argparse.ArgumentParser, *, writes: bool, what: str = "output") -> None:
        if writes:
            q.add_argument("--force", action="store_true",
                           help=f"replace an existing {what} that btfscan wrote (anything else is never replaced)")
        # SUPPRESS: 'btfscan study --quiet STEP' is not undone by the step's own default
        q.add_argument("--quiet", action="store_true", default=argparse.SUPPRESS,
                       help="no progress bars or messages on stderr")

    c = sub.add_parser(
        "create", help="render the stimuli of a study into a folder",
        description="Render every pair of BTFs (reference and test) in every scene, both of a trial in the "
        "same scene, as sRGB PNG; writes the study folder with study.json (docs/study.md).")
    c.add_argument("--pair", nargs="+", action="append", required=True, metavar="BTF",
                   help="REF TEST [CONDITION [MATERIAL]]: a reference BTF and a test BTF (.zarr), optionally the condition's name (default: the "
                   "test's file name) and the material's (default: the reference's material); repeat for more pairs")
    c.add_argument("--out", required=True, help="the study folder to write")
    c.add_argument("--scenes", nargs="+", default=list(DEFAULT_SCENES), metavar="SCENE",
                   help="scene presets or scene files, one trial per pair and scene (docs/rendering.md; "
                   f"default {' '.join(DEFAULT_SCENES)})")
    c.add_argument("--size", type=int, default=256, metavar="N", help="stimulus width and height in pixels (default 256)")
    c.add_argument("--exposure", type=float, default=1.0, help="multiply values before writing the PNGs (default 1)")
    common(c, writes=True, what="study folder")
    c.set_defaults(func=_create, _parser=c)

    s = sub.add_parser(
        "serve", help="run a study on a local web page",
        description="Serve the study on http://127.0.0.1:PORT/: instructions, a participant id, every trial once "
        "in the participant's own random order and left/right placement, answered by click or the arrow "
        "keys; each answer is committed to STUDY/answers.sqlite (SQLite, WAL mode) before it is acknowledged. "
        "The results page is /results. Ctrl-C stops the server and closes the database (docs/study.md).")
    s.add_argument("study", help="the study folder (btfscan study create)")
    s.add_argument("--port", type=int, default=8765, help="TCP port (default 8765; 0 picks a free one)")
    s.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1, this machine only)")
    s.add_argument("--open", action="store_true", help="open the page in a browser")
    common(s, writes=False)
    s.set_defaults(func=_serve, _parser=s)

    r = sub.add_parser(
        "results", help="per material and condition, the share preferring the test rendering",
        description="Per material and condition: answers, the share preferring the test rendering over the "
        "reference with its 95 % Wilson interval, and the exact binomial test against 50 % (paper §V; "
        "docs/study.md). The table goes to stdout.")
    r.add_argument("study", help="the study folder")
    r.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    common(r, writes=True, what="JSON file")
    r.set_defaults(func=_results, _parser=r)


def _create(args: argparse.Namespace) -> int:
    from btfscan import UsageError
    from btfscan.cli import command_line, print_output, say
    from btfscan.web import create_study

    for values in args.pair:
        if not 2 <= len(values) <= 4:
            raise UsageError(f"--pair takes REF TEST [CONDITION [MATERIAL]], got {len(values)} value(s)")
    out = create_study(args.pair, args.out, scenes=args.scenes, size=args.size, exposure=args.exposure,
                       overwrite=args.force, progress=not args.quiet,
                       provenance={"command": command_line(args._parser, args)})
    say(args, f"study: {len(args.pair) * len(args.scenes)} trials; run it with: btfscan study serve {out}")
    print_output(out)
    return 0


def _serve(args: argparse.Namespace) -> int:
    import logging

    from btfscan.cli import print_output, say
    from btfscan.web import load_study, open_browser, serve, study_app

    if not 0 <= args.port <= 65535:
        args._parser.error(f"--port must lie in 0..65535, got {args.port}")
    study = load_study(args.study)
    app = study_app(study)
    log = logging.getLogger("btfscan.web.study")
    if not log.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("btfscan study serve: warning: %(message)s"))
        log.addHandler(handler)
        log.setLevel(logging.INFO)
        log.propagate = False

    def started(url: str) -> None:
        say(args, f"study {study.path}: {len(study.trials)} trials; answers go to {study.answers_path}; "
                  f"results on {url}results; Ctrl-C stops")
        print_output(url)
        if args.open:
            open_browser(url)

    try:
        serve(app, host=args.host, port=args.port, on_start=started)
    except KeyboardInterrupt:  # Ctrl-C is how a study ends: the server has stopped and the database is closed
        pass
    say(args, f"stopped; answers in {study.answers_path}")
    return 0


def _results(args: argparse.Namespace) -> int:
    import json
    import os

    from btfscan.cli import print_output
    from btfscan.io import commit_output, prepare_output
    from btfscan.web import format_results, load_study, study_results

    study = load_study(args.study)
    if args.json:
        prepare_output(args.json, force=args.force, kind="file")
    rows = study_results(study)
    print(format_results(rows), flush=True)
    if args.json:
        part = prepare_output(args.json, force=args.force, kind="file")
        with open(part, "w", encoding="utf-8") as fh:
            json.dump({"study": os.fspath(study.path), "question": study.question, "results": rows}, fh, indent=1)
            fh.write("\n")
        print_output(commit_output(part, args.json, force=args.force, kind="file"))
    return 0
