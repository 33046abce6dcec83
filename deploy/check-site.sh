#!/usr/bin/env bash
# Issue 17's "Show" figures in one command: run deploy/site.toml (or SITE) with `lps up` for DURATION s
# (default 60), then `python -m lps.site.report --check` on its MCAP: CellConfigs, beacons, receivers, every
# receiver's primary-fix availability, every missing fix by cause (dropped late at a stage, or the pose's
# refusal with what became of the lit beacons: saturated / not in bank / not detected / outside_fov), the
# median 3-D error overall, at boundaries and inside cells, and the fixes using beacons of >= 2 cells.
# Exit 1 when a goal is not met.
#   bash deploy/check-site.sh OUT [SITE.toml] [DURATION]
# Environment: PY (the interpreter; default .venv/bin/python). Writes OUT/*.mcap, OUT/report.json,
# OUT/summary.json.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:?usage: bash deploy/check-site.sh OUT [SITE.toml] [DURATION]}"
site="${2:-deploy/site.toml}"
duration="${3:-60}"
py="${PY:-.venv/bin/python}"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
mkdir -p "$out"
nice -n 5 "$py" -m lps up --config "$site" --duration "$duration" --record "$out" --view none \
  --summary-json "$out/summary.json"
mcap="$(ls -t "$out"/*.mcap | head -1)"
"$py" -m lps.site.report --config "$site" "$mcap" --json "$out/report.json" --check
