"""bench/network_points.py's paired statistics: the sign-flip p-value against closed forms, and the summary's pairing
of the two input modes per log."""

from __future__ import annotations

import importlib.util
from math import comb
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("network_points", REPO / "bench" / "network_points.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_sign_flip_p_matches_closed_forms(bench):
    # all n differences equal and positive: only the all-plus and all-minus patterns reach |mean|: 2 / 2^n
    for n in (1, 3, 6, 10):
        assert bench.sign_flip_p(np.full(n, 0.3)) == pytest.approx(2 / 2**n)
    # n equal magnitudes, k of them negative: |mean| >= |n - 2k| / n for patterns with at most k or at least n - k
    n, k = 8, 2
    d = np.array([1.0] * (n - k) + [-1.0] * k)
    want = 2 * sum(comb(n, j) for j in range(k + 1)) / 2**n
    assert bench.sign_flip_p(d) == pytest.approx(want)
    assert bench.sign_flip_p(np.zeros(5)) == 1.0
    # beyond 14 pairs: random patterns, close to the exact value
    big = np.full(20, 0.1)
    big[:4] = -0.1
    exact = 2 * sum(comb(20, j) for j in range(5)) / 2**20
    assert abs(bench.sign_flip_p(big, draws=200_000) - exact) < 0.002


def test_summary_pairs_the_modes_per_log(bench):
    runs = []
    for seed in range(6):
        for mode, extra in (("measured", 0.0), ("at_cameras", 0.01 * (seed + 1))):
            runs.append({"seed": seed, "sweeps": "rolling", "perturb_deg": 0.0, "mode": mode,
                         "network_rot_deg": 1.0 + seed, "network_trans_m": 0.1 + extra})
    runs.append({"seed": 99, "rolling": False, "perturb_deg": 0.0, "mode": "measured",  # an unpaired older run
                 "network_rot_deg": 5.0, "network_trans_m": 0.5})
    rows = {r["sweeps"]: r for r in bench.summary(runs)}
    r = rows["rolling"]
    assert r["logs"] == 6 and r["measured_trans_m"] == pytest.approx(0.1)
    assert r["at_cameras_closer_trans_m"] == 0 and r["mean_difference_trans_m"] == pytest.approx(0.035)
    assert r["p_trans_m"] == pytest.approx(2 / 2**6) and r["mean_difference_rot_deg"] == 0.0
    assert "snapshot" not in rows  # the lone run has no partner
    assert "| rolling | true rig | 6 |" in bench.table([r])
