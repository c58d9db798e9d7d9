#!/usr/bin/env bash
# The GPU checks as one command, for a CUDA machine with PyTorch (after benchmarks/device_wheels.sh here, with .whl
# carried): the competence gate's estimator at the `paper` preset's regressor size on the bench's sensor-model test
# scenes (experiments/estimator_study.py, offset MIMO: first network, then its refiner), then the fused EdgeConv
# checks and the paper-preset KeyGNet step at B 32 (benchmarks/gpu_check.py). Results into $OUT (or ./device_out).
#     bash benchmarks/device_checks.sh [gate|step|all]      # all by default; each part has its own time limit
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-device_out}
mkdir -p "$OUT"
PY=${PY:-python3}
export PYTHONPATH=$PWD
if ! "$PY" -c "import trimesh, pykdtree, embreex" 2>/dev/null; then  # the image lacks them: the carried wheels
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl/*.whl \
        || { echo "device_checks: no wheels in .whl (bash benchmarks/device_wheels.sh, then carry .whl)" >&2; exit 2; }
    export PYTHONPATH=/tmp/site:$PWD
fi
export PYTHONUNBUFFERED=1
what=${1:-all}
rc=0
if [[ $what == all || $what == gate ]]; then
    # the log (progress bars and all) to $OUT/gate.log; the table at the end
    timeout "${GATE_S:-420}" "$PY" experiments/estimator_study.py --scheme offset --mode mimo --test sensor \
        --device "${DEVICE:-cuda}" --threads 8 --variants ${GATE_VARIANTS:-paper paper_refiner} --out /tmp/estimator_study \
        >"$OUT/gate.log" 2>&1 || rc=1
    tr '\r' '\n' <"$OUT/gate.log" | grep -v '%|' | tail -25
    cp /tmp/estimator_study/offset_mimo_sensor.md /tmp/estimator_study/offset_mimo_sensor.json "$OUT"/ 2>/dev/null
fi
if [[ $what == all || $what == step ]]; then
    timeout "${STEP_S:-150}" "$PY" benchmarks/gpu_check.py --out "$OUT/gpu_check.json" --reps 3 || rc=1
fi
exit $rc
