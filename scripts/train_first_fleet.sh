#!/usr/bin/env bash
# The first trained fleet, reproducible by one command: `bash scripts/train_first_fleet.sh`.
# Trains the four shipped bundles side by side (two per core on this 2-core machine), then
# evaluates them and the classical baselines on 20 held-out complex episodes and refreshes the
# README's headline table. Wall time here: about 50 min of training + 25 min of evaluation.
# Budgets are what fitted the first session's CPU; raise them (COMPLEX_STEPS=..., SIMPLE_STEPS=...)
# for better policies, after moving the old runs/ folders away (an interrupted run resumes).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
COMPLEX_STEPS=${COMPLEX_STEPS:-10000}
SIMPLE_STEPS=${SIMPLE_STEPS:-12000}
train() { nice -n 5 $PY -m services.fleet train --quiet "$@"; }
mkdir -p runs
train --scenario complex --agent ggt         --mixer qmix --seed 0 --budget-steps "$COMPLEX_STEPS" > runs/log-ggt-complex.txt 2>&1 &
train --scenario complex --agent mlp         --mixer qmix --seed 0 --budget-steps "$COMPLEX_STEPS" > runs/log-mlp-complex.txt 2>&1 &
train --scenario complex --agent transformer --mixer qmix --seed 0 --budget-steps "$COMPLEX_STEPS" > runs/log-transformer-complex.txt 2>&1 &
train --scenario simple  --agent ggt         --mixer qmix --seed 0 --budget-steps "$SIMPLE_STEPS"  > runs/log-ggt-simple.txt 2>&1 &
wait
mkdir -p benchmarks/results/eval
evaluate() { nice -n 5 $PY -m services.fleet eval --bundle "$1" --scenario complex --episodes 20 --seeds 1000-1019 --out "benchmarks/results/eval/$2" "${@:3}"; }
evaluate ggt-qmix-complex@1 ggt-qmix-complex > runs/log-eval-ggt.txt 2>&1 &
evaluate transformer-qmix-complex@1 transformer-qmix-complex > runs/log-eval-transformer.txt 2>&1 &
evaluate mlp-qmix-complex@1 mlp-qmix-complex > runs/log-eval-mlp.txt 2>&1 &
wait
evaluate baseline:boustrophedon baseline-boustrophedon > runs/log-eval-boustrophedon.txt 2>&1 &
evaluate baseline:frontier baseline-frontier > runs/log-eval-frontier.txt 2>&1 &
evaluate ggt-qmix-complex@1 ggt-qmix-complex-deployed --deployed > runs/log-eval-ggt-deployed.txt 2>&1 &
wait
$PY benchmarks/headline.py
