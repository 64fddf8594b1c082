#!/usr/bin/env bash
# The default expert pairs, seeds 0-2, every shipped torch plant, into outputs/sweep_default: one run at a time, each
# with its two processes (parallel=true), so every wall time is the one a user sees on the machine; then each run's
# exported controllers re-simulated on 5,000 fresh states (benchmarks/resimulate.py).
#   bash benchmarks/default_sweep.sh [ROOT] && python -m cocktail.report ROOT && python benchmarks/proof_table.py ROOT/*_[0-9]
set -euo pipefail
root=${1:-outputs/sweep_default}
mkdir -p "$root"
for seed in 0 1 2; do
  for system in oscillator threed threed_release cartpole; do
    run="$root/${system}_$seed"
    python -m cocktail.main "system=$system" "seed=$seed" "hydra.run.dir=$run" > "$run.out" 2>&1
    python benchmarks/resimulate.py "$run" > "$run.resim"
  done
done
