#!/usr/bin/env bash
# The paper's setting (issue 13): its mediocre expert pairs, seeds 0-2, every stage, into outputs/sweep_paper.
# The 3-D row runs on threed_release (the authors' released step) with the paper's own pair, a DDPG expert and the
# release's polynomial controller; the printed threed beside it with two DDPG experts (its polynomial keeps 0.8%).
#   bash benchmarks/paper_sweep.sh && python -m cocktail.report outputs/sweep_paper
set -euo pipefail
root=${1:-outputs/sweep_paper}
# one job per core already; PPO for its whole budget, as the paper's Table I was measured (no early stop)
common=(seed=0,1,2 hydra/launcher=joblib hydra.launcher.n_jobs=2 parallel=false mix.patience=null switch.patience=null)
python -m cocktail.main -m system=oscillator,cartpole,threed "expert=[paper_a,paper_b]" "${common[@]}" \
  "hydra.sweep.dir=$root/pairs"
python -m cocktail.main -m system=threed_release "expert=[paper_a,polynomial_threed]" "${common[@]}" \
  "hydra.sweep.dir=$root/release"
