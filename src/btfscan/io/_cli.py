"""`btfscan export`, `btfscan compress` and `btfscan import`: interchange formats (docs/formats.md)."""

from __future__ import annotations

import argparse
import os
import sys

from btfscan.cli import add_output_options, print_output, say


def register(subparsers: argparse._SubParsersAction) -> None:
    e = subparsers.add_parser(
        "export",
        help="write a BTF store as a UTIA BTF folder (tvTTT_pvPPP/tlTTT_plPPP_tvTTT_pvPPP.png|.exr)",
        description="Export an image set to the UTIA BTF database layout: 8-bit sRGB PNG of "
        "clip(value*exposure, 0, 1), or linear half-float EXR.",
    )
    e.add_argument("btf", help="image set (.zarr)")
    e.add_argument("--format", required=True, choices=("utia-png", "utia-exr", "svbrdf", "ubo2014"),
                   help="utia-png / utia-exr: UTIA folders; svbrdf: the model method's maps as textures, "
                   "a glTF 2.0 file and a Mitsuba 3 scene; ubo2014: a Bonn UBO2014 .btf file (factorised, "
                   "FMF1; --out is the file) (docs/formats.md)")
    e.add_argument("--components", type=int, default=32, metavar="K",
                   help="ubo2014 only: components of the achromatic channel (default 32)")
    e.add_argument("--chroma-components", type=int, default=None, metavar="K",
                   help="ubo2014 only: components of each chromatic channel (default K/4)")
    e.add_argument("--scalar", choices=("float32", "float16"), default="float32",
                   help="ubo2014 only: scalar type of the factors in the file (default float32)")
    e.add_argument("--bit-depth", type=int, choices=(8, 16), default=8,
                   help="utia-png only: 8- or 16-bit sRGB PNG (default 8)")
    e.add_argument("--out", required=True, metavar="DIR", help="output folder")
    e.add_argument("--exposure", type=float, default=1.0, help="PNG only: multiply before sRGB encoding (default 1)")
    add_output_options(e, what="export folder")
    e.set_defaults(func=_export)

    c = subparsers.add_parser(
        "compress",
        help="factorise a BTF store into ABRDF eigen-vectors x eigen-images (a compact BTF store)",
        description="Factorise a BTF by a randomized SVD streamed over texel blocks, per channel of an "
        "orthonormal opponent colour space, and write a factorised BTF store (.zarr) that every command "
        "reading a BTF accepts; prints its PSNR against the full BTF (docs/formats.md).",
    )
    c.add_argument("btf", help="BTF image set (.zarr)")
    c.add_argument("--out", required=True, help="output factorised BTF (.zarr, e.g. BTF.fact.zarr)")
    c.add_argument("--components", type=int, default=128, metavar="K",
                   help="components of the achromatic channel (default 128)")
    c.add_argument("--chroma-components", type=int, default=None, metavar="K",
                   help="components of each chromatic channel (default K/4)")
    c.add_argument("--seed", type=int, default=0, help="seed of the randomized SVD (default 0)")
    add_output_options(c, what="factorised BTF store")
    c.set_defaults(func=_compress)

    i = subparsers.add_parser(
        "import",
        help="read a UTIA BTF folder or a Bonn UBO2014 .btf file into a BTF store",
        description="Import a UTIA BTF database folder (PNG: sRGB-decoded and divided by the exposure "
        "recorded at export, else 1; EXR: linear) or a Bonn UBO2014 .btf file (FMF0, FMF1 or DFMF; "
        "docs/formats.md) into an image set of kind btf.",
    )
    i.add_argument("dir", help="UTIA BTF folder, or a UBO2014 .btf file")
    i.add_argument("--out", required=True, help="output image set (.zarr)")
    i.add_argument("--exposure", type=float, default=None, help="PNG only: divide decoded values by this")
    i.add_argument("--dtype", default="float16", choices=("float16", "float32"))
    i.add_argument("--pixel-pitch-mm", type=float, default=None)
    add_output_options(i, what="image set")
    i.set_defaults(func=_import)


def _export(args: argparse.Namespace) -> int:
    from btfscan.io._utia_btf import export_utia

    if args.format == "ubo2014":
        from btfscan.io._ubo2014 import export_ubo2014

        if args.components < 1 or (args.chroma_components is not None and args.chroma_components < 1):
            print("btfscan export: error: --components and --chroma-components must be >= 1", file=sys.stderr)
            return 2
        out = export_ubo2014(args.btf, args.out, components=args.components,
                             chroma_components=args.chroma_components, dtype=args.scalar,
                             overwrite=args.force, progress=not args.quiet)
        print_output(out)
        return 0
    if args.format == "svbrdf":
        from btfscan.reconstruct import export_svbrdf

        out = export_svbrdf(args.btf, args.out, overwrite=args.force)
        print_output(out)
        return 0
    out = export_utia(args.btf, args.out, format=args.format.split("-", 1)[1], exposure=args.exposure,
                      overwrite=args.force, bit_depth=args.bit_depth, progress=not args.quiet)
    print_output(out)
    return 0


def _compress(args: argparse.Namespace) -> int:
    from btfscan.io import compress_btf, open_imageset

    if args.components < 1 or (args.chroma_components is not None and args.chroma_components < 1):
        print("btfscan compress: error: --components and --chroma-components must be >= 1", file=sys.stderr)
        return 2
    out = compress_btf(args.btf, args.out, components=args.components, chroma_components=args.chroma_components,
                       seed=args.seed, overwrite=args.force, progress=not args.quiet)
    f = open_imageset(out)
    say(args, f"components {f.components}, {f.nbytes / 1e6:.1f} MB, PSNR against the full BTF "
              f"{f.attrs['psnr_linear_db']:.2f} dB linear")
    print_output(out)
    return 0


def _import(args: argparse.Namespace) -> int:
    from btfscan.io._utia_btf import import_utia

    if os.path.isfile(args.dir):
        from btfscan.io._ubo2014 import import_ubo2014

        out = import_ubo2014(args.dir, args.out, dtype=args.dtype, pixel_pitch_mm=args.pixel_pitch_mm,
                             overwrite=args.force, progress=not args.quiet)
        print_output(out)
        return 0

    out = import_utia(args.dir, args.out, exposure=args.exposure, dtype=args.dtype,
                      pixel_pitch_mm=args.pixel_pitch_mm, overwrite=args.force, progress=not args.quiet)
    print_output(out)
    return 0
