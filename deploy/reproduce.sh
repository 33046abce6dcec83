#!/usr/bin/env bash
# Re-run every simulated result of the thesis' chapters 3-6 (deploy/scenarios/thesis-*.toml) and write the
# reproduction report beside the thesis' values (lps/evaluation/reproduce.py). --jobs N steps run at a time,
# longest first, one worker each; about 900 CPU seconds in all, i.e. 7-8 min on 2 idle cores (the
# summary prints each step's wall and CPU seconds and the estimated idle-machine wall).
#   bash deploy/reproduce.sh OUT_DIR [--update-docs] [--jobs N] [--full] [--only a,b] [--heartbeat S] [--report-only]
# OUT_DIR gets one folder per scenario, their logs, reproduce.json and reproduction.md; --update-docs also
# copies the report to docs/reproduction.md (nothing is written into the repository otherwise).
# Python: $PYTHON, else .venv/bin/python (deploy/bootstrap.sh), else python3.
set -euo pipefail
cd "$(dirname "$0")/.."
if [[ $# -lt 1 || "$1" == -* ]]; then
  echo "usage: bash deploy/reproduce.sh OUT_DIR [--update-docs] [--jobs N] [--full] [--only a,b] [--heartbeat S] [--report-only]" >&2
  exit 2
fi
py="${PYTHON:-}"
if [[ -z "$py" ]]; then
  if [[ -x .venv/bin/python ]]; then py=.venv/bin/python; else py=python3; fi
fi
exec "$py" -m lps.evaluation.reproduce "$@"
