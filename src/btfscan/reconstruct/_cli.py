"""``btfscan reconstruct``: slice set -> 81×81 BTF."""

from __future__ import annotations

import argparse


def _reconstruct(args: argparse.Namespace) -> int:
    from btfscan.reconstruct import get_method, reconstruct

    get_method(args.method)  # unknown name -> BtfscanError listing the registry
    options = {}
    if args.passes is not None:
        options["passes"] = args.passes
    path = reconstruct(
        args.slices,
        args.out,
        method=args.method,
        extrapolation=args.extrapolation,
        cosine=args.cosine,
        scheduler=args.scheduler,
        block=args.block,
        progress=not args.quiet,
        dtype=args.dtype,
        workers=args.workers,
        **options,
    )
    if not args.quiet:
        print(path)
    return 0


def register(subparsers) -> None:
    from btfscan.reconstruct import METHODS

    p = subparsers.add_parser(
        "reconstruct",
        help="reconstruct the 81×81 BTF from a slice set",
        description="Reconstruct the 6561-image BTF (UTIA sampling) of a slice set (SPEC §5). Methods: "
        + "; ".join(f"{n}: {getattr(c, 'description', '')}" for n, c in METHODS.items()),
    )
    p.add_argument("slices", help="slice set (.zarr, kind 'slices')")
    p.add_argument("--out", required=True, help="output BTF store (.zarr)")
    p.add_argument("--method", default="additive", help=f"reconstruction method (known: {', '.join(METHODS)})")
    p.add_argument("--extrapolation", choices=("linear", "constant"), default="linear",
                   help="beyond the measured elevations: linear (clipped at 0) or constant")
    p.add_argument("--cosine", action="store_true", help="interpolate cosine-divided values (exact for Lambertian)")
    p.add_argument("--passes", choices=("cosine", "mean", "nearest"), default=None,
                   help="how the two passes of a slice are blended (slice methods; default cosine)")
    p.add_argument("--scheduler", default=None, metavar="ADDR",
                   help="dask.distributed scheduler address (default: local threads)")
    p.add_argument("--workers", type=int, default=None, help="local threads (default: one per core)")
    p.add_argument("--block", type=int, default=64, help="texel block side per task (and output chunk), default 64")
    p.add_argument("--dtype", choices=("float16", "float32"), default="float16", help="stored BTF image type")
    p.add_argument("--quiet", action="store_true", help="no progress bar or output path")
    p.set_defaults(func=_reconstruct)
    _register_studies(subparsers)


# --- issue 5 items 3 and 4: compare-methods, design-study (owner: design-study engineer) ----------------------


def _command_line(argv_name: str, args: argparse.Namespace, keys: list[tuple[str, str]]) -> str:
    parts = [f"btfscan {argv_name}"]
    for flag, attr in keys:
        v = getattr(args, attr, None)
        if v is None or v is False:
            continue
        if v is True:
            parts.append(flag)
        elif isinstance(v, (list, tuple)):
            parts.append(flag + " " + " ".join(f"{x:g}" if isinstance(x, float) else str(x) for x in v))
        else:
            parts.append(f"{flag} {v:g}" if isinstance(v, float) else f"{flag} {v}")
    return " ".join(parts)


def _compare_methods(args: argparse.Namespace) -> int:
    import json
    import sys

    from btfscan.reconstruct._model_compare import comparison_markdown, run_comparison, update_markdown

    log = None if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    res = run_comparison(args.materials, size=args.size, alphas=args.alpha, population=not args.no_population,
                         log=log)
    cmd = _command_line("compare-methods", args, [("--materials", "materials"), ("--size", "size"),
                                                  ("--alpha", "alpha"), ("--no-population", "no_population")])
    md = comparison_markdown(res)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(res, command=cmd), f, indent=1)
    if args.out:
        update_markdown(args.out, md, command=cmd)
    print(md)
    return 0


def _design_study(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from btfscan.geometry import MEASURED_ELEVATIONS_DEG
    from btfscan.reconstruct._design import DEFAULT_ELEVATION_PAIRS, design_study, write_design

    if args.elevation_pairs:
        pairs = [tuple(float(x) for x in p.replace(",", "/").split("/")) for p in args.elevation_pairs]
    elif args.elevations:
        pairs = list(DEFAULT_ELEVATION_PAIRS)
    else:
        pairs = [MEASURED_ELEVATIONS_DEG]
    log = None if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    res = design_study(args.alphas, elevation_pairs=pairs, materials=args.materials, methods=args.method,
                       cosine=not args.no_cosine, size=args.size, log=log, seed=args.seed,
                       tolerance_db=args.tolerance)
    cmd = _command_line("design-study", args, [("--alphas", "alphas"), ("--elevations", "elevations"),
                                               ("--elevation-pairs", "elevation_pairs"),
                                               ("--materials", "materials"), ("--size", "size"),
                                               ("--method", "method"), ("--no-cosine", "no_cosine"),
                                               ("--seed", "seed"), ("--tolerance", "tolerance"),
                                               ("--out", "out"), ("--plot", "plot")])
    paths = write_design(res, Path(args.out), plot=Path(args.plot) if args.plot else None, command=cmd)
    print((Path(paths["markdown"])).read_text())
    if not args.quiet:
        print("wrote " + ", ".join(str(p) for p in paths.values()), file=sys.stderr)
    return 0


def _parse_pair(text: str) -> str:
    try:
        lo, hi = (float(x) for x in text.replace(",", "/").split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LOW/HIGH elevations such as 30/65, got {text!r}") from None
    return f"{lo:g}/{hi:g}"


def _register_studies(subparsers) -> None:
    from btfscan.reconstruct._design import DEFAULT_ALPHAS

    p = subparsers.add_parser(
        "compare-methods",
        help="compare every reconstruction method against exact references (issue 5)",
        description="Every reconstruction method, with and without cosine handling, on the reference materials "
        "and the analytic population, against their exact dense references: PSNR linear and sRGB, SSIM, by "
        "elevation group, per arm offset α; tuned and held-out materials reported separately.",
    )
    p.add_argument("--materials", nargs="+", default=None, help="material names (default: the seven reference ones)")
    p.add_argument("--size", type=int, default=12, help="texel crop side (default 12)")
    p.add_argument("--alpha", type=float, nargs="+", default=[90.0, 120.0, 180.0], help="arm offsets α (degrees)")
    p.add_argument("--no-population", action="store_true", help="skip the analytic population")
    p.add_argument("--json", default=None, metavar="FILE", help="write all results as JSON")
    p.add_argument("--out", default=None, metavar="MD",
                   help="write the tables into this Markdown file (replacing the generated block), e.g. docs/model.md")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=_compare_methods)

    p = subparsers.add_parser(
        "design-study",
        help="sweep the rig's arm offset α (and elevations): quality against α (issue 5)",
        description="Sweep the arm offset α (and optionally the two measured elevations) over the reference "
        "materials with the sparse path and the chosen method(s); writes design-study.md/.json/.png and "
        "states the α with the highest mean linear PSNR.",
    )
    p.add_argument("--alphas", type=float, nargs="+", default=list(DEFAULT_ALPHAS),
                   help="arm offsets α in [0, 360) degrees (default 60 75 … 180)")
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
    p.add_argument("--plot", default=None, metavar="PNG", help="plot path (default DIR/design-study.png)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=_design_study)
