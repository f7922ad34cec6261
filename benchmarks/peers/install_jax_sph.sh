#!/usr/bin/env bash
# JAX-SPH 0.1.0 (PyPI jax-sph) in a venv of its own (benchmarks/peers/.venv-jax-sph), for
# benchmarks/peers/box3d.py. jax-sph declares Requires-Python <= 3.11 (that is, 3.11.0), so
# pip refuses it on later 3.11 releases. --ignore-requires-python would apply to its
# dependencies too and pick numpy and scipy releases that need Python 3.12, so its
# dependencies are installed first (numpy < 2 for jaxlib 0.4.29) and jax-sph without them.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
python3 -m venv "$here/.venv-jax-sph"
pip="$here/.venv-jax-sph/bin/pip"
"$pip" install -q "jax[cpu]==0.4.29" "jaxlib==0.4.29" "numpy<2" "absl-py>=2.1.0" \
    "h5py>=3.9.0" "jraph>=0.0.6.dev0" "matscipy>=0.8.0" "omegaconf>=2.3.0" "pandas>=2.1.4" \
    "pyvista>=0.42.2"
"$pip" install -q --no-deps --ignore-requires-python jax-sph==0.1.0
"$here/.venv-jax-sph/bin/python" -c "import jax, jax_sph.solver; print('jax-sph ok, jax', jax.__version__)"
