"""``bash deploy/reproduce.sh OUT [--update-docs] [--jobs N]``: every simulated result of chapters 3-6, one report.

Runs every ``deploy/scenarios/thesis-*.toml`` (:data:`STEPS`: ``lps simulate`` for the Monte Carlo, coverage,
centralized and fusion kinds, ``lps calibrate --simulate`` for the §6.2.2 calibration experiment) into
``OUT/<step>``, each in its own process with ``--jobs N`` workers, then writes ``OUT/reproduction.md``
(:func:`lps.evaluation.report.render_report` plus a table of each step's wall and CPU time) and, with
``--update-docs``, copies it to ``docs/reproduction.md``. Nothing is written into the repository otherwise.

Counts. Every scenario runs with its own trial count, except the three centralized ones, whose thesis grids
(1681 points every 10 cm, 20 iterations; 12 deployments for Fig. 5.6) take about an hour of CPU through the
full receiver chain: they run on a 20 cm grid (:data:`OVERRIDES`) and the report gives each p90 with its
bootstrap standard error (:func:`lps.centralized.evaluate.p90_standard_error`). ``--full`` runs them as the
scenario files say.

Progress. One line per step on stderr when it starts and ends, and every ``--heartbeat`` seconds while it runs:
``[k/n] step, elapsed, ETA``. The ETA is the remaining steps' reference cost (:data:`STEPS`, CPU seconds measured
on the development machine) scaled by how long the finished steps took against theirs, so a machine twice as
slow or twice as loaded gets an ETA twice as long after the first steps (the short chapter 3 tables run first).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from lps.errors import ConfigError

__all__ = ["OVERRIDES", "STEPS", "Eta", "Step", "main", "steps"]

ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class Step:
    """One run of the set: ``name`` (its output folder), the scenario file, the command kind and its reference
    cost (CPU seconds with the counts below, measured on the 2-core development machine; only their ratios
    matter to the ETA)."""

    name: str
    scenario: str
    command: str = "simulate"          # or "calibrate": lps calibrate --simulate
    cost_s: float = 10.0
    extra: tuple = field(default_factory=tuple)


# the centralized scenarios on a 20 cm grid (module docstring): the report states the statistical error
OVERRIDES = {
    "thesis-fig-5.6": ("--grid-step-m", "0.2", "--trials", "5"),
    "thesis-fig-5.8": ("--grid-step-m", "0.2"),
    "thesis-fig-5.9": ("--grid-step-m", "0.2"),
}

# short ones first: the ETA is calibrated on them
STEPS = [
    Step("thesis-fig-4.6", "thesis-fig-4.6.toml", cost_s=10),
    Step("thesis-table-3.2", "thesis-table-3.2.toml", cost_s=26),
    Step("thesis-table-3.4", "thesis-table-3.4.toml", cost_s=26),
    Step("thesis-table-3.3", "thesis-table-3.3.toml", cost_s=43),
    Step("thesis-table-3.5", "thesis-table-3.5.toml", cost_s=80),
    Step("thesis-fig-3.10", "thesis-fig-3.10.toml", cost_s=41),
    Step("thesis-fig-3.13", "thesis-fig-3.13.toml", cost_s=28),
    Step("thesis-fig-3.14", "thesis-fig-3.14.toml", cost_s=28),
    Step("thesis-fig-4.20", "thesis-fig-4.20.toml", cost_s=38),
    Step("thesis-fig-4.22", "thesis-fig-4.22.toml", cost_s=31),
    Step("thesis-sec-6.2.2", "thesis-sec-6.2.2.toml", cost_s=13),
    Step("thesis-sec-6.2.2-calibration", "thesis-sec-6.2.2.toml", command="calibrate", cost_s=15),
    Step("thesis-fig-6.27", "thesis-fig-6.27.toml", cost_s=20),
    Step("thesis-fig-6.26", "thesis-fig-6.26.toml", cost_s=22),
    Step("thesis-fig-4.31", "thesis-fig-4.31.toml", cost_s=85),
    Step("thesis-fig-4.26-snr", "thesis-fig-4.26-snr.toml", cost_s=104),
    Step("thesis-fig-4.26", "thesis-fig-4.26.toml", cost_s=199),
    Step("thesis-fig-5.9", "thesis-fig-5.9.toml", cost_s=197),
    Step("thesis-fig-5.8", "thesis-fig-5.8.toml", cost_s=281),
    Step("thesis-fig-5.6", "thesis-fig-5.6.toml", cost_s=480),
]


def steps(full: bool = False, only: list[str] | None = None) -> list[Step]:
    """The steps to run (every scenario file must be covered: tests/test_reproduce.py checks it)."""
    out = []
    for s in STEPS:
        if only and s.name not in only:
            continue
        extra = () if full or s.command != "simulate" else OVERRIDES.get(s.name, ())
        out.append(Step(s.name, s.scenario, s.command, s.cost_s, tuple(extra)))
    if only:
        unknown = sorted(set(only) - {s.name for s in STEPS})
        if unknown:
            raise ConfigError("--only", f"unknown step(s) {', '.join(unknown)} (known: {', '.join(s.name for s in STEPS)})")
    return out


def command(step: Step, out: Path, jobs: int, seed: int = 1) -> list[str]:
    """The argv of one step (run with this Python, so PYTHONPATH and the venv carry over)."""
    scn = str(Path("deploy") / "scenarios" / step.scenario)
    if step.command == "calibrate":
        return [sys.executable, "-m", "lps", "calibrate", "--simulate", scn, "-o", str(out / step.name),
                "--seed", str(seed), "--jobs", str(jobs)]
    return [sys.executable, "-m", "lps", "simulate", "--scenario", scn, "-o", str(out / step.name), "--seed",
            str(seed), "--jobs", str(jobs), "--quiet", *step.extra]


class Eta:
    """Remaining time from reference costs scaled by the measured pace (module docstring)."""

    def __init__(self, costs: list[float]):
        self.costs = [max(float(c), 1e-3) for c in costs]
        self.done_cost = 0.0
        self.done_wall = 0.0

    def finish(self, k: int, wall_s: float) -> None:
        self.done_cost += self.costs[k]
        self.done_wall += wall_s

    def pace(self, default: float = 1.0) -> float:
        """Wall seconds per reference second so far (``default`` before anything finished)."""
        return self.done_wall / self.done_cost if self.done_cost > 0 else default

    def remaining_s(self, k: int, running_s: float = 0.0, default_pace: float = 1.0) -> float:
        """Seconds left when step k has run ``running_s`` (steps k+1.. still to come)."""
        p = self.pace(default_pace)
        current = max(self.costs[k] * p - running_s, 0.0) if k < len(self.costs) else 0.0
        return current + p * sum(self.costs[k + 1:])


def _fmt_s(s: float) -> str:
    s = int(round(s))
    return f"{s // 60:d}:{s % 60:02d}"


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_steps(todo: list[Step], out: Path, jobs: int, heartbeat_s: float = 30.0, stream=None,
              default_pace: float | None = None) -> list[dict]:
    """Run the steps in order (each a subprocess); returns per step its command, wall and CPU seconds, status.

    ``OUT/reproduce.json`` is rewritten after every step (``"complete": false`` until the end), so an
    interrupted set keeps the record of what it ran."""
    stream = stream or sys.stderr
    # before anything finished: reference costs are CPU seconds, the machine runs `jobs` of them at a time
    pace0 = default_pace if default_pace is not None else 1.0 / max(1, min(jobs, os.cpu_count() or 1))
    eta = Eta([s.cost_s for s in todo])
    t_start = time.monotonic()
    n = len(todo)
    rows = []

    def say(msg: str) -> None:
        stream.write(msg + "\n")
        stream.flush()

    for k, step in enumerate(todo):
        argv = command(step, out, jobs)
        log = out / f"{step.name}.log"
        cpu0, t0 = _children_cpu_s(), time.monotonic()
        say(f"[{k + 1}/{n}] {step.name}: start; elapsed {_fmt_s(t0 - t_start)}, "
            f"ETA {_fmt_s(eta.remaining_s(k, 0.0, pace0))}")
        with open(log, "w") as fh:
            proc = subprocess.Popen(argv, cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT)
            last = t0
            while True:
                try:
                    rc = proc.wait(timeout=1.0)
                    break
                except subprocess.TimeoutExpired:
                    now = time.monotonic()
                    if now - last >= heartbeat_s:
                        last = now
                        say(f"[{k + 1}/{n}] {step.name}: running {_fmt_s(now - t0)}; elapsed {_fmt_s(now - t_start)}, "
                            f"ETA {_fmt_s(eta.remaining_s(k, now - t0, pace0))}")
        wall = time.monotonic() - t0
        cpu = _children_cpu_s() - cpu0
        eta.finish(k, wall)
        rows.append({"step": step.name, "scenario": step.scenario, "command": " ".join(argv[1:]), "rc": rc,
                     "wall_s": round(wall, 1), "cpu_s": round(cpu, 1), "reference_cpu_s": step.cost_s})
        (out / "reproduce.json").write_text(json.dumps({"jobs": jobs, "wall_s": round(time.monotonic() - t_start, 1),
                                                       "complete": False, "steps": rows}, indent=1) + "\n")
        say(f"[{k + 1}/{n}] {step.name}: {'done' if rc == 0 else f'FAILED (exit {rc}, see {log})'} in "
            f"{wall:.0f} s wall, {cpu:.0f} s CPU; elapsed {_fmt_s(time.monotonic() - t_start)}, "
            f"ETA {_fmt_s(eta.remaining_s(k + 1, 0.0, pace0) if k + 1 < n else 0.0)}")
    return rows


def timing_section(rows: list[dict], jobs: int, total_wall_s: float, load: tuple | None = None,
                   note: str = "") -> str:
    """Markdown: what the set cost, per step (appended to the report)."""
    cpu = sum(r["cpu_s"] for r in rows)
    L = ["## This reproduction's run", "",
         f"`bash deploy/reproduce.sh` with `--jobs {jobs}`: {len(rows)} steps, {total_wall_s:.0f} s wall, {cpu:.0f} s "
         f"CPU (every process, workers included)" + (f"; load average at the end {load[0]:.1f} / {load[1]:.1f} / "
                                                       f"{load[2]:.1f} (1 / 5 / 15 min)" if load else "") + ". "
         "CPU seconds depend little on what else the machine runs (contention inflates them somewhat); on an idle "
         "machine with N cores the wall time is about CPU / N plus the serial part of each step (imports, writing the "
         "outputs: a few seconds)." + (f" {note}" if note else ""), "",
         "| step | wall (s) | CPU (s) | exit |", "|---|---|---|---|"]
    L += [f"| {r['step']} | {r['wall_s']:.0f} | {r['cpu_s']:.0f} | {r['rc']} |" for r in rows]
    L += [f"| **all** | **{total_wall_s:.0f}** | **{cpu:.0f}** | |", ""]
    return "\n".join(L) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="deploy/reproduce.sh", description=__doc__.split("\n\n")[0])
    p.add_argument("out", type=Path, help="output folder (one sub-folder per step, reproduction.md)")
    p.add_argument("--update-docs", action="store_true", help="also write docs/reproduction.md")
    p.add_argument("--jobs", type=int, default=max(1, os.cpu_count() or 1), help="worker processes per step")
    p.add_argument("--full", action="store_true", help="the centralized scenarios with their own grids and trials")
    p.add_argument("--only", help="comma-separated step names (default: all)")
    p.add_argument("--heartbeat", type=float, default=30.0, help="seconds between progress lines while a step runs")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing: write the report again from OUT/reproduce.json and the step folders")
    args = p.parse_args(argv)
    if args.jobs < 1:
        raise ConfigError("--jobs", f"must be >= 1, got {args.jobs}")
    out = args.out.resolve()
    if args.report_only:
        try:
            saved = json.loads((out / "reproduce.json").read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(str(out / "reproduce.json"), f"no earlier run to report on ({exc})") from None
        rows, total, load, note = saved["steps"], float(saved["wall_s"]), saved.get("load"), saved.get("note", "")
        args.jobs = int(saved.get("jobs", args.jobs))
    else:
        todo = steps(args.full, [s.strip() for s in args.only.split(",") if s.strip()] if args.only else None)
        out.mkdir(parents=True, exist_ok=True)
        t0 = time.monotonic()
        rows = run_steps(todo, out, args.jobs, args.heartbeat)
        total = time.monotonic() - t0
        load, note = list(os.getloadavg()), ""
        (out / "reproduce.json").write_text(json.dumps({"jobs": args.jobs, "wall_s": round(total, 1), "load": load,
                                                       "complete": True, "steps": rows}, indent=1) + "\n")
    from lps.evaluation.report import render_report

    dirs = [out / r["step"] for r in rows if r["rc"] == 0]
    head, _, body = render_report(dirs).partition("\n")
    over = ", ".join(f"{k} {' '.join(v)}" for k, v in OVERRIDES.items())
    text = (f"{head}\n\nRegenerate with `bash deploy/reproduce.sh OUT --update-docs` (lps/evaluation/reproduce.py): every "
            f"deploy/scenarios/thesis-*.toml of chapters 3-6 with its own trial count, except {over} (the thesis' "
            "10 cm grids cost an hour of CPU: ours carry the bootstrap standard error of each p90); what the run cost "
            "is in the last section.\n" + body + "\n"
            + timing_section(rows, args.jobs, total, tuple(load) if load else None, note))
    (out / "reproduction.md").write_text(text)
    print(f"wrote {out / 'reproduction.md'} ({len(dirs)} of {len(rows)} steps; {total:.0f} s wall)", file=sys.stderr)
    if args.update_docs:
        shutil.copyfile(out / "reproduction.md", ROOT / "docs" / "reproduction.md")
        print(f"updated {ROOT / 'docs' / 'reproduction.md'}", file=sys.stderr)
    failed = [r["step"] for r in rows if r["rc"] != 0]
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    try:
        raise SystemExit(main())
    except ConfigError as exc:
        print(f"deploy/reproduce.sh: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
