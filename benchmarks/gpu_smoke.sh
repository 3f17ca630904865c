#!/usr/bin/env bash
# Every CUDA path of sparsekit once, in a few minutes on one GPU: a short dense training and a
# store3d fine-tune in bf16, their evaluations, and the benchmark table of all four strategies.
#
#   benchmarks/gpu_smoke.sh [OUT]              # OUT defaults to runs/gpu-smoke
#   DEVICE=cpu BF16=false benchmarks/gpu_smoke.sh OUT   # rehearse the steps on a CPU (one
#                                              # without bf16 units runs bf16 ~15x slower)
#   PY=.venv/bin/python benchmarks/gpu_smoke.sh
#
# The package must be installed where PY imports it (its strategies register by entry point):
# `pip install --no-deps --no-build-isolation -e .` on a machine that has the dependencies.
# The trainings are far too short to detect anything; what they show is that every step runs
# on the device and finishes. The bench lines (OUT/bench.jsonl) are the figures to report.
set -euo pipefail

OUT=${1:-runs/gpu-smoke}
DEVICE=${DEVICE:-cuda}
BF16=${BF16:-true}
PY=${PY:-python3}
SK=("$PY" -m sparsekit)
# The demo's world: 8 training scenes and 1 validation scene.
WORLD=(--set data.train_scenes=8 --set data.val_scenes=1 --set "train.device=\"$DEVICE\"")
SHORT=(--set train.steps=30 --set train.max_minutes=0 --set train.log_every=10
       --set train.checkpoint_every=10 --set train.lr_warmup_steps=5)

mkdir -p "$OUT"
"$PY" -c "import torch; print('torch', torch.__version__, '| cuda', torch.cuda.is_available(), \
'|', torch.cuda.get_device_name(0) if torch.cuda.is_available() else 'no GPU')"

echo "== dense tiny: 30 steps from scratch, bf16=$BF16"
"${SK[@]}" train recipes/tiny/dense.toml --out "$OUT/dense" "${WORLD[@]}" "${SHORT[@]}" \
    --set train.bf16=$BF16
"${SK[@]}" eval recipes/tiny/dense.toml --checkpoint "$OUT/dense/final.pt" --out "$OUT/dense/eval" \
    "${WORLD[@]}"

echo "== store3d-1/2 tiny: 30 steps fine-tuned from the shipped checkpoint, bf16=$BF16"
"${SK[@]}" train recipes/tiny/store3d-1_2.toml --out "$OUT/store3d" "${WORLD[@]}" "${SHORT[@]}" \
    --set strategy.warmup_steps=10 --set train.bf16=$BF16
"${SK[@]}" eval recipes/tiny/store3d-1_2.toml --checkpoint "$OUT/store3d/final.pt" \
    --out "$OUT/store3d/eval" "${WORLD[@]}"

echo "== benchmark preset: every strategy at 1/2, 1/3, 1/10 against dense, batch 1"
"${SK[@]}" bench recipes/bench/dense.toml recipes/bench/{random,dynamicvit,toc3d,store3d}-1_{2,3,10}.toml \
    --device "$DEVICE" --repeats "${REPEATS:-20}" --warmup 3 --json | tee "$OUT/bench.jsonl"
"$PY" - "$OUT/bench.jsonl" <<'EOF'
import json, sys

rows = [json.loads(line) for line in open(sys.argv[1])]
dense = rows[0]
print(f"{'recipe':40} {'total ms':>9} {'speed-up':>9} {'FLOP x':>7} {'wall/FLOP':>9}")
for r in rows:
    wall = dense["latency_ms"]["total"] / r["latency_ms"]["total"]
    flop = dense["gflops"]["total"] / r["gflops"]["total"]
    print(f"{r['recipe']:40} {r['latency_ms']['total']:9.1f} {wall:9.2f} {flop:7.2f} {wall / flop:9.2f}")
EOF
echo "gpu smoke: done in $OUT"
