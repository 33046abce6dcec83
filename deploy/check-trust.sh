#!/usr/bin/env bash
# Issue 14's trust figures in one command: run scenarios through `lps simulate` and judge every method's
# lps.v1.Fix messages in each run.mcap against the lps.v1.GroundTruth there (median position NEES, share
# inside the 95 % ellipsoid, share beyond 5 sigma, fixes without covariance, p90 3D error; lps.evaluation.trust).
#   bash deploy/check-trust.sh OUT [SCENARIO.toml ...]     (default: deploy/scenarios/beyond-*.toml)
# Environment: TRIALS (trials per point and rotation; default: each scenario's), SEED (default 1) or SEEDS
# (several, e.g. "1 2": one run per seed, OUT/<scenario>-s<seed>/), JOBS (2), PY (the interpreter; default
# .venv/bin/python). Writes OUT/<scenario>/ and OUT/trust.md, OUT/trust.json.
# Held-out scenarios of the same kinds, drawn from a seed (nobody designed the chain on them):
#   python deploy/gen_scenarios.py GEN --seed 7 --count 8 && bash deploy/check-trust.sh OUT GEN/*.toml
# A series with fewer fixes than lps.evaluation.trust.min_fixes_to_judge() (20) is reported "too few fixes
# to judge" with its availability, not as a miss (unless a fix lies beyond 5 sigma).
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:?usage: bash deploy/check-trust.sh OUT [SCENARIO.toml ...]}"
shift
py="${PY:-.venv/bin/python}"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
if [ $# -gt 0 ]; then scenarios=("$@"); else scenarios=(deploy/scenarios/beyond-*.toml); fi
mcaps=()
read -r -a seeds <<< "${SEEDS:-${SEED:-1}}"
for seed in "${seeds[@]}"; do
  for s in "${scenarios[@]}"; do
    name="$(basename "$s" .toml)"
    [ "${#seeds[@]}" -gt 1 ] && name="$name-s$seed"
    extra=()
    [ -n "${TRIALS:-}" ] && extra+=(--trials "$TRIALS")
    "$py" -m lps simulate --scenario "$s" -o "$out/$name" --seed "$seed" --jobs "${JOBS:-2}" --quiet "${extra[@]}"
    mcaps+=("$out/$name/run.mcap")
  done
done
"$py" -m lps.evaluation.trust "${mcaps[@]}" --json "$out/trust.json" | tee "$out/trust.md"
