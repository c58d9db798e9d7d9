#!/usr/bin/env bash
# The wheels a GPU machine's image lacks (keygnet's dependencies beyond numpy, scipy, numba, torch, opencv, imageio,
# matplotlib, tqdm and pyyaml, which it has), for CPython 3.12 on x86-64, at the versions installed in .venv, into
# .whl/ (ignored by git). benchmarks/device_checks.sh installs them there. Run from the repository root:
#     bash benchmarks/device_wheels.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
mkdir -p .whl
for pkg in pykdtree trimesh embreex; do
    ver=$("$PY" -c "import importlib.metadata as m; print(m.version('$pkg'))")
    python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
        --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
        --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d .whl "$pkg==$ver"
done
ls -l .whl
