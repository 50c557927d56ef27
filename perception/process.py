"""``aapf-perception --from-camera NAME`` / ``--from-points NAME``: frames in, obstacles out.

:class:`FrameObstacles` is the process without the network (decode a frame, match it to the
joint state of its capture, run the :class:`~perception.pipeline.CloudPipeline`, cut the spheres
into obstacle messages); :class:`PerceptionNode` wires it to Zenoh. The Zenoh callbacks only
store bytes: joint states in a bounded queue, frames in a one-slot mailbox (a frame that
arrives while one is processed replaces the waiting one, so the process never falls behind
its camera).

A frame becomes the sets ``{source}``, ``{source}_1``, ``{source}_2``, ... of at most
``spheres_per_message`` spheres each, stamped with the frame's capture time and ``ttl``; the
first is always sent (empty when nothing is seen, so a required source stays fresh), a set
used by the previous frame and not by this one is sent empty once. If the process stops, its
sets expire after ``ttl`` at the planner.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import zenoh

from aapf_service.errors import ConfigError
from aapf_service.inbox import LatestSample
from aapf_service.kinematics import ModelParams, RobotModel
from aapf_service.processes import Stoppable
from aapf_service.protocol import (
    MAX_SPHERES,
    ObstacleSet,
    ProtocolError,
    Sphere,
    decode_depth_image,
    decode_joint_state,
    decode_point_cloud,
    encode_obstacles,
)
from aapf_service.session import ZenohOptions
from perception.depth import cloud_points_in_world, depth_points_in_world, sensor_in_world
from perception.joint_history import JointHistory
from perception.pipeline import CloudParams, CloudPipeline, FrameResult
from perception.self_filter import RobotSurface

log = logging.getLogger("perception")

Input = Literal["camera", "points"]
MAX_QUEUED_STATES = 4096
"""Joint states the callback keeps until the main thread takes them (8 s at 500 Hz)."""


@dataclass(frozen=True)
class FrameParams:
    """What the process reads and what it publishes.

    Attributes:
        input: ``camera`` (``{ns}/camera/{name}/depth``) or ``points`` (``{ns}/points/{name}``).
        name: The camera's or the sensor's name.
        source: The obstacle source (``""``: ``camera_{name}`` or ``points_{name}``).
        ttl: Time to live of each obstacle set [s].
        stride: Every ``stride``-th row and column of a depth image is used.
        spheres_per_message: Most spheres in one obstacle message.
        state_tolerance: A frame whose capture is further than this from every joint state
            [s] is dropped (the arm's position at the capture is unknown).
        max_lead: Moving spheres are published where they are at the newest joint state's
            stamp (the robot's now, as near as this process knows it), moved along their
            velocity from the frame's capture by at most this [s] (0: where they were seen);
            the set is stamped with that time. A frame reaches the planner 30 to 70 ms after
            its capture here (render, transport, processing): 2 to 4 cm at 0.6 m/s.
        cloud: The crop box, the self-filter and the spheres.
        model: The robot (and tool) the self-filter removes; it must be the planner's.
    """

    input: Input
    name: str
    source: str = ""
    ttl: float = 0.5
    stride: int = 2
    spheres_per_message: int = 256
    state_tolerance: float = 0.05
    max_lead: float = 0.2
    cloud: CloudParams = field(default_factory=CloudParams)
    model: ModelParams = field(default_factory=lambda: ModelParams(layout="paper"))

    def __post_init__(self) -> None:
        if self.input not in ("camera", "points"):
            raise ConfigError("perception.input", self.input, "camera or points")
        if not self.name or "/" in self.name:
            raise ConfigError("perception.name", self.name, "a name without '/'")
        if not (math.isfinite(self.ttl) and 0.01 <= self.ttl <= 60.0):
            raise ConfigError("perception.ttl", self.ttl, "in [0.01, 60] s")
        if not 1 <= self.stride <= 16:
            raise ConfigError("perception.stride", self.stride, "1 to 16")
        if not 1 <= self.spheres_per_message <= MAX_SPHERES:
            raise ConfigError(
                "perception.spheres_per_message", self.spheres_per_message, f"1 to {MAX_SPHERES}"
            )
        if not 0.0 < self.state_tolerance <= 1.0:
            raise ConfigError("perception.state_tolerance", self.state_tolerance, "(0, 1] s")
        if not (math.isfinite(self.max_lead) and 0.0 <= self.max_lead <= 1.0):
            raise ConfigError("perception.max_lead", self.max_lead, "in [0, 1] s")

    @property
    def obstacle_source(self) -> str:
        return self.source or f"{self.input}_{self.name}"


@dataclass
class FrameCounts:
    """What became of the frames so far."""

    frames: int = 0
    """Frames turned into obstacles."""
    rejected: int = 0
    """Frames (or joint states) that broke the contract."""
    unmatched: int = 0
    """Frames with no joint state near their capture time."""
    with_motion: int = 0
    """Frames in which some object was given a velocity."""
    last_rejection: str = ""


class FrameObstacles:
    """Frames to obstacle sets, without the network (the tests drive it directly)."""

    def __init__(self, params: FrameParams, surface: RobotSurface | None = None) -> None:
        self.params = params
        if surface is None:
            surface = RobotSurface(RobotModel(params.model), params.cloud.surface_step)
        self.pipeline = CloudPipeline(surface, params.cloud)
        self.history = JointHistory(tolerance=params.state_tolerance)
        self.counts = FrameCounts()
        self.last_result: FrameResult | None = None
        self._sources_used = 1

    @property
    def sources(self) -> tuple[str, ...]:
        """The obstacle sources of the last frame, the first always."""
        base = self.params.obstacle_source
        return (base, *(f"{base}_{k}" for k in range(1, self._sources_used)))

    def on_joint_state(self, key: str, payload: bytes) -> None:
        try:
            self.history.add(decode_joint_state(key, payload))
        except ProtocolError as error:
            self._reject(str(error))

    def on_frame(self, key: str, payload: bytes) -> list[tuple[str, ObstacleSet]]:
        """The obstacle sets of one frame (none if it was rejected or unmatched)."""
        try:
            if self.params.input == "camera":
                image = decode_depth_image(key, payload)
                stamp, pose = image.stamp, image.pose
                points = depth_points_in_world(
                    image, self.params.cloud.max_range, self.params.stride
                )
            else:
                cloud = decode_point_cloud(key, payload)
                stamp, pose = cloud.stamp, cloud.pose
                points = cloud_points_in_world(cloud)
        except ProtocolError as error:
            self._reject(str(error))
            return []
        q = self.history.at(stamp)
        if q is None:
            self.counts.unmatched += 1
            newest = self.history.newest_stamp
            log.debug("frame at %.3f s: no joint state near it (newest %s)", stamp, newest)
            return []
        result = self.pipeline.process(points, q, stamp, sensor_in_world(pose))
        self.last_result = result
        self.counts.frames += 1
        self.counts.with_motion += result.moving > 0
        newest = self.history.newest_stamp
        lead = 0.0 if newest is None else min(max(0.0, newest - stamp), self.params.max_lead)
        return self._messages(stamp + lead, ahead(result.spheres, lead))

    def _messages(self, stamp: float, spheres: tuple[Sphere, ...]) -> list[tuple[str, ObstacleSet]]:
        size = self.params.spheres_per_message
        used = max(1, math.ceil(len(spheres) / size))
        base = self.params.obstacle_source
        messages = []
        for k in range(max(used, self._sources_used)):
            source = base if k == 0 else f"{base}_{k}"
            chunk = spheres[k * size : (k + 1) * size]  # empty past the frame's spheres
            messages.append((source, ObstacleSet(stamp, self.params.ttl, chunk)))
        self._sources_used = used
        return messages

    def _reject(self, reason: str) -> None:
        self.counts.rejected += 1
        if self.counts.rejected == 1 or reason != self.counts.last_rejection:
            log.warning("rejected (%d so far): %s", self.counts.rejected, reason)
        self.counts.last_rejection = reason


def ahead(spheres: tuple[Sphere, ...], lead: float) -> tuple[Sphere, ...]:
    """The spheres ``lead`` [s] later: the moving ones moved along their velocity."""
    if lead <= 0.0:
        return spheres
    moved = []
    for s in spheres:
        if any(s.velocity):
            (x, y, z), (vx, vy, vz) = s.center, s.velocity
            s = replace(s, center=(x + vx * lead, y + vy * lead, z + vz * lead))
        moved.append(s)
    return tuple(moved)


class PerceptionNode:
    """:class:`FrameObstacles` on Zenoh."""

    def __init__(
        self,
        session: zenoh.Session,
        zenoh_options: ZenohOptions,
        frames: FrameObstacles,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        keys = zenoh_options.keys
        params = frames.params
        self.frames = frames
        self._session = session
        self._clock = clock
        self._states: deque[tuple[str, bytes]] = deque(maxlen=MAX_QUEUED_STATES)
        self._frame = LatestSample()
        self.frame_key = (
            keys.camera_depth(params.name) if params.input == "camera" else keys.points(params.name)
        )
        self._state_sub = session.declare_subscriber(
            keys.joint_states,
            lambda s: self._states.append((str(s.key_expr), s.payload.to_bytes())),
        )
        self._frame_sub = session.declare_subscriber(
            self.frame_key, lambda s: self._frame.put(str(s.key_expr), s.payload.to_bytes())
        )
        self._keys = keys
        self._publishers: dict[str, zenoh.Publisher] = {}
        self.failed = 0
        """Frames whose processing raised (logged with the traceback once)."""

    def _drain_states(self) -> None:
        while self._states:
            key, payload = self._states.popleft()
            self.frames.on_joint_state(key, payload)

    def _publish(self, messages: list[tuple[str, ObstacleSet]]) -> None:
        for source, message in messages:
            publisher = self._publishers.get(source)
            if publisher is None:
                publisher = self._session.declare_publisher(self._keys.obstacles(source))
                self._publishers[source] = publisher
            publisher.put(encode_obstacles(message, layout="columns"))

    def run(self, stop: Stoppable, report_every: float = 10.0) -> None:
        """Until ``stop``: each frame as it comes (the newest one when several came)."""
        next_report = self._clock() + report_every
        seconds: list[float] = []
        while not stop.is_set():
            arrived = self._frame.wait(0.05)
            self._drain_states()
            if arrived:
                sample = self._frame.take()
                if sample is not None:
                    start = self._clock()
                    self._drain_states()  # the states up to the frame's arrival
                    try:
                        messages = self.frames.on_frame(*sample)
                    except Exception:  # a frame must never end the process: say it, go on
                        self.failed += 1
                        if self.failed == 1:
                            log.exception("a frame failed (counted; the next ones are tried)")
                        messages = []
                    self._publish(messages)
                    seconds.append(self._clock() - start)
            now = self._clock()
            if now >= next_report:
                next_report = now + report_every
                self._report(seconds)
                seconds.clear()

    def _report(self, seconds: list[float]) -> None:
        counts = self.frames.counts
        result = self.frames.last_result
        cost = (
            f"frame p50 {1e3 * float(np.median(seconds)):.1f} ms, max {1e3 * max(seconds):.1f} ms"
            if seconds
            else "no frame"
        )
        spheres = (
            f", {len(result.spheres)} spheres ({result.held} held hidden), {result.moving} moving"
            " objects"
            if result is not None
            else ""
        )
        log.info(
            "%d frames (%s%s), %d with moving objects, %d skipped as superseded, %d without a"
            " joint state, %d rejected, %d failed",
            counts.frames,
            cost,
            spheres,
            counts.with_motion,
            self._frame.superseded,
            counts.unmatched,
            counts.rejected,
            self.failed,
        )
