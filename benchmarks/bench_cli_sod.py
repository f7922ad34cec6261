"""Wall time of ``jaxsph run sod`` on defaults, split into import, setup, compile and run.

Runs the installed command several times in fresh processes (nothing cached between
them) and reports medians. Usage::

    python benchmarks/bench_cli_sod.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from _common import machine, median, table, write_json


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    exe = shutil.which("jaxsph")
    if exe is None:
        raise SystemExit("the jaxsph command is not on PATH: pip install . first")
    rows = []
    for i in range(args.repeats):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            subprocess.run([exe, "run", "sod", "--quiet", "--out", tmp], check=True,
                           capture_output=True)
            wall = time.perf_counter() - t0
            s = json.loads((Path(tmp) / "summary.json").read_text())
        t = s["timings"]
        rows.append({"run": i + 1, "process_s": wall, "import_s": t["import_s"],
                     "setup_s": t.get("setup_s", 0.0), "compile_s": t["compile_s"],
                     "run_s": t["run_s"], "total_s": t["total_s"], "steps": s["steps"],
                     "l1_rho": s["l1"]["rho"]})
    keys = ["process_s", "import_s", "setup_s", "compile_s", "run_s", "total_s"]
    med = {"run": "median", **{k: median([r[k] for r in rows]) for k in keys},
           "steps": rows[0]["steps"], "l1_rho": rows[0]["l1_rho"]}
    cols = [("run", "run", ""), ("process_s", "process s", ".2f"), ("import_s", "import s", ".2f"),
            ("setup_s", "setup s", ".2f"), ("compile_s", "compile s", ".2f"),
            ("run_s", "run s", ".2f"), ("total_s", "in-run total s", ".2f"),
            ("steps", "steps", "d"), ("l1_rho", "L1(rho)", ".3e")]
    print(table(rows + [med], cols))
    path = write_json("cli_sod", {"machine": machine(), "runs": rows, "median": med})
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
