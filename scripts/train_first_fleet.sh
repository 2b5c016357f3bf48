#!/usr/bin/env bash
# The trained fleet, reproducible by one command: `bash scripts/train_first_fleet.sh`.
# Recipe v2 (the @2 bundles): DQfD-style demonstrations. Each run first lets the frontier
# planner (services/policy/baselines.py, the same code `fleet up` runs as baseline:frontier)
# act for DEMO_STEPS env steps, pretrains on those demonstrations (TD + large-margin loss),
# then collects ε-greedy (ε 0.1 → 0.02) with the margin term kept on the demo rows.
# The three complex runs (GGT, Standard TransQMIX, MLP-QMIX) share one recipe and budget and
# run side by side on this 2-core machine; then they are evaluated on 20 held-out complex
# episodes and the README's headline table is refreshed.
# Wall time here: about 55 min of training + 10 min (simple, beside the first evaluations) + 35 min of
# evaluation (see docs/training.md).
# Raise COMPLEX_STEPS / DEMO_STEPS for better policies (new RUNS folder, or an interrupted
# run resumes from its checkpoint).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
COMPLEX_STEPS=${COMPLEX_STEPS:-20800}
DEMO_STEPS=${DEMO_STEPS:-4800}
PRETRAIN_UPDATES=${PRETRAIN_UPDATES:-1500}
RUNS=${RUNS:-runs/v2}
RECIPE=(--recipe dqfd --set "task.demo_steps=$DEMO_STEPS" --set "algorithm.pretrain_updates=$PRETRAIN_UPDATES")
SIMPLE_STEPS=${SIMPLE_STEPS:-9600}
train() { nice -n 5 $PY -m services.fleet train --quiet --scenario complex --mixer qmix --seed 0 --budget-steps "$COMPLEX_STEPS" "${RECIPE[@]}" "$@"; }
mkdir -p "$RUNS"
train --agent ggt         --out "$RUNS/complex-ggt-qmix-s0"         > "$RUNS/log-ggt-complex.txt" 2>&1 &
train --agent transformer --out "$RUNS/complex-transformer-qmix-s0" > "$RUNS/log-transformer-complex.txt" 2>&1 &
train --agent mlp         --out "$RUNS/complex-mlp-qmix-s0"         > "$RUNS/log-mlp-complex.txt" 2>&1 &
wait
# the simple-scenario bundle (`fleet up --scenario simple`), same recipe, 4 demo rounds of 4 × 300 steps + 4 online rounds
nice -n 5 $PY -m services.fleet train --quiet --scenario simple --agent ggt --mixer qmix --seed 0 --budget-steps "$SIMPLE_STEPS" "${RECIPE[@]}" \
  --out "$RUNS/simple-ggt-qmix-s0" > "$RUNS/log-ggt-simple.txt" 2>&1 &
version() { $PY -c "import json,sys; print(json.load(open(sys.argv[1]))['bundle'])" "$RUNS/complex-$1-qmix-s0/bundle.json"; }
mkdir -p benchmarks/results/eval
evaluate() { nice -n 5 $PY -m services.fleet eval --bundle "$1" --scenario complex --episodes 20 --seeds 1000-1019 --out "benchmarks/results/eval/$2" "${@:3}"; }
evaluate "$(version ggt)" ggt-qmix-complex > "$RUNS/log-eval-ggt.txt" 2>&1 &
evaluate "$(version ggt)" ggt-qmix-complex-deployed --deployed > "$RUNS/log-eval-ggt-deployed.txt" 2>&1 &
wait
evaluate "$(version transformer)" transformer-qmix-complex > "$RUNS/log-eval-transformer.txt" 2>&1 &
evaluate "$(version mlp)" mlp-qmix-complex > "$RUNS/log-eval-mlp.txt" 2>&1 &
wait
if [ "${BASELINES:-1}" = 1 ]; then
  evaluate baseline:frontier baseline-frontier > "$RUNS/log-eval-frontier.txt" 2>&1 &
  evaluate baseline:frontier baseline-frontier-deployed --deployed > "$RUNS/log-eval-frontier-deployed.txt" 2>&1 &
  wait
  evaluate baseline:boustrophedon baseline-boustrophedon > "$RUNS/log-eval-boustrophedon.txt" 2>&1
fi
wait
$PY benchmarks/headline.py
