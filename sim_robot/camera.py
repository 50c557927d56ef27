"""A simulated depth camera: PyBullet renders the scene's bodies and the arm.

The camera runs in a process of its own (``aapf-sim-camera``, :mod:`sim_robot.camera_node`)
with its own PyBullet world holding the same robot and scene as the sim robot: a render takes
tens of milliseconds (TinyRenderer, on the CPU) and PyBullet's calls keep the interpreter lock,
so in the sim robot's process it would hold up the robot's loop. Before each frame the arm is
put at the newest joint state the robot published, and the frame is stamped with that state's
stamp (the robot's clock), so a perception process finds the arm where the image shows it.

The depth is OpenGL's depth buffer turned into metres along the optical axis, with optional
noise growing with the square of the depth (as structured-light and stereo sensors' does) and
optional dropouts; pixels that see nothing within ``far`` have no return (NaN).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pybullet

from aapf_service.errors import ConfigError
from aapf_service.orientation import quaternion_from_rotation
from aapf_service.protocol import DepthImage, SensorPose
from aapf_service.scene import OVERVIEW_CAMERA

FloatArray = npt.NDArray[np.float64]
Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class CameraParams:
    """One simulated depth camera.

    Attributes:
        name: The camera's name (``{ns}/camera/{name}/depth``).
        position: Its optical centre in the world [m].
        target: The point it looks at [m] (the image's up is the world's +z, as far as can be).
        width: Image width [px].
        height: Image height [px].
        vertical_fov: Vertical field of view [rad] (0.785: 45 deg; at 640 x 480 about 58 deg
            horizontally, like common RGB-D cameras' depth).
        rate: Frames per second [Hz].
        near: Nearest depth rendered [m].
        far: Farthest depth with a return [m].
        noise: Standard deviation of the depth noise at 1 m [m]; it grows with depth squared.
        dropout: Fraction of pixels with no return, at random.
        seed: Of the noise and the dropouts.
    """

    name: str = "front"
    position: Vec3 = OVERVIEW_CAMERA.position
    target: Vec3 = OVERVIEW_CAMERA.target
    width: int = 640
    height: int = 480
    vertical_fov: float = 0.785
    rate: float = 15.0
    near: float = 0.2
    far: float = 4.0
    noise: float = 0.0
    dropout: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not (16 <= self.width <= 2048 and 16 <= self.height <= 2048):
            raise ConfigError("camera.size", (self.width, self.height), "16 to 2048 px a side")
        if not 0.1 <= self.vertical_fov <= 2.5:
            raise ConfigError("camera.vertical_fov", self.vertical_fov, "in [0.1, 2.5] rad")
        if not (math.isfinite(self.rate) and 0.5 <= self.rate <= 60.0):
            raise ConfigError("camera.rate", self.rate, "in [0.5, 60] Hz")
        if not 0.01 <= self.near < self.far <= 20.0:
            raise ConfigError(
                "camera.near/far", (self.near, self.far), "0.01 <= near < far <= 20 m"
            )
        if not 0.0 <= self.noise <= 0.1:
            raise ConfigError("camera.noise", self.noise, "in [0, 0.1] m at 1 m")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError("camera.dropout", self.dropout, "a fraction in [0, 1)")
        axis = np.subtract(self.target, self.position)
        norm = float(np.linalg.norm(axis))
        if norm < 1e-6:
            raise ConfigError("camera.target", self.target, "a point away from the camera")
        if np.linalg.norm(np.cross(axis / norm, (0.0, 0.0, 1.0))) < 1e-3:
            raise ConfigError("camera.target", self.target, "not straight above or below it")

    @property
    def fy(self) -> float:
        """Focal length [px] (square pixels: ``fx == fy``)."""
        return self.height / 2.0 / math.tan(self.vertical_fov / 2.0)

    def optical_frame(self) -> tuple[FloatArray, FloatArray]:
        """Rotation (3, 3) of the optical frame (x right, y down, z forward) in the world, and
        its origin [m]."""
        z = np.subtract(self.target, self.position).astype(np.float64)
        z /= np.linalg.norm(z)
        x = np.cross(z, (0.0, 0.0, 1.0))
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        return np.column_stack((x, y, z)), np.array(self.position, dtype=np.float64)

    def pose(self) -> SensorPose:
        rotation, origin = self.optical_frame()
        qx, qy, qz, qw = (float(v) for v in quaternion_from_rotation(rotation))
        x, y, z = (float(v) for v in origin)
        return SensorPose((x, y, z), (qx, qy, qz, qw))


class DepthCamera:
    """Renders depth images of one PyBullet world from a fixed pose."""

    def __init__(self, client: int, params: CameraParams) -> None:
        self.params = params
        self._client = client
        rotation, origin = params.optical_frame()
        up = -rotation[:, 1]
        self._view = pybullet.computeViewMatrix(
            list(origin), list(origin + rotation[:, 2]), list(up), physicsClientId=client
        )
        self._projection = pybullet.computeProjectionMatrixFOV(
            math.degrees(params.vertical_fov),
            params.width / params.height,
            params.near,
            params.far,
            physicsClientId=client,
        )
        self._pose = params.pose()
        self._rng = np.random.default_rng(params.seed)

    def render(self) -> npt.NDArray[np.float32]:
        """Depth along the optical axis [m], shape (height, width); NaN where no return."""
        p = self.params
        _, _, _, buffer, _ = pybullet.getCameraImage(
            p.width,
            p.height,
            self._view,
            self._projection,
            renderer=pybullet.ER_TINY_RENDERER,
            flags=pybullet.ER_NO_SEGMENTATION_MASK,
            physicsClientId=self._client,
        )
        d = np.asarray(buffer, dtype=np.float64).reshape(p.height, p.width)
        # OpenGL's non-linear depth buffer back to eye depth
        depth = p.far * p.near / (p.far - (p.far - p.near) * d)
        depth[d >= 1.0 - 1e-7] = np.nan  # the far plane: nothing there
        if p.noise > 0.0:
            depth += self._rng.normal(size=depth.shape) * p.noise * depth**2
        if p.dropout > 0.0:
            depth[self._rng.random(depth.shape) < p.dropout] = np.nan
        return depth.astype(np.float32)

    def image(self, stamp: float, seq: int) -> DepthImage:
        """A frame stamped ``stamp`` [s] (the joint state the arm was rendered at)."""
        p = self.params
        return DepthImage(
            stamp=stamp,
            seq=seq,
            fx=p.fy,
            fy=p.fy,
            cx=(p.width - 1) / 2.0,
            cy=(p.height - 1) / 2.0,
            pose=self._pose,
            depth=self.render(),
        )
