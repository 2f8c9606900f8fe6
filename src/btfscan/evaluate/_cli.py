"""`btfscan evaluate`."""

from __future__ import annotations

import argparse

from btfscan._errors import UsageError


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
    p.add_argument("--force", action="store_true", help="replace existing --json/--png files")
    p.add_argument("--quiet", action="store_true", help="no table on stdout, no progress bars")
    p.add_argument("--render", action="append", default=[], metavar="SCENE",
                   help="also render both in SCENE (a preset such as sphere-point, or a TOML/JSON scene "
                   "file; docs/rendering.md) and report PSNR, SSIM and FLIP between the renderings (repeatable)")
    p.set_defaults(func=_evaluate)


def _evaluate(args: argparse.Namespace) -> int:
    from btfscan.evaluate._evaluate import evaluate, format_report, write_json
    from btfscan.io import check_output

    if args.worst < 0:
        raise UsageError(f"--worst must be ≥ 0, got {args.worst}")
    for out in (args.json, args.png):
        if out:
            check_output(out, force=args.force, kind="file")
    res = evaluate(args.reference, args.test, exposure=args.exposure, worst=args.worst, progress=not args.quiet)
    if args.render:
        from btfscan.render import compare_renderings

        res["renderings"] = {}
        for scene in args.render:
            m = compare_renderings(args.reference, args.test, scene, exposure=args.exposure)
            res["renderings"][scene] = {k: v for k, v in m.items() if k not in ("reference", "test")}
    if not args.quiet:
        format_report(res)
        for scene, m in res.get("renderings", {}).items():
            print(f"rendering {scene}: PSNR {m['psnr_db']:.2f} dB (sRGB), {m['psnr_linear_db']:.2f} dB (linear), "
                  f"SSIM {m['ssim']:.4f}, FLIP {m['flip']:.4f}")
    if args.json:
        write_json(res, args.json)
    if args.png:
        from btfscan.evaluate._render import save_comparison_png

        save_comparison_png(args.reference, args.test, args.png, result=res, exposure=args.exposure)
    return 0
