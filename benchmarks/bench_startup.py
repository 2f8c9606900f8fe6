"""Start-up of the command line: ``btfscan --help`` and ``btfscan --version`` beside a bare
interpreter start (``python -c pass``), each the best of several runs in the same benchmark
(goal ≤ 0.2 s, must reach ≤ 0.3 s; the commands import a stage's dependencies only when they run).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from benchmarks.limits import interpreter_start, measure_command, row

REPEAT = 7


def run(out_dir: Path) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    bare = interpreter_start(repeat=REPEAT)
    rows, cases = [], {"interpreter": bare.to_dict()}
    for args in (["--help"], ["--version"]):
        m = measure_command([sys.executable, "-m", "btfscan", *args], repeat=REPEAT)
        cases[" ".join(args)] = m.to_dict()
        rows.append(row(f"btfscan {' '.join(args)}", work=m, limit=bare, limit_name="bare interpreter",
                        goal_s=0.2, must_s=0.3))
    res = {"benchmark": "startup", "cases": cases, "rows": rows, "load_average": list(os.getloadavg())}
    (out_dir / "bench_startup.json").write_text(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":  # pragma: no cover
    print(json.dumps(run(Path(sys.argv[1] if len(sys.argv) > 1 else "bench-results")), indent=2))
