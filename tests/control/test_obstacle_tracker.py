"""The obstacle tracker: phantoms never confirmed, a static obstacle kept while passed, a moving one's velocity."""

from __future__ import annotations

import numpy as np

from perception.obstacle_tracker import ObstacleTracker, TrackerSettings
from vehicle.camera import CameraGeometry
from vehicle.params import PASSENGER_CAR


def _tracker() -> ObstacleTracker:
    return ObstacleTracker(CameraGeometry.for_vehicle(PASSENGER_CAR))


def test_a_one_frame_phantom_is_never_confirmed() -> None:
    tr = _tracker()
    pose = (0.0, 0.0, 0.0)
    out = tr.update(0.0, pose, np.array([[30.0, 0.0, 1.0]]))
    assert out.shape == (0, 5)
    for k in range(1, 10):
        out = tr.update(0.05 * k, pose, np.zeros((0, 3)))
        assert out.shape == (0, 5)
    assert not tr.tracks  # dropped


def test_a_static_obstacle_is_confirmed_and_kept_out_of_view() -> None:
    tr = _tracker()
    rng = np.random.default_rng(0)
    for k in range(10):  # seen ahead with a little noise
        z = np.array([[40.0 + rng.normal(0, 0.2), 2.0 + rng.normal(0, 0.1), 1.0]])
        out = tr.update(0.05 * k, (0.0, 0.0, 0.0), z)
    assert out.shape == (1, 5)
    assert abs(out[0, 0] - 40.0) < 0.5 and np.allclose(out[0, 3:], 0.0)  # static: no velocity
    for k in range(10, 30):  # the vehicle beside it: out of the camera's view, unseen
        out = tr.update(0.05 * k, (40.0, 0.0, 0.0), np.zeros((0, 3)))
    assert out.shape == (1, 5)  # still there for the planner
    assert abs(out[0, 0] - 40.0) < 0.5


def test_an_obstacle_unseen_in_view_is_dropped() -> None:
    tr = _tracker()
    for k in range(6):
        tr.update(0.05 * k, (0.0, 0.0, 0.0), np.array([[30.0, 0.0, 1.0]]))
    for k in range(6, 20):
        out = tr.update(0.05 * k, (0.0, 0.0, 0.0), np.zeros((0, 3)))
    assert out.shape == (0, 5)


def test_a_moving_car_gets_its_velocity() -> None:
    tr = _tracker()
    for k in range(40):
        t = 0.05 * k
        out = tr.update(t, (0.0, 0.0, 0.0), np.array([[30.0 + 10.0 * t, 0.0, 0.9]]))
    assert out.shape == (1, 5)
    assert abs(out[0, 3] - 10.0) < 1.5 and abs(out[0, 4]) < 0.5


def _cut_off_range(tr: ObstacleTracker) -> float:
    """A range straight ahead (m) that the camera sees only within its bottom `clip_margin`."""
    xs = np.arange(1.0, 30.0, 0.05)
    pts = np.stack((xs, np.zeros_like(xs)), axis=1)
    pose = (0.0, 0.0, 0.0)
    seen = tr.in_view(pts, pose)
    whole = tr.in_view(pts, pose, margin=tr.settings.clip_margin, bottom=tr.settings.clip_margin)
    cut = np.nonzero(seen & ~whole)[0]
    assert cut.size, "no cut-off band at the image's bottom"
    return float(xs[cut[cut.size // 2]])


def test_a_cut_off_box_keeps_its_track_but_neither_moves_nor_starts_one() -> None:
    tr = _tracker()
    for k in range(8):  # seen whole from afar
        out = tr.update(0.05 * k, (0.0, 0.0, 0.0), np.array([[30.0, 0.0, 0.8]]))
    assert out.shape == (1, 5)
    # the vehicle closes in: the frame cuts the box at its bottom and the circle slides 1.5 m sideways
    x_cut = _cut_off_range(tr)
    pose = (30.0 - 0.8 - x_cut, 0.0, 0.0)
    for k in range(8, 40):
        out = tr.update(0.05 * k, pose, np.array([[30.0, 1.5, 0.8]]))
    assert out.shape == (1, 5)  # kept alive by the cut-off detections (not dropped as unseen)
    assert abs(out[0, 1]) < 0.2  # and not moved by them
    fresh = _tracker()
    for k in range(10):  # a box only ever seen cut off starts no track
        assert fresh.update(0.05 * k, pose, np.array([[30.0, 1.5, 0.8]])).shape == (0, 5)


def test_a_static_track_covers_its_detections_sideways_and_does_not_move() -> None:
    # the near face's circle drifts 0.8 m sideways and 2 m along as the view changes: the track
    # covers both sideways places (a union across the line of sight) and reads as static
    tr = _tracker()
    for k in range(30):
        y = 2.0 + 0.8 * k / 29
        x = 40.0 + 2.0 * k / 29
        out = tr.update(0.05 * k, (0.3 * k, 0.0, 0.0), np.array([[x, y, 1.0]]))
    assert out.shape == (1, 5)
    assert np.allclose(out[0, 3:], 0.0)  # drifting 2.8 m/s but gone less than moving_distance: static
    # the first (innermost) circle's edge stays covered, and the last one's (to 0.15 m: the line of
    # sight is a few degrees off the x axis, so sideways is not quite y)
    assert out[0, 1] - out[0, 2] <= 2.0 - 1.0 + 0.15
    assert out[0, 1] + out[0, 2] >= 2.8 + 1.0 - 0.15
    assert out[0, 2] <= tr.settings.max_union_radius


def test_an_established_static_track_outlasts_the_detectors_misses() -> None:
    tr = _tracker()
    for k in range(12):  # seen often enough to be established
        tr.update(0.05 * k, (0.0, 0.0, 0.0), np.array([[40.0, 0.0, 1.0]]))
    for k in range(12, 52):  # 2 s unseen though in view (the detector misses it)
        out = tr.update(0.05 * k, (0.0, 0.0, 0.0), np.zeros((0, 3)))
    assert out.shape == (1, 5)
    for k in range(52, 100):  # still unseen: gone once out_of_view_s has passed since it was seen
        out = tr.update(0.05 * k, (0.0, 0.0, 0.0), np.zeros((0, 3)))
    assert out.shape == (0, 5)


def test_a_far_walls_range_error_is_not_motion() -> None:
    # a wall 60 m ahead whose detected range grows by 20 m/s: beyond velocity_range, no velocity
    tr = _tracker()
    for k in range(10):
        out = tr.update(0.05 * k, (0.0, 0.0, 0.0), np.array([[60.0 + 1.0 * k, 0.0, 3.0]]))
    assert out.shape == (1, 5)
    assert np.allclose(out[0, 3:], 0.0)


def test_an_established_box_the_car_stands_close_before_is_kept_unseen() -> None:
    """The detector loses a box that fills the bottom of the frame: a car standing before a wall it
    has seen (within `keep_near` of the camera) keeps it, however long; farther off it is dropped."""
    for ahead, kept in ((8.0, True), (30.0, False)):
        tr = _tracker()
        assert ahead < tr.settings.keep_near + tr.camera.mount.forward or not kept
        for k in range(12):  # seen often enough to be established
            tr.update(0.05 * k, (0.0, 0.0, 0.0), np.array([[ahead, 0.0, 2.0]]))
        for k in range(12, 200):  # 9.4 s unseen, standing still
            out = tr.update(0.05 * k, (0.0, 0.0, 0.0), np.zeros((0, 3)))
        assert (out.shape[0] == 1) is kept, ahead
    # seen only from afar, then unseen as the car closes in: a detector miss, not a box filling the
    # frame: dropped as before (else a misplaced track would stop the car for good)
    tr = _tracker()
    for k in range(12):
        tr.update(0.05 * k, (0.0, 0.0, 0.0), np.array([[30.0, 0.0, 2.0]]))
    for k in range(12, 200):
        out = tr.update(0.05 * k, (22.0, 0.0, 0.0), np.zeros((0, 3)))  # 8 m before it now
    assert out.shape[0] == 0
    # and one beside the car's line (a box passed on a curve) is not held either
    tr = _tracker()
    for k in range(12):
        tr.update(0.05 * k, (0.0, 0.0, 0.0), np.array([[8.0, 4.0, 1.0]]))
    for k in range(12, 200):
        out = tr.update(0.05 * k, (0.0, 0.0, 0.0), np.zeros((0, 3)))
    assert out.shape[0] == 0


def test_without_the_union_a_static_track_is_its_filtered_circle() -> None:
    # the same drift as above: the detector check's tracker reports where the filter has the
    # circle (between the first and the last place), not the cover of both
    tr = ObstacleTracker(CameraGeometry.for_vehicle(PASSENGER_CAR), TrackerSettings(union=False))
    for k in range(30):
        y = 2.0 + 0.8 * k / 29
        out = tr.update(0.05 * k, (0.3 * k, 0.0, 0.0), np.array([[40.0 + 2.0 * k / 29, y, 1.0]]))
    assert out.shape == (1, 5) and np.allclose(out[0, 3:], 0.0)
    assert abs(out[0, 2] - 1.0) < 0.05  # the detections' radius, not a union's
    assert 2.0 < out[0, 1] <= 2.8


def test_a_track_stands_once_settled_and_a_lead_car_never_does() -> None:
    tr = _tracker()
    settle = tr.settings.settle_frames
    for k in range(settle + 5):
        tr.update(0.05 * k, (0.0, 0.0, 0.0), np.array([[40.0, 2.0, 1.0], [30.0 + 0.5 * k, 0.0, 0.9]]))
        standing = tr.standing()
        assert standing.shape == (tr.confirmed(0.05 * k).shape[0],)
        if k == settle - 2:  # both confirmed, neither tracked long enough yet
            assert standing.tolist() == [False, False]
    # the box has stood still; the car ahead (10 m/s) has gone more than moving_distance
    assert standing.tolist() == [True, False]


def test_a_track_first_seen_close_ahead_never_stands() -> None:
    # a circle that starts a track at a few metres (a box filling the frame's bottom, its circle
    # sliding off it) is kept, but the detector check does not charge candidates for it
    tr = _tracker()
    near = tr.settings.stand_range - 4.0  # m ahead of the camera
    eye_x = tr.camera.mount.forward
    for k in range(tr.settings.settle_frames + 5):
        tr.update(0.05 * k, (0.0, 0.0, 0.0), np.array([[eye_x + near, 1.5, 0.8], [40.0, -2.0, 1.0]]))
    assert tr.confirmed(1.0).shape[0] == 2
    assert tr.standing().tolist() == [False, True]
