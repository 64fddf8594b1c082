#!/bin/bash
# The ReLU-stability term on a finished run (docs/verification.md, "A kappa* provable under attack"):
#     bash benchmarks/stability_sweep.sh RUN W [W ...]
# For each weight W, a copy RUN_stabW of the run dir is refined with refine.stability_weight=W and exported; its
# kappa* is certified clean and at eps 0.05 and 0.1 (into RUN_stabW/verify_stab, the run's controllers linked there for
# benchmarks/resimulate_certified.py) and re-simulated on 5,000 fresh states (benchmarks/resimulate.py).
# W=0 gives the default refinement of the same run dir. More refine settings: EXTRA="refine.stability_frac=0.05"
# (the copy is then RUN_stabW_<settings>).
set -euo pipefail
RUN=${1:?usage: bash benchmarks/stability_sweep.sh RUN W [W ...]}
shift
overrides=$(python -c "from omegaconf import OmegaConf; print(' '.join(o for o in OmegaConf.load('$RUN/.hydra/overrides.yaml') if not o.startswith(('stage=', 'hydra.', 'parallel', 'refine.stability_weight'))))")
for W in "$@"; do
  R=${RUN%/}_stab$W${EXTRA:+_${EXTRA//[ =]/_}}
  rm -rf "$R" && cp -r "$RUN" "$R"
  for stage in refine export; do
    python -m cocktail.main $overrides stage=$stage refine.stability_weight=$W ${EXTRA:-} parallel=false \
      hydra.run.dir="$R"
  done
  system=$(python -c "import json; print(json.load(open('$R/stages/config.json'))['system.name'])")
  python -m cocktail.verify system=$system verifier=certified "verifier.certified.eps=[0.05,0.1]" \
    verifier.path="$R/controllers/kappa_star.onnx" hydra.run.dir="$R/verify_stab"
  ln -sfn ../controllers "$R/verify_stab/controllers"
  python benchmarks/resimulate.py "$R"
done
