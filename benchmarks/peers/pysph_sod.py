"""PySPH (PyPI pysph 1.0b2) on Sod's shock tube, for ``benchmarks/pareto.py``.

Run in its own venv (``install_pysph.sh``). PySPH's own example
(``pysph.examples.gas_dynamics.sod_shocktube``: x in [-0.5, 0.5] with mirror walls,
``nl`` particles on the left at equal mass, gamma 1.4, h = hdx dx), with its scheme's stock
parameters, run to t = 0.2 (the example stops at 0.15) with its fixed step (1e-4) or, with
``--adaptive``, its adaptive step at ``--cfl``. Prints one JSON line: the scheme, the
particle count, the positions and densities at the end, and the wall time of ``app.run()``
(the first run of a scheme also compiles its generated code, cached in ~/.pysph, so
``--warmup`` runs it once first, at the smallest size).

Usage: python pysph_sod.py --scheme adke --nl 640 [--adaptive --cfl 0.3] [--warmup]
"""

import argparse
import json
import os
import sys
import tempfile
import time

my = argparse.ArgumentParser(add_help=False)
my.add_argument("--nl", type=int, default=640)
my.add_argument("--scheme", default="adke")
my.add_argument("--t-end", type=float, default=0.2)
my.add_argument("--adaptive", action="store_true")
my.add_argument("--cfl", type=float, default=0.3)
my.add_argument("--warmup", action="store_true")
ARGS, _ = my.parse_known_args()

from pysph.examples.gas_dynamics.sod_shocktube import SodShockTube  # noqa: E402


class Sod(SodShockTube):
    def consume_user_options(self):
        super().consume_user_options()
        self.tf = ARGS.t_end


def once(nl: int) -> dict:
    out = tempfile.mkdtemp()
    argv = ["--scheme", ARGS.scheme, "--nl", str(nl), "-d", out, "--disable-output", "-q"]
    if ARGS.adaptive:
        argv += ["--adaptive-timestep", "--cfl", str(ARGS.cfl)]
    app = Sod(fname="sod")
    sys.argv = ["sod"] + argv
    t0 = time.perf_counter()
    app.run(argv)
    wall = time.perf_counter() - t0
    f = [pa for pa in app.particles if pa.name == "fluid"][0]
    real = f.tag == 0  # the mirror walls' ghost copies are not the fluid's own
    return {"scheme": ARGS.scheme, "nl": nl, "particles": int(real.sum()),
            "time": float(app.solver.t), "steps": int(app.solver.count), "wall_s": wall,
            "x": f.x[real].tolist(), "rho": f.rho[real].tolist(), "adaptive": ARGS.adaptive,
            "cfl": ARGS.cfl if ARGS.adaptive else None}


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if ARGS.warmup:
        once(max(ARGS.nl // 8, 40))
    print("RESULT " + json.dumps(once(ARGS.nl)))
