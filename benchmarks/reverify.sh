#!/usr/bin/env bash
# Re-run the verify and report stages of every run under the given (multi)run dirs, with each run's own overrides.
#   bash benchmarks/reverify.sh outputs/sweep_default outputs/sweep_lqr
set -euo pipefail
for root in "$@"; do
  for results in $(find "$root" -name results.json | sort); do
    run=$(dirname "$results")
    mapfile -t overrides < <(python -c "import yaml,sys; print('\n'.join(o for o in yaml.safe_load(open(sys.argv[1])) if not o.startswith(('stage=', 'hydra.run.dir='))))" "$run/.hydra/overrides.yaml")
    for stage in verify report; do
      python -m cocktail.main "${overrides[@]}" stage=$stage "hydra.run.dir=$run" > /dev/null 2>&1 || { echo "FAILED: $run $stage"; exit 1; }
    done
    echo "done: $run"
  done
done
