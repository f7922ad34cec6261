"""Wall time of ``jaxsph run sod`` on defaults, split into import, setup, compile and run.

Runs the installed command in fresh processes, each repeat in a fresh cache directory
(``XDG_CACHE_HOME``): first cold (the persistent compilation cache empty, as on a new
machine), then warm (a second run that finds the programs the first one kept), and reports
the medians of each. ``process s`` is the whole process as a user waits for it. Usage::

    python benchmarks/bench_cli_sod.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import os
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
        with tempfile.TemporaryDirectory() as cache:
            env = {**os.environ, "XDG_CACHE_HOME": cache}
            env.pop("JAXSPH_CACHE", None)
            env.pop("JAXSPH_COMPILE_CACHE", None)
            for kind in ("cold", "warm"):
                with tempfile.TemporaryDirectory() as tmp:
                    t0 = time.perf_counter()
                    subprocess.run([exe, "run", "sod", "--quiet", "--out", tmp], check=True,
                                   capture_output=True, env=env)
                    wall = time.perf_counter() - t0
                    s = json.loads((Path(tmp) / "summary.json").read_text())
                t = s["timings"]
                rows.append({"run": f"{i + 1} {kind}", "kind": kind, "process_s": wall,
                             "import_s": t["import_s"], "setup_s": t.get("setup_s", 0.0),
                             "compile_s": t["compile_s"], "run_s": t["run_s"],
                             "total_s": t["total_s"], "steps": s["steps"],
                             "l1_rho": s["l1"]["rho"]})
                print(f"done: {rows[-1]['run']}: {wall:.2f} s", flush=True)
    keys = ["process_s", "import_s", "setup_s", "compile_s", "run_s", "total_s"]
    meds = []
    for kind in ("cold", "warm"):
        mine = [r for r in rows if r["kind"] == kind]
        meds.append({"run": f"median {kind}", **{k: median([r[k] for r in mine]) for k in keys},
                     "steps": mine[0]["steps"], "l1_rho": mine[0]["l1_rho"]})
    cols = [("run", "run", ""), ("process_s", "process s", ".2f"), ("import_s", "import s", ".2f"),
            ("setup_s", "setup s", ".2f"), ("compile_s", "compile s", ".2f"),
            ("run_s", "run s", ".2f"), ("total_s", "in-run total s", ".2f"),
            ("steps", "steps", "d"), ("l1_rho", "L1(rho)", ".3e")]
    print(table(rows + meds, cols))
    path = write_json("cli_sod", {"machine": machine(), "runs": rows, "median_cold": meds[0],
                                  "median_warm": meds[1]})
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
