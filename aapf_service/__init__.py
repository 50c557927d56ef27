"""aapf: Adaptive Artificial Potential Fields with end-effector orientation control for a UR5.

The field core (``kinematics``, ``fields``, ``orientation``, ``planner``) is pure computation with
no network; the offline paper experiment lives in ``aapf_service.experiments``.
"""

JOINT_NAMES: tuple[str, ...] = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
"""Joint order everywhere in the project, on the wire and in arrays."""
