#!/usr/bin/env bash
# The safety campaigns of issue 10: every stress family (and the default family) with the
# sampled LFGC and the CasADi-refined variant, on two seeds, through the campaign runner.
#   bash experiments/stress_campaigns.sh [N] [SEEDS] [VARIANTS] [OUT]
# defaults: N=1000, SEEDS="0 1", VARIANTS=lfgc,refined-ipopt, OUT=results/stress.
# Re-running resumes (finished episodes are skipped). --nlp-time-budget 10 makes the
# refined variant's outcomes independent of the machine's load (docs/refinement.md).
set -euo pipefail
cd "$(dirname "$0")/.."
N=${1:-1000}
SEEDS=${2:-"0 1"}
VARIANTS=${3:-lfgc,refined-ipopt}
OUT=${4:-results/stress}
WORKERS=${WORKERS:-2}
for seed in $SEEDS; do
  for family in default weaving dense_slow trucks noise; do
    cfg=experiments/configs/stress_${family}.json
    [ "$family" = default ] && cfg=experiments/configs/default.json
    python experiments/campaign.py --n "$N" --variants "$VARIANTS" --seed "$seed" \
      --workers "$WORKERS" --no-progress --nlp-time-budget 10 --config "$cfg" \
      --out "$OUT/$family-seed$seed" | tail -n 8
  done
done
