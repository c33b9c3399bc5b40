"""``cellfleet bench latency``: its per-step on-air figures (pure), and one short real run
over two radios that must report every contract key (no speed is asserted here: speeds are
the bench's own numbers)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from fleet.bench_latency import _air_keys, air_figures

CONTRACT = {"robots", "fps", "p50_ms", "p99_ms", "max_ms", "dropped", "air_p50_ms",
            "air_p99_ms", "air_last_p99_ms", "wire_floor_ms", "overhead_p99_ms"}  # fmt: skip


def test_air_figures_per_step_median_and_last_robot():
    # two steps of three robots; step 2.0 lost a robot (cut by the window): left out
    recent = [
        [1.0, 10.0, 7.0], [1.0, 12.0, 7.0], [1.0, 20.0, 7.0],
        [2.0, 30.0, 7.0], [2.0, 31.0, 7.0],
        [3.0, 8.0, 6.5], [3.0, 8.0, 6.5], [3.0, 8.0, 7.5],
    ]  # fmt: skip
    fig = air_figures(recent, robots=3)
    assert fig["air_steps"] == 2 and fig["air_partial_steps"] == 1
    assert fig["median"].tolist() == [12.0, 8.0]
    assert fig["last"].tolist() == [20.0, 8.0]
    # gateway share: last on air - last arrival: step 1: 20 - max(3, 5, 13) = 7
    assert fig["radio"].tolist() == [7.0, 6.5]
    assert fig["arrival_spread_p50_ms"] == pytest.approx(5.5)  # (10 + 1) / 2
    keys = _air_keys(fig["last"], fig["median"], fig["radio"], floor=6.5)
    assert keys["air_last_max_ms"] == 20.0 and keys["wire_floor_ms"] == 6.5
    assert keys["overhead_p50_ms"] == pytest.approx(np.percentile([13.5, 1.5], 50))
    assert keys["radio_overhead_p50_ms"] == pytest.approx(0.25)


def test_no_complete_step_is_an_error_not_a_number():
    fig = air_figures([[1.0, 10.0, 7.0]], robots=2)
    with pytest.raises(RuntimeError, match="no control step"):
        _air_keys(fig["last"], fig["median"], fig["radio"], floor=6.5)


def test_short_run_over_two_radios_reports_every_key():
    out = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "bench", "latency", "--robots", "4", "--radios",
         "2", "--duration", "2", "--json"],
        capture_output=True, text=True, timeout=120, env={**os.environ},
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result.keys() >= CONTRACT
    assert result["radios"] == 2 and result["fleet_frames"] is True
    assert result["wire_floor_ms"] == pytest.approx(19 * 10 / 115200 * 1e3, abs=1e-3)
    assert result["air_last_p99_ms"] >= result["air_p99_ms"] > result["wire_floor_ms"]


def test_bad_radio_counts_are_refused():
    for args, field in ((["--robots", "40", "--radios", "2"], "--robots"),
                        (["--robots", "2", "--radios", "3"], "--radios")):  # fmt: skip
        out = subprocess.run(
            [sys.executable, "-m", "fleet.cli", "bench", "latency", *args, "--json"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert out.returncode == 2 and field in out.stderr, out.stderr
