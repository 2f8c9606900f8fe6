"""``btfscan reconstruct``: slice set -> 81×81 BTF."""

from __future__ import annotations

import argparse

from btfscan._errors import BtfscanError, UsageError
from btfscan.cli import add_output_options, print_output


def _reconstruct(args: argparse.Namespace) -> int:
    from btfscan.reconstruct import get_method, reconstruct

    try:
        get_method(args.method)  # an unknown name is a usage error; the message lists the registry
    except BtfscanError as exc:
        raise UsageError(str(exc)) from None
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
        overwrite=args.force,
        **options,
    )
    print_output(path)
    return 0


def register(subparsers) -> None:
    from btfscan.reconstruct import METHODS

    p = subparsers.add_parser(
        "reconstruct",
        help="reconstruct the 81×81 BTF from a slice set",
        description="Reconstruct the 6561-image BTF (UTIA sampling) of a slice set (paper §III; docs/reconstruction.md). Methods: "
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
    add_output_options(p, what="BTF store")
    p.set_defaults(func=_reconstruct)
