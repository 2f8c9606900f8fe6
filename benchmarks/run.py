"""`make bench`: run every benchmarks/bench_*.py and collect their JSON results.

Each benchmark module has ``run(out_dir: Path) -> dict``; its result is written to
``<out>/<name>.json`` and all of them to ``<out>/summary.json``. Run one with
``python -m benchmarks.run --only reconstruct``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import platform
import sys
import time
import traceback
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("bench-results"))
    ap.add_argument("--only", nargs="*", help="benchmark names (bench_<name>.py) to run")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    names = sorted(p.stem[len("bench_"):] for p in Path(__file__).parent.glob("bench_*.py"))
    if args.only:
        names = [n for n in names if n in args.only]
    summary: dict = {"machine": {"platform": platform.platform(), "python": sys.version.split()[0],
                                 "cpus": __import__("os").cpu_count()}, "results": {}}
    failed = []
    for name in names:
        print(f"== bench {name}", flush=True)
        t0 = time.perf_counter()
        work = args.out / f"work-{name}"
        work.mkdir(exist_ok=True)
        try:
            result = importlib.import_module(f"benchmarks.bench_{name}").run(work)
        except Exception:
            traceback.print_exc()
            failed.append(name)
            result = {"error": traceback.format_exc(limit=3)}
        result["benchmark_wall_s"] = round(time.perf_counter() - t0, 2)  # the whole benchmark, setup included
        (args.out / f"{name}.json").write_text(json.dumps(result, indent=2, default=float))
        summary["results"][name] = result
        print(json.dumps(result, indent=2, default=float), flush=True)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    print(f"results in {args.out}/summary.json" + (f"; FAILED: {failed}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
