#!/usr/bin/env bash
# Re-run the thesis' chapter 3-4 simulations and regenerate docs/reproduction.md (about 10 min on 2 cores).
#   bash deploy/reproduce.sh [OUT_DIR]      (default /tmp/repro; run deploy/bootstrap.sh first)
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-/tmp/repro}"
lps=".venv/bin/lps"
scenarios=(thesis-table-3.2 thesis-table-3.3 thesis-table-3.4 thesis-table-3.5 thesis-fig-3.10 thesis-fig-3.13
           thesis-fig-3.14 thesis-fig-4.20 thesis-fig-4.22 thesis-fig-4.26 thesis-fig-4.26-snr thesis-fig-4.31
           thesis-fig-4.6)
dirs=()
for s in "${scenarios[@]}"; do
  "$lps" simulate --scenario "deploy/scenarios/$s.toml" -o "$out/$s" --seed 1 --jobs 2 --quiet
  dirs+=("$out/$s")
done
"$lps" report "${dirs[@]}" -o docs/reproduction.md
