"""``lps bench`` emits the documented keys (no speed assertions: speed belongs to the benchmark)."""

from __future__ import annotations

import json

from lps.correlation import bench


def test_bench_json_keys(capsys):
    assert bench.main(["--json", "--frames", "3"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("per_frame_ms", "baseline_ms", "speedup", "stages", "n_frames", "lags_searched"):
        assert key in out
    assert {"correlation", "peaks", "image_points"} <= set(out["stages"])
    assert out["n_frames"] == 3 and out["n_beacons"] == 4 and out["waveform_samples"] == 11510
    assert out["per_frame_ms"] > 0 and out["baseline_ms"] > 0
    assert abs(out["speedup"] - out["baseline_ms"] / out["per_frame_ms"]) < 1e-9
    assert out["detected_median"] == 4


def test_bench_text(capsys):
    assert bench.main(["--frames", "2"]) == 0
    text = capsys.readouterr().out
    assert "per frame" in text and "baseline" in text and "speedup" in text


def test_bench_reports_simulator_and_recorder_costs(capsys):
    assert bench.main(["--json", "--frames", "3"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("simulator_ms", "simulator_batch_ms", "simulator_reference_ms", "simulator_speedup"):
        assert out[key] > 0
    assert set(out["recorder_us_per_message"]) == {"fix", "raw_frame", "raw_frame_every_10"}
    assert all(v > 0 for v in out["recorder_us_per_message"].values())
