"""The mesh judge's pruned distances are the distances of every pair."""

from __future__ import annotations

import numpy as np
import pytest

from aapf_service.experiments.meshes import MeshJudge
from aapf_service.scene import load_scene

GJK_TOLERANCE = 1e-5
"""Coal's distance of one pair differs by about a micrometre between a lone and a batch query
(GJK's warm start) [m]; contact is judged at millimetres."""


@pytest.mark.parametrize("scene", ["shelf_slot", "side_window"])
def test_pruned_distances_equal_those_of_every_pair_apart_and_in_contact(scene):
    """Seeded configurations over the joint ranges: the closest scene and self approaches,
    found measuring only the pairs whose bounding spheres can beat the best so far, are those
    found measuring every pair, whether the arm is clear, touching the scene or itself."""
    judge = MeshJudge(load_scene(scene).bodies)
    rng = np.random.default_rng(7)
    # Over the whole joint ranges (the arm folds onto itself) and around an arm reaching out
    # in front of the base (into the scene's bodies).
    reaching = np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0])
    configurations = np.vstack(
        [rng.uniform(-np.pi, np.pi, size=(80, 6)), reaching + rng.normal(0.0, 0.6, size=(80, 6))]
    )
    clear = {"scene": 0, "scene_contact": 0, "self": 0, "self_contact": 0}
    for q in configurations:
        pruned, every = judge.distances(q), judge.distances_of_every_pair(q)
        assert pruned.scene == pytest.approx(every.scene, abs=GJK_TOLERANCE)
        assert pruned.self == pytest.approx(every.self, abs=GJK_TOLERANCE)
        for a, b in ((pruned.scene, every.scene), (pruned.self, every.self)):
            assert abs(b) < GJK_TOLERANCE or (a < 0.0) == (b < 0.0)
        clear["scene_contact" if every.scene < 0.0 else "scene"] += 1
        clear["self_contact" if every.self < 0.0 else "self"] += 1
    assert min(clear.values()) >= 5, clear  # every branch was reached
