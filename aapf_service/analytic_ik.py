"""Closed-form inverse kinematics of the UR arm's grasp frame: every solution at once.

The UR arms have three parallel axes (shoulder lift, elbow, wrist 1) and a wrist whose last two
axes cross the third's normal, so a grasp pose has at most eight configurations in
``[-pi, pi)^6``, each in closed form (K. Hawkins, "Analytic inverse kinematics for the Universal
Robots UR-5/UR-10 arms", 2013, derived here again from the Denavit-Hartenberg chain; see the
comments of :meth:`AnalyticIk.solutions`). Damped least squares (:mod:`inverse_kinematics`)
converges to the branch of its seed and, from some seeds, stalls 1-2 cm short of a reachable
pose; this finds every branch exactly, in about 0.8 ms (Python; p50 over 300 poses here).

The chain is the UR5's nominal Denavit-Hartenberg one (:data:`UR5`); where it sits in the
model (the DH base in the world, the grasp frame on the DH flange) is read off the Pinocchio
model and checked at construction: a model that is not this chain is a :class:`ModelError`.
Real arms are factory-calibrated off the nominal chain (by 1-2 mm at the flange, says
ur_analytic_ik's README; not measured here); the planner works on the nominal model, as this
does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from aapf_service.errors import ModelError
from aapf_service.inverse_kinematics import nearest_turn
from aapf_service.kinematics import RobotModel

FloatArray = npt.NDArray[np.float64]

CHECK_TOLERANCE = 1e-9
"""The model's grasp pose and the chain's may differ by this much at the check's
configurations [m, and rad through the rotation matrices' entries]."""
SOLUTION_TOLERANCE = 1e-7
"""A candidate is a solution when its forward kinematics meets the pose this closely [m and
rotation matrix entries]: it drops the spurious candidates that the arc-cosines' rounding
lets through near the workspace's boundary."""


@dataclass(frozen=True)
class URChain:
    """The Denavit-Hartenberg lengths of a UR arm [m] (the twists are the same on every UR:
    ``pi/2, 0, 0, pi/2, -pi/2, 0``).

    Attributes:
        d1: Shoulder height.
        a2: Upper arm length (negative in UR's convention).
        a3: Forearm length (negative).
        d4: Shoulder-to-wrist offset across the arm's plane.
        d5: Wrist 1 to wrist 2.
        d6: Wrist 2 to the flange.
    """

    d1: float
    a2: float
    a3: float
    d4: float
    d5: float
    d6: float

    def link(self, index: int, angle: float) -> FloatArray:
        """The homogeneous transform of DH link ``index`` (0-5) at joint angle ``angle``."""
        a = (0.0, self.a2, self.a3, 0.0, 0.0, 0.0)[index]
        d = (self.d1, 0.0, 0.0, self.d4, self.d5, self.d6)[index]
        alpha = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)[index]
        ct, st = math.cos(angle), math.sin(angle)
        ca, sa = math.cos(alpha), math.sin(alpha)
        return np.array(
            [
                [ct, -st * ca, st * sa, a * ct],
                [st, ct * ca, -ct * sa, a * st],
                [0.0, sa, ca, d],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )

    def flange(self, q: npt.ArrayLike) -> FloatArray:
        """The flange's pose in the DH base at joint angles ``q`` [rad], homogeneous (4, 4)."""
        pose = np.eye(4)
        for index, angle in enumerate(np.asarray(q, dtype=np.float64)):
            pose = pose @ self.link(index, float(angle))
        return pose


UR5 = URChain(d1=0.089159, a2=-0.425, a3=-0.39225, d4=0.10915, d5=0.09465, d6=0.0823)
"""The UR5's nominal chain (Universal Robots' published DH parameters)."""


def _wrap(angle: float) -> float:
    """``angle`` in ``[-pi, pi)`` [rad]."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class AnalyticIk:
    """Every configuration of ``robot`` that puts its grasp frame at a pose.

    Args:
        robot: The model (its frame ``base`` is the DH base; the grasp frame rides on the
            flange).
        chain: The arm's DH lengths.

    Raises:
        ModelError: The model's grasp frame does not follow ``chain`` (another arm, or joint
            zeros that are not the DH ones).
    """

    def __init__(self, robot: RobotModel, chain: URChain = UR5) -> None:
        self.robot = robot
        self.chain = chain
        if not robot.model.existFrame("base"):
            raise ModelError(str(robot.urdf_path), "no frame 'base' (the UR's DH base)")
        base = robot.model.frames[robot.model.getFrameId("base")]
        if base.parentJoint != 0:
            raise ModelError(str(robot.urdf_path), "the frame 'base' moves with a joint")
        self.base_in_world: FloatArray = base.placement.homogeneous.copy()
        """The DH base frame in the world, homogeneous (4, 4)."""
        zero = np.zeros(6)
        self.grasp_in_flange: FloatArray = np.linalg.inv(
            self.base_in_world @ chain.flange(zero)
        ) @ self._grasp_pose(zero)
        """The grasp frame in the DH flange frame, homogeneous (4, 4)."""
        self._world_in_base = np.linalg.inv(self.base_in_world)
        self._flange_in_grasp = np.linalg.inv(self.grasp_in_flange)
        rng = np.random.default_rng(0)
        for q in rng.uniform(-math.pi, math.pi, (8, 6)):
            chained = self.base_in_world @ chain.flange(q) @ self.grasp_in_flange
            if np.abs(chained - self._grasp_pose(q)).max() > CHECK_TOLERANCE:
                raise ModelError(
                    str(robot.urdf_path),
                    f"its grasp frame does not follow the UR chain {chain} at q = {q.round(3)}",
                )

    def _grasp_pose(self, q: FloatArray) -> FloatArray:
        config = self.robot.configuration(q)
        pose = np.eye(4)
        pose[:3, :3] = config.grasp_rotation
        pose[:3, 3] = config.grasp_position
        return pose

    def solutions(self, position: npt.ArrayLike, rotation: npt.ArrayLike) -> FloatArray:
        """Every configuration in ``[-pi, pi)^6`` putting the grasp frame at ``position`` [m]
        with ``rotation`` (both in the world), shape (k, 6) with k <= 8 (0: out of reach).
        At a wrist singularity (wrist 2 at 0 or pi) wrist 1 and wrist 3 turn about the same
        axis: one of the continuum is given (wrist 3 at 0)."""
        target = np.eye(4)
        target[:3, :3] = np.asarray(rotation, dtype=np.float64)
        target[:3, 3] = np.asarray(position, dtype=np.float64)
        flange = self._world_in_base @ target @ self._flange_in_grasp
        chain = self.chain
        z6, p = flange[:3, 2], flange[:3, 3]
        found: list[FloatArray] = []
        # Joint 1: the wrist's centre (frame 5's origin, d6 back along the flange's z) lies d4
        # off the arm's plane, whose normal is z1 = (sin q1, -cos q1, 0).
        wrist = p - chain.d6 * z6
        reach = math.hypot(wrist[0], wrist[1])
        if reach < abs(chain.d4):
            return np.zeros((0, 6))
        psi = math.atan2(wrist[1], wrist[0])
        offset = math.asin(chain.d4 / reach)
        for q1 in (psi + offset, psi + math.pi - offset):
            normal = np.array([math.sin(q1), -math.cos(q1), 0.0])  # z1 in the base
            # Joint 5: z1 seen from the flange is (sin q5 cos q6, -sin q5 sin q6, cos q5).
            seen = flange[:3, :3].T @ normal
            cos5 = float(np.clip(seen[2], -1.0, 1.0))
            if abs(seen[2]) > 1.0 + 1e-9:
                continue
            for q5 in (math.acos(cos5), -math.acos(cos5)):
                sin5 = math.sin(q5)
                q6 = 0.0 if abs(sin5) < 1e-9 else math.atan2(-seen[1] / sin5, seen[0] / sin5)
                # Joints 2-4: the planar arm in frame 1, from frame 4's pose there.
                in1 = (
                    np.linalg.inv(chain.link(0, q1))
                    @ flange
                    @ np.linalg.inv(chain.link(5, q6))
                    @ np.linalg.inv(chain.link(4, q5))
                )
                q234 = math.atan2(in1[1, 0], in1[0, 0])
                x, y = in1[0, 3], in1[1, 3]  # frame 3's origin (frame 4's, d4 back along z1)
                cos3 = (x * x + y * y - chain.a2**2 - chain.a3**2) / (2.0 * chain.a2 * chain.a3)
                if abs(cos3) > 1.0 + 1e-9:
                    continue
                cos3 = float(np.clip(cos3, -1.0, 1.0))
                for q3 in (math.acos(cos3), -math.acos(cos3)):
                    q2 = math.atan2(y, x) - math.atan2(
                        chain.a3 * math.sin(q3), chain.a2 + chain.a3 * math.cos(q3)
                    )
                    q4 = q234 - q2 - q3
                    q = np.array([_wrap(v) for v in (q1, q2, q3, q4, q5, q6)])
                    reached = chain.flange(q)
                    if np.abs(reached - flange).max() <= SOLUTION_TOLERANCE and not any(
                        np.abs(q - other).max() < 1e-9 for other in found
                    ):
                        found.append(q)
        return np.array(found).reshape(-1, 6)

    def branch(self, q: npt.ArrayLike) -> tuple[bool, bool, bool]:
        """Which of the (up to eight) inverse kinematics branches a configuration ``q`` [rad]
        lies on: the shoulder's side (the wrist's centre in front of joint 1's axis along the
        arm's plane, or behind it: the two choices of joint 1), the elbow's bend (joint 3's
        sign) and the wrist's flip (the sign of joint 5's sine). Nearby poses on one branch
        are joined by a short joint motion; poses on two branches only through a
        singularity."""
        q = np.asarray(q, dtype=np.float64)
        flange = self.chain.flange(q)
        wrist = flange[:3, 3] - self.chain.d6 * flange[:3, 2]
        front = wrist[0] * math.cos(q[0]) + wrist[1] * math.sin(q[0]) > 0.0
        return front, _wrap(float(q[2])) >= 0.0, math.sin(q[4]) >= 0.0

    def same_branch(self, q: npt.ArrayLike, reference: npt.ArrayLike) -> bool:
        """Whether ``q`` and ``reference`` [rad] are on the same branch (:meth:`branch`)."""
        return self.branch(q) == self.branch(reference)

    def nearest_turns(self, solutions: FloatArray, seed: npt.ArrayLike) -> FloatArray:
        """Each solution with each joint on the turn nearest ``seed`` [rad] inside the joint
        limits (the UR's joints turn two full turns), sorted by distance from the seed; a
        solution no turn of which fits the limits is left out."""
        seed = np.asarray(seed, dtype=np.float64)
        lower, upper = self.robot.lower_limits, self.robot.upper_limits
        kept = []
        for q in solutions:
            near = nearest_turn(q, seed)
            # a turn outside the limits: the other turn of that joint, if it fits
            near = np.where(near > upper, near - 2.0 * math.pi, near)
            near = np.where(near < lower, near + 2.0 * math.pi, near)
            if np.all(near >= lower) and np.all(near <= upper):
                kept.append(near)
        kept.sort(key=lambda q: float(np.linalg.norm(q - seed)))
        return np.array(kept).reshape(-1, 6)
