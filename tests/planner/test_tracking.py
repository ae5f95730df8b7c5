"""The constant-velocity track estimator."""

from __future__ import annotations

import numpy as np
import pytest

from planner.tracking import Detection, TrackEstimator, TrackParams, road_constrained_state


def test_converges_on_constant_velocity_target() -> None:
    rng = np.random.default_rng(0)
    est = TrackEstimator()
    for k in range(30):
        t = float(k)
        est.update(Detection(t=t, x=15.0 * t + rng.normal(0, 3), y=100 + rng.normal(0, 3)))
    np.testing.assert_allclose(est.velocity, [15.0, 0.0], atol=2.5)
    np.testing.assert_allclose(est.position, [15.0 * 29, 100.0], atol=4.0)
    assert est.position_sigma < 3.0


def _tracked(source: int = 1) -> TrackEstimator:
    est = TrackEstimator()
    for k in range(10):
        est.update(Detection(t=float(k), x=10.0 * k, y=0.0, sigma=1.0, source=source))
    return est


def test_one_source_alone_never_moves_the_track_out_of_its_gate() -> None:
    est = _tracked()
    # The target goes on east at 10 m/s, seen at 1 Hz; a phantom 850 m away reports it at
    # 5 Hz from another source for a minute: every phantom is gated, the track stays.
    for k in range(300):
        t = 10.0 + 0.2 * k
        if k % 5 == 0:
            assert est.update(Detection(t=t, x=10.0 * t, y=0.0, sigma=1.0, source=1)).accepted
        out = est.update(Detection(t=t, x=600.0, y=600.0, sigma=1.0, source=2))
        assert not out.accepted and out.reason == "gated"
    assert est.rejected["gated"] == 300 and est.resets == 0
    assert np.hypot(*(est.position - [690.0, 0.0])) < 3.0  # the last real sighting, t = 69


def test_two_sources_that_agree_outside_the_gate_reinitialise_the_track() -> None:
    est = _tracked()
    assert est.update(Detection(t=10.0, x=600.0, y=600.0, sigma=1.0, source=2)).reason == "gated"
    # A second source that disagrees with the first outlier does not make it true.
    assert est.update(Detection(t=10.5, x=-600.0, y=600.0, sigma=1.0, source=3)).reason == "gated"
    # One that agrees (within the gate of a track started at the first) does.
    out = est.update(Detection(t=11.0, x=603.0, y=601.0, sigma=1.0, source=3))
    assert out.accepted and out.reason == "reset" and est.resets == 1
    np.testing.assert_allclose(est.position, [603.0, 601.0], atol=3.0)
    # Agreement needs the detections close in time too (reset_window, 3 s).
    est = _tracked()
    est.update(Detection(t=10.0, x=600.0, y=600.0, sigma=1.0, source=2))
    assert est.update(Detection(t=14.0, x=600.0, y=600.0, sigma=1.0, source=3)).reason == "gated"


def test_a_cue_moves_the_track_where_no_second_source_agrees() -> None:
    est = _tracked()
    for k in range(5):
        est.update(Detection(t=10.0 + k, x=600.0, y=600.0, sigma=1.0, source=1))
    est.initialise(15.0, (600.0, 600.0), position_sigma=5.0)
    assert est.update(Detection(t=16.0, x=600.0, y=600.0, sigma=1.0, source=1)).accepted


def test_reset_sources_below_two_are_refused() -> None:
    with pytest.raises(ValueError, match="reset_sources"):
        TrackParams(reset_sources=1)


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


def _turn_detections() -> list[Detection]:
    """North at 16 m/s up x = 100 to the node (100, 0), then east along y = 0: the last
    detection (t = 7) is 12 m along the east arm, just out of the intersection."""
    dets = [Detection(t=float(k), x=100.0, y=-100.0 + 16.0 * k) for k in range(7)]
    return [*dets, Detection(t=7.0, x=112.0, y=0.0)]


# The four arms of the node (100, 0): south, north, west, east.
_SEG_START = np.array([[100.0, -100.0], [100.0, 0.0], [0.0, 0.0], [100.0, 0.0]])
_SEG_END = np.array([[100.0, 0.0], [100.0, 100.0], [100.0, 0.0], [200.0, 0.0]])


def test_road_constrained_state_follows_the_turn_the_filter_lags() -> None:
    est = TrackEstimator()
    dets = _turn_detections()
    for det in dets:
        est.update(det)
    # The filter still has the target mostly northbound, after it turned east (within
    # the gate, so no manoeuvre retry).
    assert est.velocity[1] > est.velocity[0] > 0.0
    fixes = np.array([[d.t, d.x, d.y] for d in dets])
    state = road_constrained_state(fixes, est.position, est.velocity, _SEG_START, _SEG_END)
    assert state is not None
    position, velocity = state
    speed = float(np.hypot(*est.velocity))
    np.testing.assert_allclose(velocity, [speed, 0.0], atol=1e-9)  # east, the filter's speed
    assert position[1] == 0.0 and 101.0 <= position[0] <= 125.0  # on the east arm


def test_road_constrained_state_keeps_an_agreeing_filter_and_needs_travel() -> None:
    est = TrackEstimator()
    dets = _turn_detections()[:4]  # northbound, mid-block on the south arm
    for det in dets:
        est.update(det)
    fixes = np.array([[d.t, d.x, d.y] for d in dets])
    # The filter agrees with the detections: its estimate is kept as it is.
    assert road_constrained_state(fixes, est.position, est.velocity,
                                  _SEG_START, _SEG_END) is None
    # A filter still heading the other way (a U-turn it has not followed yet) is turned.
    state = road_constrained_state(fixes, est.position, -est.velocity, _SEG_START, _SEG_END)
    assert state is not None
    np.testing.assert_allclose(state[0], [100.0, est.position[1]])  # the filter's place
    assert state[1][0] == 0.0 and state[1][1] == pytest.approx(float(np.hypot(*est.velocity)))
    # A target that has not moved 8 m within the window: the detections cannot tell.
    still = np.array([[0.0, 100.0, -50.0], [1.0, 100.0, -48.0], [2.0, 101.0, -47.0]])
    assert road_constrained_state(still, est.position, est.velocity,
                                  _SEG_START, _SEG_END) is None
    old = np.array([[0.0, 100.0, -90.0], [5.0, 100.0, -47.0]])  # 43 m, but 5 s back
    assert road_constrained_state(old, est.position, est.velocity,
                                  _SEG_START, _SEG_END) is None
    # Still in the intersection (5 m from the node): the arms cannot be told apart.
    box = np.array([[d.t, d.x, d.y] for d in _turn_detections()[:7]] + [[7.0, 105.0, 0.0]])
    assert road_constrained_state(box, est.position, -est.velocity,
                                  _SEG_START, _SEG_END) is None
