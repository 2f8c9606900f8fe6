"""``btfscan batch``: process and reconstruct many captures on a Dask cluster."""

from __future__ import annotations

import argparse


def _batch(args: argparse.Namespace) -> int:
    from btfscan import UsageError
    from btfscan.batch import run_batch
    from btfscan.cli import print_output, say

    if args.workers < 1:
        raise UsageError(f"--workers must be at least 1, got {args.workers}")
    if args.threads < 1:
        raise UsageError(f"--threads must be at least 1, got {args.threads}")
    from btfscan.reconstruct import METHODS

    if args.method not in METHODS:
        raise UsageError(f"--method {args.method!r} is not a reconstruction method; known: {', '.join(METHODS)}")

    def report(r, step: str) -> None:
        status = getattr(r, step)
        if status == "done":
            say(args, f"{r.capture.name}: {step} done in {getattr(r, step + '_s'):.1f} s")
        elif status == "skipped":
            say(args, f"{r.capture.name}: {step} already complete, skipped")
        else:
            say(args, f"{r.capture.name}: {step} failed: {r.error}")

    results = run_batch(args.captures, args.out, scheduler=args.scheduler, method=args.method,
                        workers=args.workers, threads_per_worker=args.threads, progress=not args.quiet,
                        overwrite=args.force, report=report)
    for r in results:
        print_output(r.btf)
    return 0


def register(subparsers) -> None:
    from btfscan.cli import add_output_options

    p = subparsers.add_parser(
        "batch",
        help="process and reconstruct many captures on a Dask cluster",
        description="Process (btfscan process, docs/processing.md) and reconstruct (btfscan reconstruct, "
        "docs/reconstruction.md) every capture folder into OUT/<capture name>/ (slices.zarr, btf.zarr and "
        "batch.json, the record of the request), on a local Dask cluster or the one at --scheduler. "
        "Resumable: a capture whose outputs are complete for the same request is skipped, one whose "
        "processing finished is only reconstructed, an interrupted one is redone from its stage cache. "
        "The stores are the ones the single commands write with the same settings. Prints the path of "
        "each BTF.",
    )
    p.add_argument("captures", nargs="+", metavar="CAPTURE", help="capture folders (docs/capture-format.md)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder: one subfolder per capture")
    p.add_argument("--scheduler", default=None, metavar="ADDR",
                   help="address of a dask.distributed scheduler (e.g. tcp://host:8786) whose workers see the "
                   "captures and --out at the same paths (default: a local cluster of --workers processes)")
    p.add_argument("--method", default="additive",
                   help="reconstruction method (btfscan reconstruct --help lists them; default: %(default)s)")
    p.add_argument("--workers", type=int, default=2, metavar="N",
                   help="worker processes of the local cluster (default: %(default)s)")
    p.add_argument("--threads", type=int, default=1, metavar="N",
                   help="threads each worker gives one capture's processing and reconstruction (default: %(default)s)")
    add_output_options(p, what="capture's outputs")
    p.set_defaults(func=_batch)
