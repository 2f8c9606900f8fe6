"""``btfscan view``: the WebGL2 BTF viewer served on localhost (``docs/viewer.md``)."""

from __future__ import annotations

import argparse
import sys


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number 0-65535, got {text!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port number 0-65535, got {v}")
    return v


def _view(args: argparse.Namespace) -> int:
    from btfscan import UsageError
    from btfscan.web import open_browser, serve, viewer_app

    if not 1 <= args.components <= 64:
        raise UsageError(f"--components must lie in 1..64, got {args.components}")
    paths = [args.btf] + ([args.btf2] if args.btf2 else [])
    if not args.quiet:
        print("preparing the viewer (a dense BTF is factorised once, then cached)…", file=sys.stderr, flush=True)
    app = viewer_app(paths, components=args.components, progress=not args.quiet, method=args.method,
                     cosine=args.cosine)

    def started(url: str) -> None:
        print(url, flush=True)
        if not args.quiet:
            print("serving the viewer; press Ctrl-C to stop", file=sys.stderr, flush=True)
        if not args.no_browser:
            open_browser(url)

    serve(app, host=args.host, port=args.port, on_start=started,
          log_level="error" if args.quiet else "warning")
    return 0


def register(subparsers) -> None:
    from btfscan.cli import add_output_options

    p = subparsers.add_parser(
        "view",
        help="view one or two BTFs or slice sets in the browser (WebGL2)",
        description="Serve a page on this machine that renders the BTF with WebGL2 on a plane, a sphere or "
        "a draped cloth under a point, directional or environment light (docs/viewer.md): drag to move "
        "the light, right-drag to orbit, the wheel to zoom down to single texels, click a texel for its "
        "ABRDF (paper Fig. 1-b) and the slice samples it came from. The BTF goes to the GPU factorised "
        "(eigen-images × ABRDF eigen-vectors, docs/formats.md); a dense store is factorised on load "
        "with --components terms. A slice set (btfscan process or sparse) is rendered straight from its "
        "samples, the reconstruction (--method) applied in the shader. Two stores are shown side by side "
        "with one light and camera. The URL is printed on stdout; Ctrl-C stops the server.",
    )
    p.add_argument("btf", metavar="BTF", help="BTF store (dense or factorised) or slice set (.zarr)")
    p.add_argument("btf2", metavar="BTF2", nargs="?",
                   help="a second BTF or slice set shown beside the first (e.g. the reference and a reconstruction)")
    p.add_argument("--port", type=_port, default=0, help="TCP port (default 0: any free port)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1, this machine only)")
    p.add_argument("--no-browser", action="store_true", help="do not open a browser; just print the URL")
    p.add_argument("--components", type=int, default=16,
                   help="K of the factorisation of a dense store (achromatic terms; K/4 per chromatic channel; "
                   "default 16)")
    p.add_argument("--method", default="additive", choices=("additive", "isotropic"),
                   help="slice mode: the linear reconstruction applied in the shader (docs/reconstruction.md)")
    p.add_argument("--cosine", action="store_true",
                   help="slice mode: interpolate the samples divided by cos θi, as btfscan reconstruct --cosine")
    add_output_options(p, writes=False)
    p.set_defaults(func=_view)
