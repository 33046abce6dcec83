"""The simulator's cost per receiver frame (``lps bench``): the default cell, receivers on circles (a new pose
every frame: the geometry is not cached), SNR 10 dB, no multipath, the AGC on. ``simulator_ms``: one
receiver's frames one by one (``SimulatedReceiver.frame``, the channel-domain fast path);
``simulator_batch_ms``: ``simulate_frames`` over a fleet of receivers per call, per receiver frame;
``simulator_reference_ms``: the reference path (four quadrants through ``OpticalWorld.render`` and
``FrontEnd.acquire``), measured in the same run; ``simulator_multipath_ms``: ``simulator_ms`` with the first
reflections on (896 wall patches of 0.25 m). Medians over frames (batch: over calls)."""

from __future__ import annotations

import time

import numpy as np

__all__ = ["simulator_costs"]


def simulator_costs(n_frames: int = 50, n_receivers: int = 20, seed: int = 0) -> dict:
    from lps.acquisition.sim_source import SimulatedReceiver, simulate_frames
    from lps.beacons.cell import default_cell
    from lps.world.trajectory import CircleTrajectory

    cell = default_cell()

    def fleet(n, path, multipath=False):
        return [SimulatedReceiver(cell, f"rx{i}", CircleTrajectory((1.0, 1.0, 0.0), 0.2 + 0.01 * i, 10.0 + i),
                                  world={"multipath": multipath}, seed=seed, path=path) for i in range(n)]

    def per_frame(rx):
        rx.frame(0)
        times = []
        for k in range(1, n_frames + 1):
            t = time.perf_counter()
            rx.frame(k)
            times.append(time.perf_counter() - t)
        return float(np.median(times) * 1e3)

    fast, ref = fleet(1, "channels")[0], fleet(1, "quadrants")[0]
    many = fleet(n_receivers, "channels")
    simulate_frames([(rx, 0) for rx in many])
    times = []
    for k in range(1, max(2, n_frames // 5) + 1):
        t = time.perf_counter()
        simulate_frames([(rx, k) for rx in many])
        times.append((time.perf_counter() - t) / n_receivers)
    single, reference = per_frame(fast), per_frame(ref)
    multipath = per_frame(fleet(1, "channels", multipath=True)[0])
    return {"simulator_multipath_ms": multipath,"simulator_ms": single, "simulator_batch_ms": float(np.median(times) * 1e3),
            "simulator_batch_receivers": int(n_receivers), "simulator_reference_ms": reference,
            "simulator_speedup": reference / single}
