"""The view's side panel: the status in words and numbers, and the goal controls.

The status is the planner's ``{ns}/status`` and the robot side's ``{ns}/robot_status`` as they
arrive, rounded with units. The goal controls are the only way the view acts, and only through
the documented ``{ns}/goal`` topic: a gizmo the user drags in the browser, a button that sends
its pose as a goal, one that cancels, and a list of the shipped scenes' named goals.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from typing import Any

import numpy as np
import viser

from aapf_service.orientation import rotation_from_quaternion
from aapf_service.protocol import GoalRequest
from aapf_service.view.feed import CellSnapshot
from aapf_service.view.scene3d import wxyz

NO_SCENE = "(pick a scene's goal)"


def _number(value: Any, scale: float, unit: str, digits: int) -> str:
    if value is None:
        return "-"
    value = float(value)
    if math.isnan(value):
        return "-"
    if math.isinf(value):
        return "none"
    return f"{value * scale:.{digits}f} {unit}"


def status_markdown(snapshot: CellSnapshot) -> str:
    """The panel's text for ``snapshot``."""
    s = snapshot.status
    lines = []
    if s is None:
        lines.append("**planner**: no status yet")
    else:
        lines += [
            f"**planner**: `{s['state']}`"
            + (f" (goal `{s['goal_id']}`)" if s.get("goal_id") else ""),
            f"position error {_number(s.get('position_error'), 1e3, 'mm', 2)}, "
            f"orientation error {_number(s.get('orientation_error'), 1.0, 'rad', 3)}",
            f"forces: attractive {_number(s.get('attractive_force'), 1.0, 'N', 2)}, "
            f"repulsive {_number(s.get('repulsive_force'), 1.0, 'N', 2)}",
            f"clearance {_number(s.get('min_clearance'), 1e2, 'cm', 1)}"
            + (f" ({s['closest_pair']})" if s.get("closest_pair") else "")
            + f", arm to itself {_number(s.get('self_clearance'), 1e2, 'cm', 1)}",
            f"tick p50 {_number(s.get('compute_p50'), 1e3, 'ms', 2)}, "
            f"p99 {_number(s.get('compute_p99'), 1e3, 'ms', 2)}; overruns {s.get('overruns', 0)}",
            f"obstacles {s.get('obstacles', 0)} ({s.get('near_obstacles', 0)} near); "
            f"shield stops {s.get('shield_interventions', 0)}; rejected {s.get('rejected', 0)}",
        ]
        if s.get("escape"):
            lines.append(f"escape: {s['escape']}")
        if s.get("message"):
            lines.append(f"*{s['message']}*")
    robot = snapshot.robot_status
    if robot is not None:
        lines.append(
            f"**robot side**: `{robot.state}` ({robot.robot_mode or '-'}, "
            f"{robot.safety_mode or '-'})" + (f": {robot.reason}" if robot.reason else "")
        )
    if snapshot.rejected:
        lines.append(f"view ignored {snapshot.rejected} messages; last: {snapshot.last_rejection}")
    return "  \n".join(lines)


class ViewPanel:
    """The status text and the goal controls.

    Args:
        server: The view's viser server.
        send: Publishes a goal request on ``{ns}/goal``.
        cancel: Publishes a cancel of the active goal.
        scene_goals: Named goals the user can pick (the shipped scenes').
    """

    def __init__(
        self,
        server: viser.ViserServer,
        send: Callable[[GoalRequest], None],
        cancel: Callable[[], None],
        scene_goals: dict[str, GoalRequest],
    ) -> None:
        self._send, self._cancel = send, cancel
        self._scene_goals = scene_goals
        self._lock = threading.Lock()
        self._sent = 0
        gui = server.gui
        self.state = gui.add_text("State", initial_value="no status yet", disabled=True)
        self.status = gui.add_markdown("")
        with gui.add_folder("Goal"):
            self.scene_goal = gui.add_dropdown(
                "Scene goal", (NO_SCENE, *scene_goals), initial_value=NO_SCENE
            )
            self.send_button = gui.add_button("Send the gizmo's pose")
            self.cancel_button = gui.add_button("Cancel")
            self.show_spheres = gui.add_checkbox("Control spheres", initial_value=True)
        self.gizmo = server.scene.add_transform_controls("/goal_gizmo", scale=0.15, visible=False)

        @self.send_button.on_click
        def _(_: object) -> None:
            self.send_gizmo_pose()

        @self.cancel_button.on_click
        def _(_: object) -> None:
            self.cancel_goal()

        @self.scene_goal.on_update
        def _(_: object) -> None:
            if self.pick_scene_goal(self.scene_goal.value) is not None:
                # a list of commands, not a setting: picking the same scene again sends again
                self.scene_goal.value = NO_SCENE  # type: ignore[misc]

        self._placed = False
        self._shown: tuple[object, object, object] | None = None

    def update(
        self, snapshot: CellSnapshot, grasp_pose: tuple[np.ndarray, np.ndarray] | None
    ) -> None:
        """Show ``snapshot`` (sent to the browser only when it changed); the gizmo starts at
        the goal, or else the grasp frame, once one is known."""
        if not self._placed:
            if snapshot.goal is not None:
                self._place(snapshot.goal)
            elif grasp_pose is not None:
                position, rotation = grasp_pose
                self.gizmo.position = np.array(position, dtype=np.float64)
                self.gizmo.wxyz = wxyz(rotation)
                self.gizmo.visible = True
                self._placed = True
        shown = (snapshot.status, snapshot.robot_status, snapshot.rejected)
        last = self._shown
        if last is not None and shown[0] is last[0] and shown[1] is last[1] and shown[2] == last[2]:
            return
        self._shown = shown
        state = str(snapshot.status["state"]) if snapshot.status else "no status yet"
        if self.state.value != state:
            # viser's setter is on a base class its stubs do not show
            self.state.value = state  # type: ignore[misc]
        self.status.content = status_markdown(snapshot)

    def _place(self, goal: GoalRequest) -> None:
        self.gizmo.position = goal.position
        if goal.quaternion is not None:
            self.gizmo.wxyz = wxyz(rotation_from_quaternion(goal.quaternion))
        self.gizmo.visible = True
        self._placed = True

    def send_gizmo_pose(self) -> GoalRequest:
        """Send the gizmo's pose (the grasp point and the tool's orientation) as a goal."""
        w, x, y, z = (float(v) for v in self.gizmo.wxyz)
        with self._lock:
            self._sent += 1
            goal_id = f"view-{self._sent}"
        goal = GoalRequest(
            goal_id,
            tuple(float(v) for v in self.gizmo.position),  # type: ignore[arg-type]
            quaternion=(x, y, z, w),
        )
        self._send(goal)
        return goal

    def cancel_goal(self) -> None:
        """Cancel the active goal (what the Cancel button does)."""
        self._cancel()

    def pick_scene_goal(self, name: str) -> GoalRequest | None:
        """Move the gizmo to a scene's named goal and send it."""
        goal = self._scene_goals.get(name)
        if goal is None:
            return None
        self._place(goal)
        self._send(goal)
        return goal
