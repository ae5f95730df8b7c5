"""The constant-velocity track estimator."""

from __future__ import annotations

import numpy as np
import pytest

from planner.tracking import Detection, TrackEstimator


def test_converges_on_constant_velocity_target() -> None:
    rng = np.random.default_rng(0)
    est = TrackEstimator()
    for k in range(30):
        t = float(k)
        est.update(Detection(t=t, x=15.0 * t + rng.normal(0, 3), y=100 + rng.normal(0, 3)))
    np.testing.assert_allclose(est.velocity, [15.0, 0.0], atol=2.5)
    np.testing.assert_allclose(est.position, [15.0 * 29, 100.0], atol=4.0)
    assert est.position_sigma < 3.0


def test_gates_outliers_and_resets_after_persistent_ones() -> None:
    est = TrackEstimator()
    for k in range(10):
        est.update(Detection(t=float(k), x=10.0 * k, y=0.0, sigma=1.0))
    out = est.update(Detection(t=10.0, x=600.0, y=600.0, sigma=1.0))
    assert not out.accepted and out.reason == "gated"
    assert est.rejected["gated"] == 1
    assert est.update(Detection(t=10.5, x=600.0, y=600.0, sigma=1.0)).reason == "gated"
    # A third consistent "outlier" means the target really is there: the track restarts.
    assert est.update(Detection(t=11.0, x=600.0, y=600.0, sigma=1.0)).reason == "reset"
    np.testing.assert_allclose(est.position, [600.0, 600.0])


def test_stale_detection_rejected() -> None:
    est = TrackEstimator()
    est.update(Detection(t=5.0, x=0.0, y=0.0))
    est.update(Detection(t=6.0, x=10.0, y=0.0))
    assert est.update(Detection(t=4.0, x=0.0, y=0.0)).reason == "stale"


def test_predict_grows_uncertainty() -> None:
    est = TrackEstimator()
    est.initialise(0.0, (0.0, 0.0), (10.0, 0.0), position_sigma=1.0, velocity_sigma=0.5)
    s0 = est.position_sigma
    est.predict_to(10.0)
    assert est.position[0] == pytest.approx(100.0)
    assert est.position_sigma > s0


def test_turning_car_is_not_gated_as_an_outlier() -> None:
    # 15 m/s east, a right-angle turn at an intersection, then 15 m/s north, seen at 1 Hz
    # with 3 m noise. Without the manoeuvre retry most of these seeds gate and reset.
    for seed in range(10):
        rng = np.random.default_rng(seed)
        est = TrackEstimator()
        for k in range(30):
            t = float(k)
            x, y = (15.0 * t, 0.0) if k <= 10 else (150.0, 15.0 * (t - 10))
            out = est.update(Detection(t=t, x=x + rng.normal(0, 3), y=y + rng.normal(0, 3)))
            assert out.accepted and out.reason != "reset", f"seed {seed} step {k}: {out}"
        assert est.rejected["gated"] == 0
        np.testing.assert_allclose(est.velocity, [0.0, 15.0], atol=3.5)
