#!/usr/bin/env bash
# Why V2X-AHD trails in the issue 9 benchmark (docs/results_discussion.md, "Why V2X-AHD
# trails"): the benchmark's v2xahd run retrained with one factor changed at a time, same warm start, same 776
# iterations, same test evaluation (every 5th frame of the 12 test scenarios, protocol v2).
#   identity        MSA at dim = the 96 input channels with its identity init (fusion.init), so
#                   the head warm-starts whole instead of behind a random 96 -> 64 projection
#   no_kd           distillation off (lambda_kd 0, no teacher), MSA as in the benchmark
#   identity_no_kd  both
# Usage: bench/diagnose_v2xahd.sh [BENCH_OUT=runs/bench] [OUT=runs/diagnose_v2xahd] [DATA=data/benchmark_v2]
# Needs the benchmark's warm-start sources (BENCH_OUT/runs/pre_none, pre_early). Two runs at a
# time, one thread each; ~15 min per pair on a 2-core CPU.
set -euo pipefail
BENCH=${1:-runs/bench}
OUT=${2:-runs/diagnose_v2xahd}
DATA=${3:-data/benchmark_v2}
PY=${PYTHON:-.venv/bin/python}
ITERS=$("$PY" -c "import json,sys; print(json.load(open(sys.argv[1]))['iterations_per_run'])" "$BENCH/plan.json")
INIT="train.init_from=[\"$BENCH/runs/pre_none/last.pt\",\"$BENCH/runs/pre_early/last.pt\"]"
declare -A SETS=(
  [identity]="--set fusion.dim=96 --set fusion.init=identity"
  [no_kd]="--set loss.lambda_kd=0 --set train.teacher_mode=\"off\""
  [identity_no_kd]="--set fusion.dim=96 --set fusion.init=identity --set loss.lambda_kd=0 --set train.teacher_mode=\"off\""
)
mkdir -p "$OUT"
train() {  # id
  local id=$1
  [[ -f "$OUT/$id/last.pt" && -f "$OUT/$id/summary.json" ]] && return 0
  # shellcheck disable=SC2086
  "$PY" -m v2x_ahd_ros.train.cli --config config/methods/v2xahd.yaml --data "$DATA/train" \
    --out "$OUT/$id" --epochs 1000 --no-progress --device cpu --threads 1 --max-iters "$ITERS" \
    --set "$INIT" ${SETS[$id]} > "$OUT/$id.train.log" 2>&1
}
evaluate() {  # id
  local id=$1
  [[ -f "$OUT/$id.eval.json" ]] && return 0
  "$PY" -m v2x_ahd_ros.eval.cli --checkpoint "$OUT/$id/last.pt" --bags "$DATA"/test/test_* \
    --fusion-mode intermediate --protocol v2 --eval-range -51.2 -25.6 -3 51.2 25.6 3 \
    --frame-stride 5 --out-json "$OUT/$id.eval.json" > "$OUT/$id.eval.log" 2>&1
}
train identity & train no_kd & wait
train identity_no_kd & evaluate identity & wait
evaluate no_kd & evaluate identity_no_kd & wait
for id in identity no_kd identity_no_kd; do
  "$PY" - "$OUT/$id.eval.json" "$id" <<'EOF'
import json, sys
d = json.load(open(sys.argv[1]))
print(sys.argv[2], json.dumps(d.get("ap", d))[:200])
EOF
done
