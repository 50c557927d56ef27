"""Velocities of objects from frame to frame: moving clouds get their velocity, structure and
still objects none, and the tracks start over where frames do not follow each other."""

from __future__ import annotations

import numpy as np
import pytest

from aapf_service.errors import ConfigError
from perception.spheres import SphereParams, voxel_spheres
from perception.tracking import ObjectTracker, TrackParams

PARAMS = SphereParams(voxel_size=0.04, min_points=1)


def ball(rng: np.random.Generator, centre, radius: float = 0.05, count: int = 400) -> np.ndarray:
    """Points on the half of a sphere's surface facing -x (what a camera on that side sees)."""
    directions = rng.normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1)[:, None]
    directions[:, 0] = -np.abs(directions[:, 0])
    return np.asarray(centre) + radius * directions


def wall(rng: np.random.Generator, x: float, count: int = 4000) -> np.ndarray:
    """A 1 m x 1 m plane at ``x`` (hundreds of voxels: structure)."""
    yz = rng.uniform((-0.5, 0.2), (0.5, 1.2), size=(count, 2))
    return np.column_stack((np.full(count, x), yz))


def frame(tracker, points, stamp):
    spheres = voxel_spheres(points, PARAMS, lambda c, m, n: tracker.velocities(stamp, c, m, n))
    return spheres.spheres


def test_a_moving_ball_gets_its_velocity_and_the_wall_behind_it_none(rng):
    tracker = ObjectTracker(TrackParams(), PARAMS.voxel_size)
    velocity = np.array([0.1, -0.6, 0.2])
    start = np.array([0.2, 0.4, 0.6])
    dt = 1.0 / 15.0
    for k in range(8):
        centre = start + velocity * k * dt
        points = np.vstack((ball(rng, centre), wall(rng, 0.8)))
        spheres = frame(tracker, points, 10.0 + k * dt)
        near = [s for s in spheres if np.linalg.norm(np.subtract(s.center, centre)) < 0.1]
        far = [s for s in spheres if s.center[0] > 0.7]
        assert near and len(far) > 100
        assert all(s.velocity == (0.0, 0.0, 0.0) for s in far)  # the wall stands still
        if k < 2:  # seen once or twice: no velocity yet (the window is three frames)
            assert all(s.velocity == (0.0, 0.0, 0.0) for s in near)
        else:
            for s in near:
                assert np.linalg.norm(np.subtract(s.velocity, velocity)) < 0.1, s.velocity
        assert tracker.moving == (0 if k < 2 else 1)


def test_a_still_object_seen_with_noise_or_partly_hidden_stands_still(rng):
    """Noise, and a centroid that wanders back and forth by 2.5 cm a frame (what the arm hides
    of an object comes and goes): faster than ``min_speed`` from frame to frame, but not
    going anywhere."""
    tracker = ObjectTracker(TrackParams(), PARAMS.voxel_size)
    for k in range(12):
        points = ball(rng, (0.3, 0.0, 0.5)) + rng.normal(scale=0.003, size=(400, 3))
        shown = points[points[:, 1] < 0.03] if k % 2 else points  # the +y side hidden
        spheres = frame(tracker, shown, k / 15.0)
        assert all(s.velocity == (0.0, 0.0, 0.0) for s in spheres)
    assert tracker.moving == 0


def test_two_balls_crossing_keep_their_own_velocities(rng):
    tracker = ObjectTracker(TrackParams(), PARAMS.voxel_size)
    dt = 1.0 / 30.0
    a0, va = np.array([0.0, -0.3, 0.5]), np.array([0.0, 0.8, 0.0])
    b0, vb = np.array([0.0, 0.3, 0.8]), np.array([0.0, -0.8, 0.0])
    for k in range(10):
        a, b = a0 + va * k * dt, b0 + vb * k * dt
        spheres = frame(tracker, np.vstack((ball(rng, a), ball(rng, b))), k * dt)
        if k < 3:
            continue
        for centre, velocity in ((a, va), (b, vb)):
            mine = [s for s in spheres if np.linalg.norm(np.subtract(s.center, centre)) < 0.1]
            assert mine
            for s in mine:
                assert np.linalg.norm(np.subtract(s.velocity, velocity)) < 0.2


@pytest.mark.parametrize("gap", [0.5, -0.1])
def test_frames_that_do_not_follow_each_other_start_the_tracks_over(rng, gap):
    """A frame long after the last (the camera stalled) or before it (out of order) gives no
    velocity: the objects' motion in between is unknown."""
    tracker = ObjectTracker(TrackParams(max_gap=0.3), PARAMS.voxel_size)
    for k in range(3):
        frame(tracker, ball(rng, (0.3, 0.05 * k, 0.5)), 0.1 * k)
    assert tracker.moving == 1
    spheres = frame(tracker, ball(rng, (0.3, 0.15, 0.5)), 0.2 + gap)
    assert spheres and all(s.velocity == (0.0, 0.0, 0.0) for s in spheres)
    assert tracker.moving == 0


def test_an_object_that_jumps_further_than_it_can_travel_is_new(rng):
    tracker = ObjectTracker(TrackParams(max_speed=2.0, window=2), PARAMS.voxel_size)
    frame(tracker, ball(rng, (0.3, 0.0, 0.5)), 0.0)
    spheres = frame(tracker, ball(rng, (0.3, 0.5, 0.5)), 0.1)  # 5 m/s
    assert all(s.velocity == (0.0, 0.0, 0.0) for s in spheres)
    spheres = frame(tracker, ball(rng, (0.3, 0.6, 0.5)), 0.2)  # 1 m/s from there
    assert all(abs(s.velocity[1] - 1.0) < 0.15 for s in spheres)


def test_tracking_off_gives_no_velocities_and_parameters_are_checked(rng):
    tracker = ObjectTracker(TrackParams(enabled=False), PARAMS.voxel_size)
    for k in range(3):
        spheres = frame(tracker, ball(rng, (0.3, 0.1 * k, 0.5)), 0.1 * k)
        assert all(s.velocity == (0.0, 0.0, 0.0) for s in spheres)
    for bad in ({"max_voxels": 0}, {"window": 1}, {"max_speed": float("nan")}):
        with pytest.raises(ConfigError):
            TrackParams(**bad)


def test_an_object_of_another_size_is_not_the_one_that_was_there(rng):
    """A small ball gone and a box of many more voxels near where it was: a new object."""
    tracker = ObjectTracker(TrackParams(window=2), PARAMS.voxel_size)
    frame(tracker, ball(rng, (0.3, 0.0, 0.5), radius=0.02), 0.0)
    box = rng.uniform((0.27, 0.0, 0.47), (0.36, 0.09, 0.56), size=(3000, 3))
    spheres = frame(tracker, box, 1.0 / 15.0)
    assert len(spheres) > 8 and all(s.velocity == (0.0, 0.0, 0.0) for s in spheres)


def test_an_object_that_lurches_or_swells_is_not_given_a_velocity(rng):
    """Fragments of a surface seen through a gap flicker: their centroid jumps unevenly and
    their size changes. A steady mover of the same mean speed is given its velocity."""
    dt = 1.0 / 15.0

    def run(centres, radii):
        tracker = ObjectTracker(TrackParams(), PARAMS.voxel_size)
        for k, (y, radius) in enumerate(zip(centres, radii, strict=True)):
            # the seen half's centroid stays at x = 0.3 whatever the radius
            spheres = frame(tracker, ball(rng, (0.3 + radius / 2, y, 0.5), radius), k * dt)
        return spheres, tracker.moving

    spheres, moving = run((0.0, 0.04, 0.08), (0.05,) * 3)
    assert moving == 1 and all(abs(s.velocity[1] - 0.6) < 0.1 for s in spheres)
    _, moving = run((0.0, 0.07, 0.08), (0.05,) * 3)  # lurched 7 cm, then 1 cm
    assert moving == 0
    _, moving = run((0.0, 0.04, 0.08), (0.02, 0.05, 0.08))  # swelled from 1 voxel to many
    assert moving == 0
