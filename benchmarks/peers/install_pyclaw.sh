#!/usr/bin/env bash
# clawpack's pyclaw in a venv of its own (benchmarks/peers/.venv-pyclaw), for
# benchmarks/godunov_sod.py. clawpack builds its Fortran Riemann solvers from PyPI's source
# distribution, so it needs gfortran: from Debian's packages where it is missing (as root).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
if ! command -v gfortran >/dev/null; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        DEBIAN_FRONTEND=noninteractive apt-get install -y -q gfortran
    else
        echo "install_pyclaw.sh: clawpack needs gfortran (Debian: apt-get install gfortran)" >&2
        exit 1
    fi
fi
python3 -m venv "$here/.venv-pyclaw"
"$here/.venv-pyclaw/bin/pip" install -q "numpy<3" "clawpack==5.14.0"
cd "$(mktemp -d)"  # pyclaw writes pyclaw.log where it is imported
"$here/.venv-pyclaw/bin/python" -c "import clawpack.pyclaw, clawpack.riemann; print('pyclaw ok')"
