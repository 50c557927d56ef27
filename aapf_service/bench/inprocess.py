"""Benchmarks of the tick in process: the loop driven in simulated time, the command fed back
as the next joint state (the robot follows exactly), timed with ``time.perf_counter``."""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from aapf_service.bench.scenes import surface_cloud
from aapf_service.config import ServiceConfig
from aapf_service.demo import goal_of
from aapf_service.kinematics import RobotModel
from aapf_service.loop import PlannerLoop, TickInputs, TickOutput
from aapf_service.protocol import GoalRequest, JointState, ObstacleSet, Sphere
from aapf_service.scene import load_scene

FloatArray = npt.NDArray[np.float64]


def percentiles(seconds: list[float]) -> dict[str, float]:
    """Median, p90, p99 and max of tick times, in milliseconds."""
    values = np.array(seconds) * 1e3
    return {
        "ticks": len(values),
        "p50_ms": float(np.percentile(values, 50)),
        "p90_ms": float(np.percentile(values, 90)),
        "p99_ms": float(np.percentile(values, 99)),
        "max_ms": float(values.max()),
    }


@dataclass
class EchoBench:
    """A planner loop and a robot that is exactly where it was commanded, one tick later."""

    loop: PlannerLoop
    q: FloatArray
    t: float = 0.0
    seq: int = 0

    @classmethod
    def printer(cls, config: ServiceConfig, robot: RobotModel) -> EchoBench:
        scene = load_scene("printer")
        bench = cls(PlannerLoop(config, robot), np.array(scene.scene.start))
        spheres = tuple(
            Sphere(o.id, o.center, o.radius, o.influence, o.gain, o.adaptive)
            for o in scene.obstacles
        )
        bench.loop.on_obstacles("scene", ObstacleSet(0.0, 1e9, spheres), 0.0)
        return bench

    def tick(self) -> tuple[TickOutput, float]:
        """One tick; returns its output and its duration [s]."""
        period = self.loop.config.loop.period
        self.seq += 1
        inputs = TickInputs(JointState(self.t, self.seq, tuple(self.q), (0.0,) * 6))
        start = time.perf_counter()
        output = self.loop.tick(inputs, self.t)
        elapsed = time.perf_counter() - start
        if output.command is not None:
            self.q = np.array(output.command.position)
        self.t += period
        return output, elapsed

    def back_and_forth(self, robot: RobotModel, count: int) -> Iterator[tuple[float, str]]:
        """``count`` ticks of approaches to the printer goal and back to the start pose, each
        held for 25 ticks once it ended: per tick its duration [s] and, on the tick a goal is
        left, how it ended (else ``""``)."""
        home = robot.configuration(tuple(self.q)).grasp_position
        goals = [
            goal_of("printer", robot),
            GoalRequest("home", (float(home[0]), float(home[1]), float(home[2]))),
        ]
        which, settled = 0, 0
        self.loop.on_goal(goals[which], self.t)
        for _ in range(count):
            output, elapsed = self.tick()
            ended = ""
            if output.state in ("converged", "stalled", "fault"):
                settled += 1
                if settled > 25:
                    ended, which, settled = output.state, 1 - which, 0
                    self.loop.on_goal(goals[which], self.t)
            yield elapsed, ended


def printer_ticks(count: int, config: ServiceConfig | None = None) -> dict[str, object]:
    """Tick cost over ``count`` ticks of back-and-forth approaches to the printer goal (the
    paper's goal, then the start pose again), with the printer scene's 180 spheres."""
    config = config if config is not None else ServiceConfig()
    robot = RobotModel(config.model)
    bench = EchoBench.printer(config, robot)
    for _ in range(5):
        bench.tick()  # seed
    times: list[float] = []
    outcomes: list[str] = []
    for elapsed, ended in bench.back_and_forth(robot, count):
        times.append(elapsed)
        if ended:
            outcomes.append(ended)
    return {"name": "printer_ticks", **percentiles(times), "outcomes": outcomes}


def obstacle_scaling(
    counts: tuple[int, ...], ticks: int = 1500, config: ServiceConfig | None = None
) -> dict[str, object]:
    """Tick cost of the printer approach with ``counts`` extra spheres on the cell's surfaces
    (one perception source), over at most ``ticks`` ticks."""
    config = config if config is not None else ServiceConfig()
    robot = RobotModel(config.model)
    rows = []
    for count in counts:
        bench = EchoBench.printer(config, robot)
        cloud = surface_cloud(count)
        started = time.perf_counter()
        bench.loop.on_obstacles("camera", ObstacleSet(0.0, 1e9, cloud), 0.0)
        ingest = time.perf_counter() - started
        for _ in range(5):
            bench.tick()
        bench.loop.on_goal(goal_of("printer", robot), bench.t)
        times, near, state = [], [], ""
        for _ in range(ticks):
            output, elapsed = bench.tick()
            times.append(elapsed)
            near.append(len(bench.loop.near_obstacles))
            state = output.state
            if state in ("converged", "stalled", "fault"):
                break
        rows.append(
            {
                "spheres": count + 180,
                **percentiles(times),
                "near_mean": float(np.mean(near)),
                "ingest_ms": ingest * 1e3,
                "outcome": state,
            }
        )
    return {"name": "obstacle_scaling", "rows": rows}


def resident_mib() -> float:
    """This process's resident memory now [MiB] (Linux ``/proc/self/statm``)."""
    import os

    pages = int(Path("/proc/self/statm").read_text().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def memory_growth(ticks: int, config: ServiceConfig | None = None) -> dict[str, object]:
    """Resident memory after start and every tenth of ``ticks``."""
    config = config if config is not None else ServiceConfig()
    robot = RobotModel(config.model)
    bench = EchoBench.printer(config, robot)
    samples = [(0, resident_mib())]
    for k, _ in enumerate(bench.back_and_forth(robot, ticks), start=1):
        if k % max(1, ticks // 10) == 0:
            samples.append((k, resident_mib()))
    return {
        "name": "memory_growth",
        "samples": [{"ticks": k, "rss_mib": m} for k, m in samples],
    }
