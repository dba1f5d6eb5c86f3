#!/bin/bash
# Household tier, 400 evaluation-split cases per 9-12 condition (the shipped 100 and the next 300
# seeds of the same split): the default planner against PPG's household outcome decoder. Run from
# the repository root after `make install`; about 30 minutes of case generation and 37 of play on
# two cores.
set -e
cd "$(git rev-parse --show-toplevel)"
mkdir -p runs/cases-eval-household-400
cp -r unveiler/assets/cases/household/9-12-partial unveiler/assets/cases/household/9-12-full runs/cases-eval-household-400/
.venv/bin/unveiler make-cases --tier household --split eval --conditions 9-12-partial 9-12-full --per-condition 400 --workers 2 --out runs/cases-eval-household-400
.venv/bin/unveiler eval --policies 'sre+fcn+joint[objective=progress,obstacle_value=0.5,top_k=1]' target+ppg --tier household --conditions 9-12-partial 9-12-full --episodes 400 --cases runs/cases-eval-household-400 --max-steps 6 --no-decomposition --no-overlays --workers 2 --out reports/execution-aware/household-cases-400
