"""``btfscan tile``: the seamless tile of a BTF (paper §IV-C)."""

from __future__ import annotations

import argparse
import sys


def _size(text: str) -> int | tuple[int, int]:
    try:
        parts = [int(v) for v in text.lower().replace("x", ",").split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N or HxW texels, got {text!r}") from None
    if len(parts) == 1 and parts[0] >= 2:
        return parts[0]
    if len(parts) == 2 and min(parts) >= 2:
        return parts[0], parts[1]
    raise argparse.ArgumentTypeError(f"expected N or HxW texels (each >= 2), got {text!r}")


def _tile(args: argparse.Namespace) -> int:
    from btfscan import UsageError
    from btfscan.io import open_imageset
    from btfscan.tile import tile_btf

    if args.overlap is not None and args.overlap < 1:
        raise UsageError(f"--overlap must be at least 1 texel, got {args.overlap}")

    origin = None
    if args.origin is not None:
        try:
            origin = tuple(int(v) for v in args.origin.split(","))
        except ValueError:
            origin = ()
        if len(origin) != 2 or min(origin) < 0:
            raise UsageError(f"--origin must be ROW,COL (texels, >= 0), got {args.origin!r}")
    path = tile_btf(args.btf, args.out, size=args.size, method=args.method, overlap=args.overlap,
                    origin=origin, progress=not args.quiet, overwrite=args.force)
    info = open_imageset(path).attrs["tile"]
    if not args.quiet:
        per = ", ".join("none" if p is None else f"{p:.2f}" for p in info["period_texels"])
        b, a = info["seam_energy"]["before"], info["seam_energy"]["after"]
        print(f"tile {info['size'][0]}×{info['size'][1]} texels at (row, col) {tuple(info['origin'])} of "
              f"{info['source_size'][0]}×{info['source_size'][1]}; period found (rows, cols): {per}", file=sys.stderr)
        print(f"seam energy (wrap-around / inside, 1 = like the interior): plain cut {b['ratio']:.2f} "
              f"(x {b['ratio_x']:.2f}, y {b['ratio_y']:.2f}) -> {info['seam_method']} {a['ratio']:.2f} "
              f"(x {a['ratio_x']:.2f}, y {a['ratio_y']:.2f})", file=sys.stderr)
    print(path)
    return 0


def register(subparsers) -> None:
    from btfscan.tile import METHODS

    p = subparsers.add_parser(
        "tile",
        help="cut the smallest seamless repetitive tile of a BTF",
        description="Find the smallest repetitive tile near the sample's centre, one cut shared by all "
        "images (paper §IV-C), make its wrap-around edges seamless and write it as a new image set; "
        "the tile (origin, size, period found, seam method, seam energies before and after) is "
        "recorded in the store's 'tile' attribute.",
    )
    p.add_argument("btf", help="BTF (or slice set) image set (.zarr)")
    p.add_argument("--out", required=True, help="output image set (.zarr)")
    p.add_argument("--size", type=_size, default=None, metavar="N|HxW",
                   help="force the tile size in texels (default: the period found)")
    p.add_argument("--method", choices=METHODS, default="seam",
                   help="wrap-around edges: seam (minimum-error seams, default), blend (cross-fade), cut (none)")
    p.add_argument("--overlap", type=int, default=None, metavar="N",
                   help="width of the seam bands in texels (default a quarter of the tile, 1-16)")
    p.add_argument("--origin", default=None, metavar="ROW,COL",
                   help="force the tile's first texel (default: searched near the centre)")
    p.add_argument("--quiet", action="store_true", help="no progress bars or messages")
    p.add_argument("--force", action="store_true", help="replace an existing output written by btfscan")
    p.set_defaults(func=_tile)
