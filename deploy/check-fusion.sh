#!/usr/bin/env bash
# Issue 14's fusion check: Figs. 6.26 and 6.27 (thesis section 6.3.3) for several seeds; per seed the p90 and
# availability of IR, US and the fused filter, and whether the fused p90 <= the better single system's and its
# availability >= each system's (lps.fusion.evaluate --seeds).
#   bash deploy/check-fusion.sh OUT [SEED ...]      (default seeds 1 2 3 4 5; about 20 s per seed and figure)
# Environment: PY (the interpreter; default .venv/bin/python).
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:?usage: bash deploy/check-fusion.sh OUT [SEED ...]}"
shift
seeds=("$@")
[ ${#seeds[@]} -gt 0 ] || seeds=(1 2 3 4 5)
py="${PY:-.venv/bin/python}"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
for fig in 6.26 6.27; do
  echo "== Fig. $fig =="
  "$py" -m lps.fusion.evaluate "deploy/scenarios/thesis-fig-$fig.toml" -o "$out/fig-$fig" --seeds "${seeds[@]}" | grep '^|'
done
