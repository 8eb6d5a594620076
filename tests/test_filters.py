# SPDX-License-Identifier: MIT
"""host.filters: the 1€ filter against the authors' ground truth, and its contract."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from host.filters import OneEuroConfig, OneEuroFilter, alpha

GROUND_TRUTH = OneEuroConfig(min_cutoff=1.0, beta=0.1, d_cutoff=1.0)   # SOURCE.md: freq 120 Hz


def _ulp6(v: np.ndarray) -> np.ndarray:
    """One unit of the 6th significant digit: the resolution the CSV prints `v` with."""
    a = np.maximum(np.abs(v), 1e-30)
    return 10.0 ** (np.floor(np.log10(a)) - 5)


def _load(shared_data):
    path = shared_data / "oneeuro" / "groundTruth.csv"
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    with path.open() as f:
        rows = list(csv.DictReader(f))
    t = np.array([float(r["timestamp"]) for r in rows])
    noisy = np.array([float(r["noisy"]) for r in rows])
    filtered = np.array([float(r["filtered"]) for r in rows])
    return t, noisy, filtered


def _run(noisy: np.ndarray, t_ns: np.ndarray) -> np.ndarray:
    f = OneEuroFilter((), GROUND_TRUTH)
    return np.array([float(f(x, t)) for x, t in zip(noisy, t_ns)])


def test_reproduces_the_authors_ground_truth(shared_data):
    """The CSV prints 6 significant digits (C++'s default stream precision), inputs and outputs
    alike, so "1e-6" needs reading against it: where the output and the recent inputs are below 1
    in magnitude, 6 digits resolve 1e-6 and we hold 1e-6; where they reach 1.0-1.1 (the peaks of
    the signal) the CSV itself only resolves 1e-5, and the best possible agreement is half of that.

    Timestamps: the CSV's are rounded too (0.00833333, 0.0166667, ...: a period jitter of ~1e-3
    that moves the derivative, and the output by up to 2.4e-5); the authors generated the file
    with exact k/120 s timestamps, so we pass those, as integer ns (the host's capture stamps).
    """
    t, noisy, ref = _load(shared_data)
    assert len(ref) == 1200 and np.allclose(np.diff(t), 1 / 120, atol=1e-5)   # 6 digits: up to 1e-5 s off
    k = np.round(t * 120).astype(np.int64)
    assert (k == np.arange(len(t))).all()
    t_ns = np.round(k * 1e9 / 120).astype(np.int64)
    ours = _run(noisy, t_ns)
    err = np.abs(ours - ref)

    # Where the CSV resolves 1e-6: |output| < 1 and no input of the last 0.5 s (60 samples, after
    # which the 1 Hz low-pass keeps < 5 % of a sample's weight) printed with only 5 decimals.
    big = np.abs(noisy) >= 1.0
    recent_big = np.array([big[max(0, i - 59):i + 1].any() for i in range(len(big))])
    fine = ~recent_big & (np.abs(ref) < 1.0)
    assert fine.sum() > 700
    assert err[fine].max() <= 1e-6, err[fine].max()          # measured 6.4e-7
    # Everywhere: within half a unit of the CSV's coarsest printed digit (5e-6 for values >= 1).
    assert err.max() <= 0.5 * _ulp6(np.array([1.0]))[0], err.max()   # measured 4.0e-6
    # Rounded the way the CSV is, most of our outputs print as the CSV's very digits.
    ours6 = np.array([float(f"{v:.6g}") for v in ours])
    assert (ours6 == ref).mean() > 0.8                                # measured 85 %


def test_first_rows_match_robot_md_table():
    """The five rows quoted in robot.md §7.3 (independent of the shared folder)."""
    noisy = [-0.0385099, -0.0280664, 0.048622, 0.111498, 0.053026]
    expected = [-0.0385099, -0.0379872, -0.0334427, -0.0252696, -0.0207099]
    t_ns = [round(k * 1e9 / 120) for k in range(5)]
    got = _run(np.array(noisy), np.array(t_ns))
    assert np.abs(got - expected).max() < 1e-6


def test_vectorised_channels_equal_scalar_filters():
    rng = np.random.default_rng(1)
    x = np.cumsum(rng.normal(size=(200, 7)), axis=0) * 0.01
    t_ns = np.cumsum(rng.integers(5_000_000, 40_000_000, size=200))   # irregular periods
    vec = OneEuroFilter(7, OneEuroConfig(1.5, 0.3, 1.0))
    out = np.array([vec(row, t) for row, t in zip(x, t_ns)])
    for c in range(7):
        f = OneEuroFilter((), OneEuroConfig(1.5, 0.3, 1.0))
        assert np.allclose(out[:, c], [float(f(v, t)) for v, t in zip(x[:, c], t_ns)], rtol=0, atol=1e-15)


def test_repeated_timestamp_is_not_filtered_twice():
    f = OneEuroFilter(2, OneEuroConfig(1.0, 0.1))
    f(np.array([0.0, 1.0]), 0)
    a = f(np.array([1.0, 2.0]), 10_000_000)
    b = f(np.array([5.0, 9.0]), 10_000_000)      # the same frame handed over again
    c = f(np.array([5.0, 9.0]), 5_000_000)       # older than the last one
    assert np.array_equal(a, b) and np.array_equal(a, c)


def test_first_sample_passes_and_constant_stays():
    f = OneEuroFilter(3)
    x = np.array([0.3, -1.0, 2.0])
    assert np.array_equal(f(x, 123), x)
    for k in range(1, 50):
        assert np.allclose(f(x, 123 + k * 10_000_000), x)
    f.reset()
    assert f.last is None and np.array_equal(f(-x, 0), -x)


def test_alpha_and_config_validation():
    # A 1 Hz cutoff at 120 Hz: tau = 1/(2 pi), alpha = 1/(1 + 120/(2 pi)).
    assert alpha(1.0, 1 / 120) == pytest.approx(1 / (1 + 120 / (2 * math.pi)))
    with pytest.raises(ValueError, match="min_cutoff"):
        OneEuroConfig(min_cutoff=0.0)
    with pytest.raises(ValueError, match="beta"):
        OneEuroConfig(beta=-1.0)
    with pytest.raises(ValueError, match="d_cutoff"):
        OneEuroConfig(d_cutoff=float("nan"))
    with pytest.raises(ValueError, match="shape"):
        OneEuroFilter(3)(np.zeros(4), 0)
