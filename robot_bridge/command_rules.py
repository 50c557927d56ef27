"""The checks every robot side makes of a joint command before it moves the arm.

One rule set for the real robot's bridge (:mod:`robot_bridge.supervisor`) and the simulated
robot's node (:mod:`robot_bridge.node`): each check returns why a command may not be followed,
in words, or ``""`` when it may.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


def limits_problem(q: FloatArray, lower: FloatArray, upper: FloatArray) -> str:
    """Why joint positions ``q`` [rad] may not be commanded: a joint outside its limits
    ``[lower, upper]`` [rad] (``""``: all inside)."""
    outside = np.flatnonzero((q < lower) | (q > upper))
    if outside.size:
        j = int(outside[0])
        return f"joint {j} at {q[j]:.4f} rad is outside its limits [{lower[j]:.4f}, {upper[j]:.4f}]"
    return ""


def jump_problem(step: FloatArray, elapsed: float, max_velocity: FloatArray, margin: float) -> str:
    """Why a command ``step`` [rad] from the previous one, ``elapsed`` [s] after it, may not be
    followed: faster than ``max_velocity`` [rad/s] times ``margin`` on some joint (``""``:
    not)."""
    allowed = max_velocity * elapsed * margin
    moved = np.abs(step)
    over = np.flatnonzero(moved > allowed)
    if over.size:
        j = int(over[0])
        return (
            f"the command jumps joint {j} by {moved[j]:.4f} rad in {elapsed:.4f} s "
            f"(at most {allowed[j]:.4f} rad at {max_velocity[j]} rad/s)"
        )
    return ""
