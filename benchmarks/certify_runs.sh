#!/usr/bin/env bash
# The certified safe rate of kappa_D, kappa* and direct of every run under the given (multi)run dirs, each with its
# run's own overrides, into <run>/certified/<controller>/verification.json (the run's own files are left alone).
#   bash benchmarks/certify_runs.sh outputs/sweep_default
set -euo pipefail
for root in "$@"; do
  for results in $(find "$root" -name results.json | sort); do
    run=$(dirname "$results")
    mapfile -t overrides < <(python -c "import yaml,sys; print('\n'.join(o for o in yaml.safe_load(open(sys.argv[1])) if not o.startswith(('stage=', 'hydra.', 'verifier'))))" "$run/.hydra/overrides.yaml")
    for name in kappa_D kappa_star direct; do
      path="$run/controllers/$name.pt"
      [ -f "$path" ] || continue
      python -m cocktail.verify "${overrides[@]}" "verifier.kinds=[certified]" "verifier.path=$path" \
        "hydra.run.dir=$run/certified/$name" > /dev/null 2>&1 || { echo "FAILED: $run $name"; exit 1; }
    done
    echo "done: $run"
  done
done
