#!/usr/bin/env bash
# Set up (or refresh) the project's virtual environment in .venv: everything the main job and the
# tests need, from PyPI. Idempotent: a second run only checks that the install is current.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.lps-installed
# deploy/constraints.txt pins the versions the tests last passed with (the pyproject ranges stay open for
# users installing lps into their own environment); refresh it with
#   .venv/bin/python -m pip freeze --exclude-editable > deploy/constraints.txt
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ] || [ deploy/constraints.txt -nt "$stamp" ]; then
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e ".[test]" -c deploy/constraints.txt
  touch "$stamp"
fi
# The pose kernels are compiled by numba at their first call (~15 s of CPU) and cached in __pycache__:
# compile them here, once, so that the first `lps up` does not spend its first seconds compiling
# (a no-op costing ~0.3 s when the cache is current).
.venv/bin/python -c "from lps.pose import warm_up; warm_up()"
.venv/bin/python -c "from lps.acquisition.sim_source import warm_up; warm_up()"   # the simulator's (~11 s)
