"""`btfscan evaluate` and `btfscan quality-table`."""

from __future__ import annotations

import argparse
import sys

from btfscan._errors import BtfscanError


def _positive(v: str) -> float:
    x = float(v)
    if not x > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {v}")
    return x


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="PSNR and SSIM of a BTF against a reference BTF",
        description="PSNR (dB) and SSIM of TEST against REFERENCE over all images, on sRGB-encoded "
        "clip(value*exposure, 0, 1) (psnr_db = mean of per-image PSNR, psnr_global_db = PSNR of the "
        "global MSE) and PSNR on linear values; breakdown per (θi, θv) pair and elevation group, and "
        "the worst images. Both sets must share directions, texel grid and pixel pitch.",
    )
    p.add_argument("reference", help="reference image set (.zarr)")
    p.add_argument("test", help="image set to evaluate (.zarr)")
    p.add_argument("--json", metavar="FILE", help="write the full result as JSON")
    p.add_argument("--exposure", type=_positive, default=1.0, help="multiply linear values before sRGB encoding (default 1)")
    p.add_argument("--worst", type=int, default=10, metavar="N", help="list the N worst images (default 10)")
    p.add_argument("--png", metavar="FILE", help="write a contact sheet: reference / test / |diff| of chosen images")
    p.add_argument("--quiet", action="store_true", help="no table on stdout")
    p.set_defaults(func=_evaluate)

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
    q.set_defaults(func=_quality_table)


def _evaluate(args: argparse.Namespace) -> int:
    from btfscan.evaluate._evaluate import evaluate, format_report, write_json

    if args.worst < 0:
        raise BtfscanError(f"--worst must be ≥ 0, got {args.worst}")
    res = evaluate(args.reference, args.test, exposure=args.exposure, worst=args.worst)
    if not args.quiet:
        format_report(res)
    if args.json:
        write_json(res, args.json)
    if args.png:
        from btfscan.evaluate._render import save_comparison_png

        save_comparison_png(args.reference, args.test, args.png, result=res, exposure=args.exposure)
    return 0


def _quality_table(args: argparse.Namespace) -> int:
    from btfscan.evaluate._evaluate import write_json
    from btfscan.evaluate._quality import quality_table, write_markdown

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
    )
    cmd = _command(args)
    write_markdown(res, args.out, command=cmd)
    if args.json:
        write_json({"command": cmd, **res}, args.json)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


def _command(args: argparse.Namespace) -> str:
    """The command line that reproduces this run (from the parsed options, not sys.argv)."""
    import shlex

    parts = ["btfscan", "quality-table"]
    if args.materials:
        parts += ["--materials", *args.materials]
    if args.methods:
        parts += ["--methods", *args.methods]
    parts += ["--size", str(args.size)]
    for opt, default in (("seed", 0), ("extrapolation", "linear"), ("cosine", "off"), ("source", "material"),
                         ("exposure", 1.0)):
        v = getattr(args, opt)
        if v != default:
            parts += [f"--{opt}", f"{v:g}" if isinstance(v, float) else str(v)]
    if args.arm_offset is not None:
        parts += ["--arm-offset", f"{args.arm_offset:g}"]
    if args.work is not None:
        parts += ["--work", args.work]
    parts += ["--out", args.out]
    return " ".join(shlex.quote(p) for p in parts)
