"""The arm's collision model: spheres fitted to the UR5's collision meshes, and the tool.

Every link from the base to wrist 3 carries spheres fitted to its collision mesh from
example-robot-data (loaded with Pinocchio's collision library, coal): the mesh surface is
sampled densely (vertices and points on every triangle, sub-triangles at most ``sample_step``
on a side), and a minimax k-means places the spheres; each sphere's radius is the largest
distance of the surface points assigned to it plus ``sample_step / sqrt(3)``, so the whole
surface lies inside the spheres by construction (the tests check it again with coal, on the
meshes themselves). The tool is a configurable body on the
flange (:class:`ToolParams`), covered by spheres on its axis that contain its envelope exactly.

The same spheres serve the fields (repulsion), the clearance layer (velocity dampers against
obstacles and between non-adjacent links) and the status (clearances).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from aapf_service import kernels
from aapf_service.errors import ConfigError, ModelError

FloatArray = npt.NDArray[np.float64]

BASE_BODY = "base"
TOOL_BODY = "tool"
LINK_BODIES: tuple[tuple[str, str], ...] = (
    ("base_link", BASE_BODY),
    ("shoulder_link", "shoulder"),
    ("upper_arm_link", "upper_arm"),
    ("forearm_link", "forearm"),
    ("wrist_1_link", "wrist_1"),
    ("wrist_2_link", "wrist_2"),
    ("wrist_3_link", "wrist_3"),
)
"""URDF links with collision meshes, and the body name their spheres carry, base to tip."""
BODY_CHAIN: tuple[str, ...] = (*(body for _, body in LINK_BODIES), TOOL_BODY)
"""Bodies in kinematic order; neighbours are adjacent (their spheres overlap at the joint)."""


@dataclass(frozen=True)
class ToolParams:
    """The tool (gripper) on the flange, along tool0's z axis.

    Its envelope is a cylinder of ``radius`` from the flange to ``length - finger_length``,
    then the fingers: ``finger_opening`` apart, each ``finger_thickness`` thick, enveloped by a
    cylinder of radius ``max(radius, finger_opening / 2 + finger_thickness)`` up to ``length``.
    The defaults are the sim robot's gripper: a cylinder of 2.5 cm radius, 15 cm long.

    Attributes:
        length: From the flange to the tool's tip [m].
        radius: Radius of the tool's body [m].
        finger_length: Length of the fingers at the tip [m] (0: no fingers).
        finger_opening: Gap between the fingers [m].
        finger_thickness: Thickness of each finger [m].
    """

    length: float = 0.15
    radius: float = 0.025
    finger_length: float = 0.0
    finger_opening: float = 0.0
    finger_thickness: float = 0.01

    def __post_init__(self) -> None:
        for name, low, high in (
            ("length", 0.01, 0.6),
            ("radius", 0.005, 0.2),
            ("finger_length", 0.0, self.length),
            ("finger_opening", 0.0, 0.3),
            ("finger_thickness", 0.0, 0.05),
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and low <= value <= high):
                raise ConfigError(f"model.tool_{name}", value, f"a length in [{low}, {high}] m")

    @property
    def finger_radius(self) -> float:
        """Radius of the fingers' envelope [m]."""
        return max(self.radius, self.finger_opening / 2.0 + self.finger_thickness)


@dataclass(frozen=True, eq=False)
class BodySpheres:
    """Spheres rigidly attached to one body of the arm.

    Attributes:
        body: Body name (:data:`BODY_CHAIN`).
        joint: Pinocchio joint carrying the body (0: the fixed base).
        centers: Sphere centres in that joint's frame, shape (K, 3) [m].
        radii: Shape (K,) [m].
    """

    body: str
    joint: int
    centers: FloatArray
    radii: FloatArray


def triangle_samples(
    vertices: FloatArray, triangles: npt.NDArray[np.int64], step: float
) -> FloatArray:
    """The vertices plus a grid on every triangle whose sub-triangles have edges <= ``step``."""
    a, b, c = vertices[triangles[:, 0]], vertices[triangles[:, 1]], vertices[triangles[:, 2]]
    longest = np.maximum.reduce(
        [
            np.linalg.norm(b - a, axis=1),
            np.linalg.norm(c - b, axis=1),
            np.linalg.norm(a - c, axis=1),
        ]
    )
    divisions = np.maximum(1, np.ceil(longest / step)).astype(np.int64)
    samples = [vertices]
    for k in np.unique(divisions):
        rows = divisions == k
        i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1))
        keep = i + j <= k
        u = (i[keep] / k)[None, :, None]
        w = (j[keep] / k)[None, :, None]
        a_k, b_k, c_k = a[rows][:, None], b[rows][:, None], c[rows][:, None]
        samples.append((a_k + u * (b_k - a_k) + w * (c_k - a_k)).reshape(-1, 3))
    return np.vstack(samples)


def geometry_surface_points(geometry: object, step: float) -> FloatArray:
    """Points on the surface of a coal geometry (mesh or box), in the geometry's own frame."""
    if hasattr(geometry, "vertices"):
        vertices = np.array(geometry.vertices(), dtype=np.float64)
        triangles = np.array(
            [[geometry.tri_indices(i)[k] for k in range(3)] for i in range(geometry.num_tris)],  # type: ignore[attr-defined]
            dtype=np.int64,
        )
        return triangle_samples(vertices, triangles, step)
    if hasattr(geometry, "halfSide"):
        half = np.array(geometry.halfSide, dtype=np.float64)
        count = max(2, math.ceil(2.0 * float(half.max()) / step) + 1)
        axis = np.linspace(-1.0, 1.0, count)
        grid = np.array(np.meshgrid(axis, axis, axis)).reshape(3, -1).T
        return np.asarray(grid[np.any(np.abs(grid) == 1.0, axis=1)] * half, dtype=np.float64)
    raise ModelError(type(geometry).__name__, "unsupported collision geometry (mesh or box)")


def minimax_kmeans(
    points: FloatArray, centers: FloatArray, iterations: int
) -> tuple[FloatArray, FloatArray]:
    """Lloyd iterations with the bounding-box centre as the cluster centre; radii cover all.
    The nearest centres come from :func:`aapf_service.kernels.nearest_centers` (compiled);
    :func:`minimax_kmeans_reference` is its NumPy twin."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    for _ in range(iterations):
        owner, _ = kernels.nearest_centers(points, np.ascontiguousarray(centers))
        centers = _bounding_box_centers(points, owner, centers)
    owner, distance = kernels.nearest_centers(points, np.ascontiguousarray(centers))
    return _covering_radii(centers, owner, distance)


def minimax_kmeans_reference(
    points: FloatArray, centers: FloatArray, iterations: int
) -> tuple[FloatArray, FloatArray]:
    """:func:`minimax_kmeans` in NumPy (the reference the tests compare with)."""
    for _ in range(iterations):
        # the nearest centre by squared distance (the same order as the distance, cheaper)
        offsets = points[:, None] - centers[None]
        owner = np.argmin(np.einsum("ijk,ijk->ij", offsets, offsets), axis=1)
        centers = _bounding_box_centers(points, owner, centers)
    distances = np.linalg.norm(points[:, None] - centers[None], axis=2)
    owner = np.argmin(distances, axis=1)
    return _covering_radii(centers, owner, distances[np.arange(len(points)), owner])


def _bounding_box_centers(
    points: FloatArray, owner: npt.NDArray[np.int64], centers: FloatArray
) -> FloatArray:
    """Each centre moved to the middle of its members' bounding box (one with none stays)."""
    order = np.argsort(owner, kind="stable")
    owners, starts = np.unique(owner[order], return_index=True)
    ordered = points[order]
    updated = centers.copy()
    updated[owners] = (
        np.minimum.reduceat(ordered, starts, axis=0) + np.maximum.reduceat(ordered, starts, axis=0)
    ) / 2.0
    return updated


def _covering_radii(
    centers: FloatArray, owner: npt.NDArray[np.int64], distance: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """The centres that own a point, each with the radius that covers its points."""
    order = np.argsort(owner, kind="stable")
    owners, starts = np.unique(owner[order], return_index=True)
    radii = np.zeros(len(centers))
    radii[owners] = np.maximum.reduceat(distance[order], starts)
    used = radii > 0.0
    return centers[used], radii[used]


def fit_spheres(
    points: FloatArray, count: int, seed: int = 0, iterations: int = 15, subsample: int = 3000
) -> tuple[FloatArray, FloatArray]:
    """At most ``count`` spheres containing every one of ``points`` (K, 3).

    Two starts, spheres in slabs along the principal axis (long links) and farthest-point
    sampling (compact ones), each refined by minimax k-means on a seeded subsample; the radii
    are then computed on all points, so containment is exact for the given points. The start
    whose largest sphere is smaller wins (the largest sphere is where the model adds the most
    air around the link), then the smaller total volume. Deterministic.
    """
    if count < 1 or len(points) == 0:
        raise ModelError("fit_spheres", f"need points and count >= 1 (got {len(points)}, {count})")
    rng = np.random.default_rng(seed)
    sample = points[rng.choice(len(points), min(subsample, len(points)), replace=False)]
    centroid = sample.mean(axis=0)
    axis = np.linalg.svd(sample - centroid, full_matrices=False)[2][0]
    along = (sample - centroid) @ axis
    edges = np.linspace(along.min(), along.max(), count + 1)
    slab = np.clip(np.searchsorted(edges, along, side="right") - 1, 0, count - 1)
    slabs = np.array(
        [
            (sample[slab == k].min(axis=0) + sample[slab == k].max(axis=0)) / 2.0
            if np.any(slab == k)
            else centroid + axis * (edges[k] + edges[k + 1]) / 2.0
            for k in range(count)
        ]
    )
    farthest = [centroid]
    distance = np.linalg.norm(sample - centroid, axis=1)
    for _ in range(count - 1):
        farthest.append(sample[int(np.argmax(distance))])
        distance = np.minimum(distance, np.linalg.norm(sample - farthest[-1], axis=1))
    best: tuple[FloatArray, FloatArray] | None = None
    for start in (slabs, np.array(farthest)):
        centers, _ = minimax_kmeans(sample, start, iterations)
        centers, radii = minimax_kmeans(points, centers, 0)
        key = (round(float(radii.max()), 4), float(np.sum(radii**3)))
        if best is None or key < (round(float(best[1].max()), 4), float(np.sum(best[1] ** 3))):
            best = (centers, radii)
    assert best is not None
    return best


def tool_spheres(tool: ToolParams) -> tuple[FloatArray, FloatArray]:
    """Spheres on tool0's z axis containing the tool's envelope, in tool0's frame.

    Per cylindrical part of radius ``R`` from ``z0`` to ``z1``: centres ``h`` apart with
    ``h <= R``, both ends included, radius ``sqrt(R^2 + (h/2)^2)``: every point of the
    cylinder lies within that of its nearest centre. The last centre is at the tip.
    """
    parts = []
    body_end = tool.length - tool.finger_length
    if body_end > 1e-9:
        parts.append((0.0, body_end, tool.radius))
    if tool.finger_length > 1e-9:
        parts.append((body_end, tool.length, tool.finger_radius))
    centers: list[FloatArray] = []
    radii: list[float] = []
    for z0, z1, radius in parts:
        count = max(1, math.ceil((z1 - z0) / radius - 1e-9))
        spacing = (z1 - z0) / count
        covering = math.sqrt(radius**2 + (spacing / 2.0) ** 2)
        for k in range(count + 1):
            z = z0 + k * spacing
            if centers and abs(centers[-1][2] - z) < 1e-9:
                radii[-1] = max(radii[-1], covering)
                continue
            centers.append(np.array([0.0, 0.0, z]))
            radii.append(covering)
    return np.array(centers), np.array(radii)


def load_collision_geometry(
    model: pin.Model, urdf_path: Path, package_dir: Path
) -> pin.GeometryModel:
    """The URDF's collision geometry (coal meshes), for ``model``."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pinocchio warns about the package dir argument style
        return pin.buildGeomFromUrdf(
            model, str(urdf_path), pin.GeometryType.COLLISION, [str(package_dir)]
        )


def fit_link_spheres(
    model: pin.Model, geometry: pin.GeometryModel, sphere_spacing: float, sample_step: float
) -> tuple[BodySpheres, ...]:
    """Spheres fitted to every link's collision geometry, in :data:`LINK_BODIES` order.

    A geometry belongs to the body of its frame's link; one on a frame of no listed link (the
    UR5's ``ee_link`` box) belongs to the body moved by the same joint.
    """
    joints: dict[str, int] = {}
    for link, body in LINK_BODIES:
        if not model.existFrame(link):
            raise ModelError(link, "link not in the URDF")
        joints[body] = int(model.frames[model.getFrameId(link)].parentJoint)
    body_of_joint = {joint: body for body, joint in joints.items()}
    link_body = dict(LINK_BODIES)
    pieces: dict[str, list[FloatArray]] = {body: [] for _, body in LINK_BODIES}
    for item in geometry.geometryObjects:
        frame_name = model.frames[item.parentFrame].name
        body = link_body.get(frame_name, body_of_joint.get(int(item.parentJoint), ""))
        if not body:
            raise ModelError(item.name, "collision geometry on no known body")
        local = geometry_surface_points(item.geometry, sample_step)
        # A geometry's placement is relative to its parent joint.
        pieces[body].append(local @ item.placement.rotation.T + item.placement.translation)
    bodies = []
    for _, body in LINK_BODIES:
        if not pieces[body]:
            raise ModelError(body, "no collision geometry")
        points = np.vstack(pieces[body])
        extent = float(np.max(points.max(axis=0) - points.min(axis=0)))
        count = max(2, math.ceil(extent / sphere_spacing))
        centers, radii = fit_spheres(points, count)
        # Every point of a triangle whose edges are at most h long lies within h / sqrt(3) of
        # one of its corners: padding by that makes the whole surface, not only the samples,
        # lie inside the spheres.
        radii = radii + sample_step / math.sqrt(3.0)
        bodies.append(BodySpheres(body, joints[body], centers, radii))
    return tuple(bodies)


def chain_distance(body_a: str, body_b: str) -> int:
    """How many joints apart two bodies are in the chain (the tool is wrist 3's neighbour)."""
    return abs(BODY_CHAIN.index(body_a) - BODY_CHAIN.index(body_b))


SELF_COLLISION_CHAIN_DISTANCE = 4
"""Bodies at least this far apart in the chain are checked against each other.

Bodies one apart share a joint and overlap there. Bodies two apart sit so close across the
body between them (the forearm and wrist 2 meshes are 1.4 cm apart at home) that their spheres,
which add up to a few centimetres of air around the meshes, touch in ordinary poses. Checking
bodies three apart stalled a free-space tool-down goal on forearm/wrist 3 while their meshes
were well apart. So bodies two and three apart are not checked: ``docs/safety.md`` says what
that leaves out."""
