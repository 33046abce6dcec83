"""Evaluation and reproduction of the thesis (§3.3, §4.3): scenario files, Monte Carlo runs through the
services' stages, the thesis' error statistics, plots, and the reproduction report.

* :mod:`lps.evaluation.scenario` — ``load_scenario(path) -> Scenario`` (deploy/scenarios/thesis-*.toml);
* :mod:`lps.evaluation.runner` — ``run_scenario(scn, trials, seed, jobs) -> RunResult`` (parallel, deterministic);
* :mod:`lps.evaluation.metrics` — ``compute_metrics(result) -> dict`` (metrics.json), ``nees(err, cov)`` and
  ``nees_stats`` (consistency of the fixes' covariances, REFERENCES.md §7);
* :mod:`lps.evaluation.trust` — judges the Fix messages of a recording against its GroundTruth (NEES, p90,
  issue 14's goals; ``bash deploy/check-trust.sh OUT``);
* :mod:`lps.evaluation.plots` — CDFs, 95 % ellipses, error maps (PNG);
* :mod:`lps.evaluation.simulate` — ``lps simulate``; :mod:`lps.evaluation.report` — ``lps report``.
"""

from lps.evaluation.metrics import compute_metrics, point_stats
from lps.evaluation.runner import RunResult, run_scenario
from lps.evaluation.scenario import Scenario, load_scenario, scenario_from_dict

__all__ = ["RunResult", "Scenario", "compute_metrics", "load_scenario", "point_stats", "run_scenario",
           "scenario_from_dict"]
