"""`btfscan export` and `btfscan import`: the UTIA BTF database layout (SPEC §6)."""

from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    e = subparsers.add_parser(
        "export",
        help="write a BTF store as a UTIA BTF folder (tvTTT_pvPPP/tlTTT_plPPP_tvTTT_pvPPP.png|.exr)",
        description="Export an image set to the UTIA BTF database layout: 8-bit sRGB PNG of "
        "clip(value*exposure, 0, 1), or linear half-float EXR.",
    )
    e.add_argument("btf", help="image set (.zarr)")
    e.add_argument("--format", required=True, choices=("utia-png", "utia-exr"))
    e.add_argument("--out", required=True, metavar="DIR", help="output folder")
    e.add_argument("--exposure", type=float, default=1.0, help="PNG only: multiply before sRGB encoding (default 1)")
    e.add_argument("--force", action="store_true", help="replace a non-empty output folder")
    e.set_defaults(func=_export)

    i = subparsers.add_parser(
        "import",
        help="read a UTIA BTF folder into a BTF store",
        description="Import a UTIA BTF database folder (PNG: sRGB-decoded and divided by the exposure "
        "recorded at export, else 1; EXR: linear) into an image set of kind btf.",
    )
    i.add_argument("dir", help="UTIA BTF folder")
    i.add_argument("--out", required=True, help="output image set (.zarr)")
    i.add_argument("--exposure", type=float, default=None, help="PNG only: divide decoded values by this")
    i.add_argument("--dtype", default="float16", choices=("float16", "float32"))
    i.add_argument("--pixel-pitch-mm", type=float, default=None)
    i.set_defaults(func=_import)


def _export(args: argparse.Namespace) -> int:
    from btfscan.io._utia_btf import export_utia

    out = export_utia(args.btf, args.out, format=args.format.split("-", 1)[1], exposure=args.exposure,
                      overwrite=args.force)
    print(f"wrote {out}", file=sys.stderr)
    return 0


def _import(args: argparse.Namespace) -> int:
    from btfscan.io._utia_btf import import_utia

    out = import_utia(args.dir, args.out, exposure=args.exposure, dtype=args.dtype,
                      pixel_pitch_mm=args.pixel_pitch_mm)
    print(f"wrote {out}", file=sys.stderr)
    return 0
