"""`make bench`: run every benchmarks/bench_*.py and collect their JSON results.

Each benchmark module has ``run(out_dir: Path) -> dict``; its result is written to
``<out>/<name>.json`` and all of them to ``<out>/summary.json``. Run one with
``python -m benchmarks.run --only reconstruct``.

A benchmark that measures a row of work beside its limit (``benchmarks/limits.py``: ``row``,
``plain_write``, ``decode_videos``, ``encode_frames``, ``interpreter_start``) returns them as
``result["rows"]``; all rows go into ``summary.json`` (``"rows"``) and are printed as one table
(work, limit, ratio, peak memory, goal and "must reach", pass/fail) at the end.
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
    rows = [dict(r, benchmark=name) for name, res in summary["results"].items() for r in res.get("rows", [])]
    summary["rows"] = rows
    summary["load_average_at_end"] = [round(v, 2) for v in __import__("os").getloadavg()]
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    if rows:
        from benchmarks.limits import format_rows

        print(format_rows(rows))
        missed = [r["name"] for r in rows if r.get("must_met") is False]
        if missed:
            print(f"must reach missed: {missed}")
    print(f"results in {args.out}/summary.json" + (f"; FAILED: {failed}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
