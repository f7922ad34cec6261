#!/usr/bin/env bash
# PySPH 1.0b2 in a venv of its own (benchmarks/peers/.venv-pysph), for
# benchmarks/peers/box3d.py. It builds from source (Cython and a C++ compiler; OpenMP where
# the compiler has it): about 3 minutes on 2 cores, built with MAKEFLAGS=-j1.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
python3 -m venv "$here/.venv-pysph"
MAKEFLAGS=-j1 "$here/.venv-pysph/bin/pip" install -q pysph==1.0b2
"$here/.venv-pysph/bin/python" -c "import pysph, compyle, cyarray; print('pysph ok')"
