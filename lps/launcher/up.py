"""``lps up``: start every service of a deployment as its own OS process and supervise them.

The launcher opens the zenoh router of the deployment (loopback, a free port unless
``--listen`` says otherwise) in its own process, then starts the services in the order of
:func:`lps.config.load_deployment` (subscribers before publishers), each with
``python -m lps service NAME --config FILE --instance ID`` and waits for its liveliness token.
A service that dies is restarted after an exponential backoff (``--backoff`` doubling per quick failure,
up to ``--backoff-cap``) and the restart is reported (log line and bus Event); one whose ServiceStatus
heartbeat stops for ``--watchdog`` seconds while it is stopped or idle without CPU (a hang), or for three
times that whatever it does (a handler busy that long), is killed and restarted the same way. Every service
gets a parent-death signal (``prctl(PR_SET_PDEATHSIG, SIGTERM)``), so it stops with the launcher even
when the launcher is SIGKILLed; a service that does not stop on SIGTERM exits on a second signal or
after its grace (``lps.bus.service.install_signal_handlers``).
A status line shows services up, fixes per second and the current error against the simulator's
truth; on Ctrl-C or after ``--duration`` everything stops cleanly (SIGTERM, then SIGKILL after a
grace period) and a summary is printed.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict, deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lps.bus import keys
from lps.bus.session import bus_security, free_tcp_port, loopback_endpoint, open_deployment_router
from lps.bus.typed import TypedPublisher, decode_sample
from lps.config import REPO_ROOT, load_deployment
from lps.errors import DecodeError, LpsError
from lps.msg import pb

VIEW_MODES = ("none", "save", "web", "spawn")
SOURCES = ("acquisition", "ultrasonic")   # publish on their own: start last, stop first
SINKS = ("recorder", "viewer")            # record / show everything: stop last
# The sinks run this much nicer than the stages: on a busy machine the CPU goes to the chain first (the fix
# latency), and the sinks' queues absorb the burst (their lag does not enter any latency: the recorder logs
# each message with its publisher's stamp). Small, so that they still keep up (counted: recorder "dropped").
SINK_NICE = 3
# The sources stand in for hardware that samples on the sync clock whatever the host does: they run this much
# less nice than the stages, so a short CPU is met by the stages skipping frames (latest-frame semantics,
# counted late_dropped) and not by every frame of the deployment coming out late. One CFS nice step is a
# 1.25x weight; 2 gives a source 1.56x a stage's share, enough for the simulated fleet's ~0.4 core.
STAGE_NICE = 2


def service_nice(service: str) -> int:
    """The niceness the launcher adds to a service process: 0 for sources, STAGE_NICE for the stages and
    the rest, STAGE_NICE + SINK_NICE for the sinks."""
    if service in SOURCES:
        return 0
    return STAGE_NICE + (SINK_NICE if service in SINKS else 0)


PR_SET_PDEATHSIG = 1          # <linux/prctl.h>


def _die_with_parent(parent_pid: int, sig: int = signal.SIGTERM, nice: int = 0):
    """A ``preexec_fn``: the kernel sends ``sig`` to the child when the launcher dies, SIGKILL included
    (``prctl(PR_SET_PDEATHSIG)``); if the launcher is already gone when it runs, the child exits at once.
    Linux only; elsewhere a no-op (the services' own stop then relies on the launcher). ``nice``: added to the
    child's niceness first (the sinks, ``SINK_NICE``)."""
    import ctypes

    def hook() -> None:
        if nice:
            try:
                os.nice(nice)
            except OSError:
                pass
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
        except (OSError, AttributeError):
            return
        if os.getppid() != parent_pid:      # the launcher died between fork and prctl
            os._exit(1)

    return hook


@dataclass
class Child:
    """One supervised service process: started with a parent-death signal, restarted with exponential
    backoff when it exits, killed and restarted when its ServiceStatus heartbeat stops (a hang)."""

    service: str
    instance: str
    cmd: list[str]
    env: dict[str, str]
    log_path: Path | None
    proc: subprocess.Popen | None = None
    restarts: int = 0
    started_at: float = 0.0
    log_fh: object = None
    failures: int = 0             # consecutive short-lived runs (the backoff's exponent)
    restart_at: float | None = None   # when a pending restart is due (monotonic s)
    last_status_s: float | None = None   # monotonic time of this process' last ServiceStatus
    cpu_at_status: tuple | None = None    # (CPU ticks, when) once the heartbeat is late
    hangs: int = 0

    @property
    def label(self) -> str:
        return f"{self.service}/{self.instance}"

    def start(self) -> None:
        if self.log_fh is not None:
            self.log_fh.close()
            self.log_fh = None
        if self.log_path is not None:
            self.log_fh = open(self.log_path, "ab")
            out = self.log_fh
        else:
            out = None
        self.proc = subprocess.Popen(self.cmd, env=self.env, stdout=out, stderr=subprocess.STDOUT if out else None,
                                     stdin=subprocess.DEVNULL, start_new_session=True,
                                     preexec_fn=_die_with_parent(os.getpid(),
                                                                 nice=service_nice(self.service)))
        self.started_at = time.monotonic()
        self.restart_at = None
        self.last_status_s = None

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def on_status(self, pid: int, now_s: float) -> None:
        """A ServiceStatus of this service; only the current process' count (not a dead one's last words)."""
        if self.proc is not None and pid == self.proc.pid:
            self.last_status_s = now_s
            self.cpu_at_status = None          # read lazily, only once the heartbeat is late

    def proc_state(self) -> tuple[str, int] | None:
        """(state letter, CPU ticks used) of the process from /proc (Linux), None when unknown."""
        try:
            with open(f"/proc/{self.proc.pid}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
            return fields[0], int(fields[11]) + int(fields[12])
        except (OSError, IndexError, ValueError, AttributeError):
            return None

    def hung(self, now_s: float, watchdog_s: float) -> str | None:
        """Why the heartbeat's silence means a hang, or None. Late by ``watchdog_s``: hung if the process is
        stopped, or sleeping without using any CPU since it became late (a deadlock); late by
        3 × ``watchdog_s``: hung whatever it does (a handler busy for that long, e.g. an unbounded rebuild).
        A process that is late but computing gets the longer bound (a slow first frame on a loaded host)."""
        if self.last_status_s is None or watchdog_s <= 0:
            return None
        late = now_s - self.last_status_s
        if late <= watchdog_s:
            return None
        if late > 3.0 * watchdog_s:
            return f"no status for {late:.1f} s (3 x watchdog {watchdog_s:g} s)"
        st = self.proc_state()
        if st is None:
            return None
        state, cpu = st
        if state in ("T", "t"):
            return f"no status for {late:.1f} s and stopped (state {state})"
        if self.cpu_at_status is None:
            self.cpu_at_status = (cpu, now_s)
            return None
        cpu0, t0 = self.cpu_at_status
        if cpu == cpu0 and state != "R" and now_s - t0 >= 1.0:
            return f"no status for {late:.1f} s and no CPU used for {now_s - t0:.1f} s (state {state})"
        if cpu != cpu0:
            self.cpu_at_status = (cpu, now_s)
        return None

    def backoff_s(self, base_s: float, cap_s: float) -> float:
        """Delay before the next restart: ``base · 2^(failures − 1)``, at most ``cap``."""
        return min(cap_s, base_s * 2.0 ** max(0, self.failures - 1))


@dataclass
class Tally:
    """What the status line and the summary show, fed from the bus."""

    fixes: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    no_fix: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    errors_3d: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    truth: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)
    pending: dict[tuple[str, int], list[tuple[str, np.ndarray]]] = field(default_factory=lambda: defaultdict(list))
    fix_times: deque = field(default_factory=lambda: deque(maxlen=2000))
    last_error: dict[str, float] = field(default_factory=dict)
    # fix latency, acquisition time -> fix publication (Fix.header.stamp_ns - frame.acq_time_ns), per method
    latency_ns: dict[str, deque] = field(default_factory=lambda: defaultdict(lambda: deque(maxlen=200_000)))
    # the newest ServiceStatus of each service instance
    statuses: dict[tuple[str, str], pb.ServiceStatus] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)
    rejected: dict[str, int] = field(default_factory=lambda: defaultdict(int))   # NaN, foreign or misrouted
    sources: set[str] | None = None   # header.source of the deployment's fix publishers (None: not checked)

    def accepts(self, msg, key: str | None, expect_key: str | None) -> bool:
        """A fix from one of this deployment's publishers, on the key it names; else it is rejected."""
        if self.sources is not None and msg.header.source not in self.sources:
            return False
        return key is None or expect_key is None or key == expect_key

    # Truth and fixes meet on a key: (receiver_id, frame_seq) for receivers, ("target:<t>", frame_seq) for
    # centralized targets; whichever arrives second scores the pair.
    def _add_truth(self, k, msg: pb.GroundTruth) -> None:
        t = np.array([msg.position_m.x, msg.position_m.y, msg.position_m.z])
        with self.lock:
            self.truth[k] = t
            for name, pos in self.pending.pop(k, []):
                self._score(name, pos, t)
            if len(self.truth) > 5000:
                for old in sorted(self.truth)[:1000]:
                    self.truth.pop(old, None)

    def _add_fix(self, name: str, k, msg: pb.Fix, accepted: bool = True) -> None:
        with self.lock:
            pos = np.array([msg.position_m.x, msg.position_m.y, msg.position_m.z])
            if not accepted or (msg.status in (pb.FIX_OK, pb.FIX_AMBIGUOUS) and not np.all(np.isfinite(pos))):
                self.rejected[name] += 1
                return
            if msg.header.stamp_ns and msg.frame.acq_time_ns:
                self.latency_ns[name].append(msg.header.stamp_ns - msg.frame.acq_time_ns)
            if msg.status not in (pb.FIX_OK, pb.FIX_AMBIGUOUS):   # FIX_STATUS_UNSPECIFIED (an empty Fix) too
                self.no_fix[name] += 1
                return
            self.fixes[name] += 1
            self.fix_times.append(time.monotonic())
            if k in self.truth:
                self._score(name, pos, self.truth[k])
            elif len(self.pending) < 5000:        # a source without truth (hardware) never scores
                self.pending[k].append((name, pos))

    def on_truth(self, msg: pb.GroundTruth, key: str | None = None) -> None:
        self._add_truth((msg.frame.receiver_id, msg.frame.frame_seq), msg)

    def on_fix(self, msg: pb.Fix, key: str | None = None) -> None:
        ok = self.accepts(msg, key, keys.fix(msg.frame.receiver_id, msg.method) if key else None)
        self._add_fix(msg.method, (msg.frame.receiver_id, msg.frame.frame_seq), msg, ok)

    def on_target_truth(self, target: str, msg: pb.GroundTruth) -> None:
        self._add_truth((f"target:{target}", msg.frame.frame_seq), msg)

    def on_target_fix(self, msg: pb.Fix, key: str | None = None) -> None:
        """A centralized target fix: counted, and scored against the target's truth, as ``<target>:<method>``."""
        target = msg.target_id or "target"
        ok = self.accepts(msg, key, keys.target_fix(target, msg.method) if key else None)
        self._add_fix(f"{target}:{msg.method}", (f"target:{target}", msg.frame.frame_seq), msg, ok)

    def on_fused(self, msg: pb.FusedFix, key: str | None = None) -> None:
        """A fused fix counts as method ``fused`` (scored against its receiver's truth like a Fix)."""
        fix = pb.Fix(method="fused", status=msg.status)
        fix.frame.CopyFrom(msg.frame)
        fix.position_m.CopyFrom(msg.position_m)
        fix.header.source = msg.header.source
        ok = self.accepts(fix, key, None)
        self._add_fix("fused", (fix.frame.receiver_id, fix.frame.frame_seq), fix, ok)

    def on_status(self, msg: pb.ServiceStatus, key: str | None = None) -> None:
        with self.lock:
            self.statuses[(msg.service, msg.instance)] = msg

    def stages(self) -> dict[str, dict]:
        """Per receiver stage (every instance summed): frames in / out / late-dropped, and instances."""
        out: dict[str, dict] = {}
        with self.lock:
            for (svc, inst), st in sorted(self.statuses.items()):
                if "frames_out" not in st.gauges:
                    continue
                d = out.setdefault(svc, {"instances": 0, "frames_in": 0, "frames_out": 0, "late_dropped": 0,
                                         "queue_overflow": 0})
                d["instances"] += 1
                d["frames_in"] += int(st.gauges.get("frames_in", 0))
                d["frames_out"] += int(st.gauges.get("frames_out", 0))
                d["late_dropped"] += int(st.late_dropped)
                d["queue_overflow"] += int(st.error_counts.get("queue_overflow", 0))
                for g in ("latency_p50_ms", "latency_p99_ms", "frame_duration_ms", "transport_p50_ms",
                          "transport_p99_ms", "queue_wait_p50_ms", "queue_wait_p99_ms"):   # the worst instance's
                    if g in st.gauges:
                        d[g] = max(d.get(g, 0.0), float(st.gauges[g]))
                if "lag_ms" in st.gauges:        # a source behind the clock (simulated acquisition)
                    d["lag_ms"] = max(d.get("lag_ms", 0.0), float(st.gauges["lag_ms"]))
        # services that handle no frames (beacon control, recorder, viewer) are not stages
        return {svc: d for svc, d in out.items() if d["frames_in"] or d["frames_out"] or d["late_dropped"]}

    def _score(self, method: str, pos: np.ndarray, truth: np.ndarray) -> None:
        e = float(np.linalg.norm(pos - truth))
        self.errors_3d[method].append(e)
        self.last_error[method] = e

    def rate(self, window_s: float = 5.0) -> float:
        now = time.monotonic()
        with self.lock:
            n = sum(1 for t in self.fix_times if now - t <= window_s)
        return n / window_s


def validate_in_child(dep) -> None:
    """:func:`lps.config_schema.require_valid` of ``dep``, run in a short-lived child process.

    Checking every table imports what the services use (the pose methods: OpenCV, scipy; ~100 MB of
    RSS): the launcher, which also hosts the router and lives as long as the deployment, would keep it
    for good (issue 15: the fleet's peak RSS). The child loads the same file and prints the mistakes as
    JSON; ``DeploymentInvalid`` is raised here with them (exit 2, one line per mistake, nothing started).
    A child that cannot run (no interpreter) falls back to checking in this process."""
    from lps.config_schema import DeploymentInvalid, require_valid

    code = ("import json, sys\n"
            "from lps.config import load_deployment\n"
            "from lps.config_schema import validate_deployment\n"
            "p = sys.argv[1] or None\n"
            "print(json.dumps(validate_deployment(load_deployment(p))))\n")
    path = "" if getattr(dep, "path", None) is None else str(dep.path)
    try:
        r = subprocess.run([sys.executable, "-c", code, path], capture_output=True, text=True, timeout=600, check=False,
                           env=dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1"))
        lines = json.loads(r.stdout.strip().splitlines()[-1]) if r.returncode == 0 and r.stdout.strip() else None
    except (OSError, subprocess.SubprocessError, ValueError, IndexError):
        lines = None
    if lines is None:          # the child failed (its own error, e.g. a file it cannot read): check here
        require_valid(dep)
        return
    if lines:
        raise DeploymentInvalid(dep.path, [str(x) for x in lines])


class Launcher:
    def __init__(self, args: argparse.Namespace):
        self.args = args
        self.config_path = Path(args.config).resolve() if args.config else None
        self.dep = load_deployment(self.config_path)
        validate_in_child(self.dep)   # every table checked before anything starts (exit 2, one line per mistake)
        self.children: list[Child] = []
        self.tally = Tally()
        self.stop_requested = threading.Event()
        self.events: list[str] = []
        self.record_dir: Path | None = None
        self.session = None
        self.tally.sources = {f"{s}/{i}" for s, i in self.dep.services
                              if s in ("pose", "ultrasonic", "fusion", "centralized")}

    # ---- set-up --------------------------------------------------------------------------------
    def _env(self, endpoint: str) -> dict[str, str]:
        env = dict(os.environ)
        env["LPS_ZENOH_CONNECT"] = endpoint
        env["PYTHONUNBUFFERED"] = "1"
        env.setdefault("OMP_NUM_THREADS", "1")
        env.setdefault("OPENBLAS_NUM_THREADS", "1")
        if self.record_dir is not None:
            env["LPS_RECORD_DIR"] = str(self.record_dir)
        env["LPS_VIEW_MODE"] = self.args.view
        if self.args.view in ("save",):
            env["LPS_VIEW_DIR"] = str(self.record_dir or (REPO_ROOT / "recordings"))
        if self.args.bind:
            env["LPS_VIEW_BIND"] = self.args.bind
        return env

    def _say(self, text: str) -> None:
        line = f"[lps up {time.strftime('%H:%M:%S')}] {text}"
        self.events.append(line)
        print(line, file=sys.stderr, flush=True)

    def open_bus(self) -> str:
        sec = bus_security(self.dep)
        if sec.enabled:  # credentials on first run (README's one command); children find them by env
            from lps.security import ensure_credentials

            folder, created = ensure_credentials(self.dep)
            os.environ["LPS_CREDENTIALS"] = str(folder)
            self._say(f"bus secured: mTLS + access control, one identity per service (credentials {folder}"
                      + (f"; created {len(created)}" if created else "") + ")")
        else:
            self._say("WARNING: bus security is OFF ([bus] security = \"none\"): any local process can read "
                      "and forge every message")
        endpoint = self.args.listen or (sec.listen[0] if sec.listen else loopback_endpoint(free_tcp_port(), sec.enabled))
        self.session = open_deployment_router(self.dep, [endpoint], self.args.router_config)
        self.event_pub = TypedPublisher(self.session, keys.events("launcher", "main"), pb.Event, "launcher/main")
        for key, cls, handle in (("lps/v1/rx/*/truth", pb.GroundTruth, self.tally.on_truth),
                                 ("lps/v1/rx/*/fix/*", pb.Fix, self.tally.on_fix),
                                 (keys.fused("*"), pb.FusedFix, self.tally.on_fused),
                                 (keys.target_fix("*", "*"), pb.Fix, self.tally.on_target_fix)):
            self.session.declare_subscriber(key, self._tally_callback(cls, handle))
        self.session.declare_subscriber(keys.target_truth("*"), self._target_truth_callback())
        self.session.declare_subscriber(keys.status("*", "*"), self._tally_callback(pb.ServiceStatus, self.tally.on_status))
        return endpoint

    def _target_truth_callback(self):
        """lps/v1/target/<target>/truth -> Tally.on_target_truth(target, msg)."""
        def on_sample(sample) -> None:
            try:
                rec = decode_sample(sample, pb.GroundTruth)
            except DecodeError:
                return
            parts = rec.key.split("/")
            if len(parts) >= 4 and parts[-1] == "truth":
                self.tally.on_target_truth(parts[-2], rec.msg)
        return on_sample

    @staticmethod
    def _tally_callback(msg_cls, handle):
        """A zenoh callback feeding the tally; what does not decode is not the launcher's to count."""
        def on_sample(sample) -> None:
            try:
                rec = decode_sample(sample, msg_cls)
            except DecodeError:
                return
            handle(rec.msg, rec.key)
        return on_sample

    def _wait_alive(self, child: Child, timeout_s: float) -> bool:
        key = keys.alive(child.service, child.instance)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not self.stop_requested.is_set():
            if not child.alive():
                return False
            replies = list(self.session.liveliness().get(key, timeout=0.5))
            if any(r.ok is not None for r in replies):
                return True
            time.sleep(0.05)
        return False

    def start_all(self, endpoint: str) -> None:
        """Start every service in four waves: the recorder first, then the viewer (they must see every
        message, including the others' first statuses, and the recorder the viewer's: started together, the
        viewer's first status could go out before the recorder's subscriptions were live), then the chain at
        once, then the sources (which publish without being asked) once every other service is alive, so
        nothing is lost."""
        env = self._env(endpoint)
        log_dir = self.record_dir / "logs" if self.record_dir else None
        if log_dir:
            log_dir.mkdir(parents=True, exist_ok=True)
        for service, instance in self.dep.services:
            if service == "viewer" and self.args.view == "none":
                continue
            cmd = [sys.executable, "-m", "lps", "service", service, "--config", str(self.dep.path),
                   "--instance", instance]
            self.children.append(Child(service, instance, cmd, env,
                                       log_dir / f"{service}-{instance}.log" if log_dir else None))
        waves = [[c for c in self.children if c.service == "recorder"],
                 [c for c in self.children if c.service in SINKS and c.service != "recorder"],
                 [c for c in self.children if c.service not in SOURCES and c.service not in SINKS],
                 [c for c in self.children if c.service in SOURCES]]
        for wave in waves:
            for child in wave:
                child.start()
            for child in wave:
                if not self._wait_alive(child, self.args.start_timeout):
                    code = child.proc.poll()
                    raise LpsError(f"service {child.label} did not come up within {self.args.start_timeout:.0f} s"
                                   + (f" (exited with code {code}; see {child.log_path})" if code is not None else ""))
                self._say(f"{child.label} up (pid {child.proc.pid})")

    # ---- supervision ---------------------------------------------------------------------------
    def _warn(self, text: str) -> None:
        self._say(text)
        try:
            self.event_pub.put(pb.Event(source="launcher/main", level=pb.EVENT_WARNING, text=text))
        except Exception:
            pass

    def watch_status(self) -> None:
        """Feed the heartbeat watchdog from every service's 1 Hz ServiceStatus."""
        def on_sample(sample) -> None:
            try:
                msg = decode_sample(sample, pb.ServiceStatus).msg
            except DecodeError:
                return
            label = f"{msg.service}/{msg.instance}"
            for child in list(self.children):
                if child.label == label:
                    child.on_status(int(msg.pid), time.monotonic())

        self._status_sub = self.session.declare_subscriber(keys.status("*", "*"), on_sample)

    def supervise_once(self) -> None:
        """Restart what exited (after its backoff) and what hangs (its heartbeat stopped)."""
        if self.stop_requested.is_set():
            return
        now = time.monotonic()
        a = self.args
        for child in self.children:
            if child.proc is None:
                continue
            if child.restart_at is not None:            # a restart is pending
                if now >= child.restart_at:
                    child.start()
                    self._say(f"{child.label} restarted (pid {child.proc.pid})")
                continue
            if child.proc.poll() is not None:
                code = child.proc.returncode
                ran_s = now - child.started_at
                # a run that lasted past the cap was healthy: start the backoff over
                child.failures = 1 if ran_s >= max(a.backoff_cap, 10.0) else child.failures + 1
                child.restarts += 1
                delay = child.backoff_s(a.backoff, a.backoff_cap)
                child.restart_at = now + delay
                self._warn(f"service {child.label} (pid {child.proc.pid}) exited with code {code}; restarting in "
                           f"{delay:.1f} s (restart #{child.restarts}, after {ran_s:.1f} s up; backoff {a.backoff:g} s "
                           f"doubling per quick failure, cap {a.backoff_cap:g} s)")
                continue
            why = child.hung(now, a.watchdog)
            if why is not None:
                child.hangs += 1
                child.restarts += 1
                self._warn(f"service {child.label} (pid {child.proc.pid}) {why} (watchdog {a.watchdog:g} s): "
                           f"hung; killing and restarting it (restart #{child.restarts})")
                child.proc.kill()                      # SIGKILL: works on a stopped or busy process too
                try:
                    child.proc.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    pass
                child.failures += 1
                child.restart_at = now + child.backoff_s(a.backoff, a.backoff_cap)

    def status_line(self) -> str:
        up = sum(1 for c in self.children if c.alive())
        parts = [f"services {up}/{len(self.children)} up", f"fixes {self.tally.rate():.1f}/s"]
        with self.tally.lock:
            for m, e in sorted(self.tally.last_error.items()):
                parts.append(f"{m} err {e * 100:.1f} cm")
        return " | ".join(parts)

    def sample_processes(self) -> None:
        """CPU seconds and peak RSS of every child (from /proc; taken before they stop) and of the
        launcher itself (which hosts the router)."""
        self.proc_stats = {}
        tick = os.sysconf("SC_CLK_TCK")
        for c in self.children:
            if not c.alive():
                continue
            try:
                stat = Path(f"/proc/{c.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
                hwm = [ln for ln in Path(f"/proc/{c.proc.pid}/status").read_text().splitlines()
                       if ln.startswith("VmHWM:")]
            except OSError:
                continue
            self.proc_stats[c.label] = {"pid": c.proc.pid, "cpu_s": (int(stat[11]) + int(stat[12])) / tick,
                                        "peak_rss_mb": int(hwm[0].split()[1]) / 1024 if hwm else None}
        import resource

        ru = resource.getrusage(resource.RUSAGE_SELF)
        self.proc_stats["launcher+router"] = {"pid": os.getpid(), "cpu_s": ru.ru_utime + ru.ru_stime,
                                              "peak_rss_mb": ru.ru_maxrss / 1024}

    def stop_all(self) -> None:
        """Stop the sources first, then the chain, then the recorder and viewer, so that what was
        produced drains into the recording."""
        self.stop_requested.set()
        # a second Ctrl-C / SIGTERM while stopping: no more grace, SIGKILL what is left
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self._kill_all())
        try:
            self.sample_processes()
        except Exception as exc:  # figures only: never in the way of stopping
            self._say(f"cannot sample the processes: {exc}")
        waves = [[c for c in self.children if c.service in SOURCES],
                 [c for c in self.children if c.service not in SOURCES and c.service not in SINKS],
                 [c for c in self.children if c.service in SINKS]]
        for wave in waves:
            for child in wave:
                if child.alive():
                    child.proc.send_signal(signal.SIGTERM)
            for child in wave:
                if child.proc is None:
                    continue
                try:
                    child.proc.wait(timeout=self.args.grace)
                except subprocess.TimeoutExpired:
                    self._say(f"{child.label} ignored SIGTERM for {self.args.grace} s; killing it")
                    child.proc.kill()
                    child.proc.wait()
                if child.log_fh:
                    child.log_fh.close()

    def _kill_all(self) -> None:
        for child in self.children:
            if child.alive():
                child.proc.kill()

    def summary(self) -> dict:
        out = {"deployment": self.dep.name, "services": [c.label for c in self.children],
               "primary": self.dep.table("pose").get("primary"),
               "n_processes": len(self.children),
               "restarts": {c.label: c.restarts for c in self.children if c.restarts},
               "hangs": {c.label: c.hangs for c in self.children if c.hangs},
               "methods": {}, "recordings": [], "rrd": []}
        with self.tally.lock:
            for m in sorted(set(self.tally.fixes) | set(self.tally.no_fix) | set(self.tally.rejected)):
                errs = np.array(self.tally.errors_3d.get(m, []))
                out["methods"][m] = {
                    "fixes": self.tally.fixes.get(m, 0), "no_fix": self.tally.no_fix.get(m, 0),
                    "rejected": self.tally.rejected.get(m, 0),
                    "scored": int(errs.size),
                    "e3d_median_m": float(np.median(errs)) if errs.size else None,
                    "e3d_p90_m": float(np.percentile(errs, 90)) if errs.size else None,
                }
        out["stages"] = self.tally.stages()
        with self.tally.lock:
            lat = {m: np.asarray(v, dtype=float) * 1e-6 for m, v in self.tally.latency_ns.items() if v}
        out["latency_ms"] = {m: {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99))}
                             for m, a in sorted(lat.items())}
        out["processes"] = getattr(self, "proc_stats", {})
        rss = [p["peak_rss_mb"] for p in out["processes"].values() if p.get("peak_rss_mb")]
        out["peak_rss_sum_mb"] = float(sum(rss)) if rss else None
        out["warnings"] = self.keep_up_warnings(out)
        if self.record_dir is not None:
            out["recordings"] = sorted(str(p) for p in self.record_dir.glob("*.mcap"))
            out["rrd"] = sorted(str(p) for p in self.record_dir.glob("*.rrd"))
        return out

    def run(self) -> int:
        if self.args.record:
            self.record_dir = Path(self.args.record).resolve()
            self.record_dir.mkdir(parents=True, exist_ok=True)
        endpoint = self.open_bus()
        self._say(f"deployment {self.dep.name!r} from {self.dep.path}; bus router at {endpoint}")
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self.stop_requested.set())
        try:
            self.watch_status()
            self.start_all(endpoint)
            t0 = time.monotonic()
            next_line = t0
            tty = sys.stderr.isatty()
            while not self.stop_requested.is_set():
                if self.args.duration is not None and time.monotonic() - t0 >= self.args.duration:
                    break
                self.supervise_once()
                if time.monotonic() >= next_line:
                    line = self.status_line()
                    print(("\r" + line + " " * 8) if tty else line, end="" if tty else "\n", file=sys.stderr,
                          flush=True)
                    next_line = time.monotonic() + (1.0 if tty else 5.0)
                time.sleep(0.1)
            if tty:
                print(file=sys.stderr)
        finally:
            self.stop_all()
            summary = self.summary()
            try:
                self.session.close()
            except Exception:
                pass
        self.print_summary(summary)
        if self.args.summary_json:
            Path(self.args.summary_json).write_text(json.dumps(summary, indent=2))
        return 0

    def keep_up_warnings(self, s: dict) -> list[str]:
        """Why the deployment did not keep up, if it did not: frames dropped for lateness or overflow, or
        a fix latency p99 above one frame period (then frames pile up faster than they are served)."""
        out = []
        for svc, d in s["stages"].items():
            if d["late_dropped"] or d["queue_overflow"]:
                out.append(f"{svc} dropped {d['late_dropped']} late frames"
                           + (f" and {d['queue_overflow']} on queue overflow" if d["queue_overflow"] else "")
                           + " (it does not keep up)")
        period = (self.dep.table("cell").get("sync") or {}).get("period_s")
        if isinstance(period, (int, float)) and period > 0:
            for svc, d in s["stages"].items():
                if d.get("lag_ms", 0.0) > 2e3 * period:
                    out.append(f"{svc} ended {d['lag_ms']:.0f} ms behind the {period * 1e3:.0f} ms sync "
                               "(it does not produce frames as fast as the sync)")
            slow = [m for m, r in s["latency_ms"].items() if r["p99"] > period * 1e3]
            if slow:
                out.append(f"fix latency p99 above the {period * 1e3:.0f} ms frame period for {', '.join(slow)}")
        return out

    @staticmethod
    def print_summary(s: dict) -> None:
        print(f"\n== lps up summary: {s['deployment']} ({s['n_processes']} service processes) ==")
        width = max([8, *(len(m) for m in s["methods"])])
        for m, r in s["methods"].items():
            med = f"{r['e3d_median_m'] * 100:.2f} cm" if r["e3d_median_m"] is not None else "n/a"
            p90 = f"{r['e3d_p90_m'] * 100:.2f} cm" if r["e3d_p90_m"] is not None else "n/a"
            mark = "  (primary)" if m == s.get("primary") else ""
            rej = f"  rejected {r['rejected']}" if r.get("rejected") else ""
            print(f"  {m:<{width}} fixes {r['fixes']:>5}  no_fix {r['no_fix']:>4}  3D error median {med}  p90 {p90}{mark}{rej}")
        if not s["methods"]:
            print("  no fixes were published")
        for m, r in s.get("latency_ms", {}).items():
            print(f"  latency {m:<{width}} p50 {r['p50']:8.1f} ms  p99 {r['p99']:8.1f} ms  (acquisition -> fix, n={r['n']})")
        stages = s.get("stages", {})
        frame_ms = max((d.get("frame_duration_ms", 0.0) for d in stages.values()), default=0.0)
        if frame_ms:
            print(f"  (a frame's samples take {frame_ms:.1f} ms: no fix can come sooner after acquisition; "
                  "from the frame's end, subtract that)")
        for svc, d in stages.items():
            lat = (f"  output latency p50 {d['latency_p50_ms']:7.1f} ms  p99 {d['latency_p99_ms']:7.1f} ms"
                   if "latency_p99_ms" in d else "")
            print(f"  stage {svc:<13} x{d['instances']}  frames in {d['frames_in']:>7}  out {d['frames_out']:>7}  "
                  f"dropped {d['late_dropped'] + d['queue_overflow']:>5}{lat}")
            if "transport_p99_ms" in d and "queue_wait_p99_ms" in d:
                print(f"  {'':<19}of its inputs: bus p50 {d['transport_p50_ms']:.1f} / p99 {d['transport_p99_ms']:.1f} ms, "
                      f"queue p50 {d['queue_wait_p50_ms']:.1f} / p99 {d['queue_wait_p99_ms']:.1f} ms")
        if s.get("peak_rss_sum_mb"):
            cpu = sum(p["cpu_s"] for p in s["processes"].values())
            print(f"  processes: {len(s['processes'])}, CPU {cpu:.1f} s, peak RSS (sum) {s['peak_rss_sum_mb']:.0f} MB")
        for w in s.get("warnings", []):
            print(f"  WARNING: {w}")
        for label, n in s["restarts"].items():
            print(f"  restarted: {label} x{n}")
        for p in s["recordings"]:
            print(f"  recording: {p}")
        for p in s["rrd"]:
            print(f"  rerun:     {p}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lps up", description="Run the whole deployment (simulated by default), "
                                "each service its own supervised process.")
    p.add_argument("--config", help="deployment TOML (default deploy/default.toml)")
    p.add_argument("--duration", type=float, default=None, help="stop after S seconds (default: until Ctrl-C)")
    p.add_argument("--record", metavar="DIR", help="write the MCAP (and the .rrd with --view save) into DIR")
    p.add_argument("--view", choices=VIEW_MODES, default="none", help="rerun viewer: none, save (.rrd), web, spawn")
    p.add_argument("--bind", default=None, help="address the web viewer binds (default 127.0.0.1)")
    p.add_argument("--listen", default=None, help="router endpoint (default tcp/127.0.0.1:<free port>)")
    p.add_argument("--router-config", default=None, help="zenoh router config (default deploy/zenoh/router.json5)")
    p.add_argument("--start-timeout", type=float, default=30.0, help="seconds a service may take to come up")
    p.add_argument("--grace", type=float, default=5.0, help="seconds between SIGTERM and SIGKILL at stop")
    p.add_argument("--watchdog", type=float, default=5.0,
                   help="restart a service whose ServiceStatus (1 Hz) stopped for this many seconds while it is stopped "
                        "or uses no CPU, or for 3x this whatever it does (0: off)")
    p.add_argument("--backoff", type=float, default=0.5,
                   help="first restart delay in seconds; doubles per quick failure (default 0.5)")
    p.add_argument("--backoff-cap", type=float, default=30.0, help="longest restart delay in seconds (default 30)")
    p.add_argument("--summary-json", default=None, help="also write the summary as JSON to this file")
    return p


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    if args.duration is not None and args.duration <= 0:
        raise LpsError("--duration must be positive")
    for name in ("watchdog", "backoff", "backoff_cap", "grace"):
        v = getattr(args, name)
        if not (v >= 0 and v < float("inf")):
            raise LpsError(f"--{name.replace('_', '-')} must be a finite number >= 0, got {v}")
    return Launcher(args).run()
