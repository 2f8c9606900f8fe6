"""``btfscan quality-table``, ``compare-methods``, ``design-study`` and ``process-accuracy``: the studies."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from btfscan.cli import add_output_options, print_output, say
from btfscan.geometry import MEASURED_ELEVATIONS_DEG

#: The sub-parsers by command name, for the command lines the studies record.
_PARSERS: dict[str, argparse.ArgumentParser] = {}

#: Options that do not change a study's numbers and are left out of its recorded command line.
_NOT_RECORDED = ("json", "quiet", "force", "fresh", "keep")


def _positive(v: str) -> float:
    x = float(v)
    if not x > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {v}")
    return x


def _parse_pair(text: str) -> str:
    try:
        lo, hi = (float(x) for x in text.replace(",", "/").split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LOW/HIGH elevations such as 30/65, got {text!r}") from None
    return f"{lo:g}/{hi:g}"


def _recorded(name: str, args: argparse.Namespace) -> str:
    from btfscan.cli import command_line

    return command_line(_PARSERS[name], args, omit=_NOT_RECORDED)


def _say(args: argparse.Namespace):
    return None if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True))


# --- quality-table --------------------------------------------------------------------------------


def _quality_table(args: argparse.Namespace) -> int:
    from btfscan.evaluate import write_json
    from btfscan.studies import quality_table, write_quality_markdown

    from btfscan.io import check_output

    if args.json:
        check_output(args.json, force=args.force, kind="file")
    cos = {"off": (False,), "on": (True,), "both": (False, True)}[args.cosine]
    res = quality_table(
        materials=args.materials,
        methods=args.methods,
        size=args.size,
        seed=args.seed,
        extrapolation=args.extrapolation,
        cosine=cos,
        exposure=args.exposure,
        work_dir=args.work,
        source=args.source,
        arm_offset=args.arm_offset,
        fresh=args.fresh,
        keep=args.keep,
        progress=not args.quiet,
        log=_say(args) or (lambda m: None),
    )
    cmd = _recorded("quality-table", args)
    write_quality_markdown(res, args.out, command=cmd)
    if args.json:
        write_json({"command": cmd, **res}, args.json)
    print(args.out)
    return 0


# --- compare-methods ------------------------------------------------------------------------------


def _compare_methods(args: argparse.Namespace) -> int:
    from btfscan.io import check_output
    from btfscan.studies import comparison_markdown, run_comparison, write_comparison_markdown

    if args.json:
        check_output(args.json, force=args.force, kind="file")
    res = run_comparison(args.materials, size=args.size, alphas=args.alphas, population=not args.no_population,
                         log=_say(args))
    cmd = _recorded("compare-methods", args)
    md = comparison_markdown(res)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(res, command=cmd), f, indent=1)
    if args.out:
        write_comparison_markdown(args.out, md, command=cmd)
    print(md)
    return 0


# --- design-study ---------------------------------------------------------------------------------


def _design_study(args: argparse.Namespace) -> int:
    from btfscan.io import check_output
    from btfscan.studies import DEFAULT_ELEVATION_PAIRS, design_study, write_design

    out = Path(args.out)
    for f in (out / "design-study.md", out / "design-study.json", Path(args.png) if args.png else out / "design-study.png"):
        check_output(f, force=args.force, kind="file")
    if args.elevation_pairs:
        pairs = [tuple(float(x) for x in p.replace(",", "/").split("/")) for p in args.elevation_pairs]
    elif args.elevations:
        pairs = list(DEFAULT_ELEVATION_PAIRS)
    else:
        pairs = [MEASURED_ELEVATIONS_DEG]
    res = design_study(args.alphas, elevation_pairs=pairs, materials=args.materials, methods=args.method,
                       cosine=not args.no_cosine, size=args.size, log=_say(args), seed=args.seed,
                       tolerance_db=args.tolerance)
    cmd = _recorded("design-study", args)
    paths = write_design(res, out, plot=Path(args.png) if args.png else None, command=cmd)
    say(args, Path(paths["markdown"]).read_text())
    for p in paths.values():
        print_output(p)
    return 0


# --- process-accuracy -----------------------------------------------------------------------------


def _accuracy(args: argparse.Namespace) -> int:
    from btfscan.studies import end_to_end, error_budget, process_accuracy, target_summary, write_accuracy_table

    r = process_accuracy(args.capture, args.slices)
    if args.end_to_end:
        r.update(end_to_end(args.capture, args.slices, args.end_to_end, texels="area"))
        point = end_to_end(args.capture, args.slices, Path(args.end_to_end) / "point", texels="point")
        r.update({f"{k}_point": v for k, v in point.items() if k.startswith("psnr")})
    if args.budget:
        r["error_budget"] = error_budget(args.capture, args.slices)["rms"]
    print(json.dumps(r, indent=1))
    if args.docs:
        name = args.name or Path(args.capture).name
        # one row per capture: the command of the whole table, with placeholders
        write_accuracy_table(args.docs, name, r, command="btfscan process-accuracy CAPTURE --slices SLICES --docs DOCS")
    summary = target_summary(r)
    if summary:
        say(args, summary)
    return 0


# --- light-study ----------------------------------------------------------------------------------


def _light_study(args: argparse.Namespace) -> int:
    import tempfile

    from btfscan.io import check_output
    from btfscan.studies import light_markdown, light_study, write_light_docs

    if args.json:
        check_output(args.json, force=args.force, kind="file")
    with tempfile.TemporaryDirectory(prefix="btfscan-light-study-") as work:
        rows = light_study(seeds=args.seeds, arm_offsets=args.arm_offsets, resolution=args.resolution,
                           stills=args.stills, elevation_offset_deg=tuple(args.elevation_offset),
                           azimuth_offset_deg=tuple(args.azimuth_offset), arm_offset_error_deg=args.arm_offset_error,
                           work_dir=work, progress=_say(args))
    cmd = _recorded("light-study", args)
    print(light_markdown(rows, command=cmd))
    if args.json:
        from btfscan.io import commit_output, prepare_output

        tmp = prepare_output(args.json, force=args.force, kind="file")
        Path(tmp).write_text(json.dumps(rows, indent=1))
        print_output(commit_output(tmp, args.json, force=args.force, kind="file"))
    if args.docs:
        print_output(write_light_docs(args.docs, rows, command=cmd))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    from btfscan.studies import DEFAULT_ALPHAS

    ls = subparsers.add_parser(
        "light-study",
        help="how well the light calibration recording measures LEDs that are off their nominal directions",
        description="Draw rigs whose LEDs are off by the given errors, render their light calibration "
        "recording (a glossy ball on the board, docs/lights.md), estimate the LEDs and compare the light "
        "directions of every grid image with the truth and with the nominal rig's.",
    )
    ls.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="rigs drawn per arm offset (default 0 1 2)")
    ls.add_argument("--arm-offsets", type=float, nargs="+", default=[90.0, 45.0], metavar="DEG",
                    help="arm offsets α (default 90 45)")
    ls.add_argument("--resolution", type=lambda t: tuple(int(v) for v in t.lower().split("x")), default=(1280, 720),
                    metavar="WxH", help="camera resolution (default 1280x720)")
    ls.add_argument("--stills", type=int, default=12, help="stills per LED (default 12)")
    ls.add_argument("--elevation-offset", type=float, nargs=2, default=[1.0, -1.0], metavar=("L1", "L2"),
                    help="each LED's elevation error in degrees (default 1 -1)")
    ls.add_argument("--azimuth-offset", type=float, nargs=2, default=[0.5, -0.5], metavar=("L1", "L2"),
                    help="each LED's azimuth error on its arm in degrees (default 0.5 -0.5)")
    ls.add_argument("--arm-offset-error", type=float, default=0.3, metavar="DEG",
                    help="error of the arm offset α in degrees (default 0.3)")
    ls.add_argument("--json", default=None, metavar="FILE", help="also write the rows as JSON")
    ls.add_argument("--docs", default=None, metavar="FILE", help="write the table into FILE (docs/lights.md)")
    add_output_options(ls, what="JSON file")
    ls.set_defaults(func=_light_study)
    _PARSERS["light-study"] = ls

    q = subparsers.add_parser(
        "quality-table",
        help="reference -> sparse slices -> reconstruction -> evaluate, for every material and method",
        description="For every material and reconstruction method: the dense reference, its sparse "
        "slices, the reconstruction and its PSNR/SSIM against the reference; writes a Markdown table.",
    )
    q.add_argument("--materials", nargs="+", metavar="NAME", help="materials (default: all)")
    q.add_argument("--methods", nargs="+", metavar="NAME", help="reconstruction methods (default: all registered)")
    q.add_argument("--size", type=int, default=32, help="texel patch size N (N×N, default 32)")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--extrapolation", default="linear", choices=("linear", "constant"))
    q.add_argument("--cosine", default="off", choices=("off", "on", "both"), help="cosine handling of the methods")
    q.add_argument("--source", default="material", choices=("material", "reference"),
                   help="sample the slices from the material model (default) or from the dense reference BTF")
    q.add_argument("--arm-offset", type=float, default=None, metavar="DEG",
                   help="arm offset α of the sparse slices (default: the rig's)")
    q.add_argument("--exposure", type=_positive, default=1.0)
    q.add_argument("--work", default=None,
                   help="cache folder for references and slices (default ~/.cache/btfscan/quality)")
    q.add_argument("--fresh", action="store_true", help="recompute cached references and slices")
    q.add_argument("--keep", action="store_true", help="keep the reconstructions in the work folder")
    q.add_argument("--out", default="docs/quality.md", help="Markdown file to write or update (default docs/quality.md)")
    q.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    add_output_options(q, what="--json file")
    q.set_defaults(func=_quality_table)
    _PARSERS["quality-table"] = q

    p = subparsers.add_parser(
        "compare-methods",
        help="compare every reconstruction method against exact references",
        description="Every reconstruction method, with and without cosine handling, on the reference materials "
        "and the analytic population, against their exact dense references: PSNR linear and sRGB, SSIM, by "
        "elevation group, per arm offset α; tuned and held-out materials reported separately.",
    )
    p.add_argument("--materials", nargs="+", default=None, help="material names (default: the seven reference ones)")
    p.add_argument("--size", type=int, default=12, help="texel crop side (default 12)")
    p.add_argument("--arm-offsets", dest="alphas", type=float, nargs="+", default=[90.0, 120.0, 180.0],
                   metavar="DEG", help="arm offsets α in degrees (default 90 120 180)")
    p.add_argument("--no-population", action="store_true", help="skip the analytic population")
    p.add_argument("--json", default=None, metavar="FILE", help="write all results as JSON")
    p.add_argument("--out", default=None, metavar="MD",
                   help="write the tables into this Markdown file (replacing the generated block), e.g. docs/model.md")
    add_output_options(p, what="--json file")
    p.set_defaults(func=_compare_methods)
    _PARSERS["compare-methods"] = p

    p = subparsers.add_parser(
        "design-study",
        help="sweep the rig's arm offset α (and elevations): quality against α",
        description="Sweep the arm offset α (and optionally the two measured elevations) over the reference "
        "materials with the sparse path and the chosen method(s); writes design-study.md/.json/.png and "
        "states the α with the highest mean linear PSNR.",
    )
    p.add_argument("--arm-offsets", dest="alphas", type=float, nargs="+", default=list(DEFAULT_ALPHAS),
                   metavar="DEG", help="arm offsets α in [0, 360) degrees (default 60 75 … 180)")
    p.add_argument("--elevations", action="store_true",
                   help="also sweep the elevation pairs 30/65, 25/60, 35/70, 30/60")
    p.add_argument("--elevation-pairs", nargs="+", type=_parse_pair, default=None, metavar="LOW/HIGH",
                   help="explicit elevation pairs, e.g. 30/65 25/60 (the first is the rig's)")
    p.add_argument("--materials", nargs="+", default=None, help="material names (default: the seven reference ones)")
    p.add_argument("--size", type=int, default=12, help="texel crop side (default 12)")
    p.add_argument("--method", nargs="+", default=["model"], help="method(s); the first decides (default model)")
    p.add_argument("--no-cosine", action="store_true", help="without cosine handling (default: with)")
    p.add_argument("--seed", type=int, default=0, help="material texture seed (default 0)")
    p.add_argument("--tolerance", type=float, default=0.2, metavar="DB",
                   help="recommend the largest α within DB of the best mean linear PSNR (default 0.2)")
    p.add_argument("--out", default="design-study", metavar="DIR", help="output folder (default ./design-study)")
    p.add_argument("--png", default=None, metavar="FILE", help="plot path (default DIR/design-study.png)")
    add_output_options(p, what="design-study.md/.json/.png")
    p.set_defaults(func=_design_study)
    _PARSERS["design-study"] = p

    a = subparsers.add_parser(
        "process-accuracy",
        help="check a processed slice set against a simulated capture's truth",
        description="Compare SLICES (from `btfscan process CAPTURE`) with CAPTURE/truth/: view-direction, "
        "registration, height, exposure and colour errors; optionally write the table into a docs file.",
    )
    a.add_argument("capture", help="simulated capture folder (with truth/)")
    a.add_argument("--slices", required=True, help="the slice set processed from it")
    a.add_argument("--docs", default=None, help="markdown file to (re)write the accuracy table into")
    a.add_argument("--name", default=None, help="row label (default: the capture folder's name)")
    a.add_argument("--end-to-end", default=None, metavar="WORK_DIR",
                   help="also reconstruct process(simulate(M)) and sparse(M) and compare their PSNR against "
                   "truth/reference.zarr (needs a fine reference: simulate --truth-size >= 48)")
    a.add_argument("--budget", action="store_true",
                   help="also split the per-image error at full resolution into rig geometry, camera blur "
                   "and noise/compensation (one grid image per slice; for a slice set processed with --no-flatten; see "
                   "docs/processing.md)")
    add_output_options(a, writes=False)
    a.set_defaults(func=_accuracy)
    _PARSERS["process-accuracy"] = a
