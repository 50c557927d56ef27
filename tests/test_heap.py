"""The start-up heap frozen out of the collector's scans (aapf_service/heap.py): a full
collection after it scans only what was made since, so it takes a fraction of one before it."""

from __future__ import annotations

import gc
import subprocess
import sys
import textwrap


def test_a_full_collection_after_the_freeze_scans_only_what_came_after_it():
    """In a fresh interpreter with the planner's start-up heap (the model and its collision
    layout loaded): the freeze takes every object alive, a full collection then finds none of
    them to scan, and garbage made afterwards is still collected."""
    script = textwrap.dedent(
        """
        import gc, json, time
        from aapf_service.heap import freeze_startup_heap
        from aapf_service.kinematics import ModelParams, RobotModel
        robot = RobotModel(ModelParams(layout="collision"))
        before = len(gc.get_objects())
        frozen = freeze_startup_heap()
        after = len(gc.get_objects())
        class Node:
            pass
        gc.disable()  # so that the count below is the collection's, not an automatic one's
        for _ in range(1000):  # cycles made after the freeze
            a, b = Node(), Node()
            a.other, b.other = b, a
        collected = gc.collect()
        print(json.dumps({"before": before, "frozen": frozen, "after": after,
                          "collected": collected, "frozen_later": gc.get_freeze_count()}))
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=True
    )
    import json

    numbers = json.loads(out.stdout.strip().splitlines()[-1])
    assert numbers["before"] > 50_000, numbers  # the heap a real process starts with
    assert numbers["frozen"] >= 0.9 * numbers["before"], numbers
    assert numbers["after"] < 0.01 * numbers["before"], numbers  # left for the collector
    assert numbers["collected"] >= 1998, numbers  # the later cycles (the last pair lives on)
    assert numbers["frozen_later"] == numbers["frozen"]


def test_this_process_collector_is_left_as_it_was():
    """The tests themselves never call the freeze in the pytest process (it would keep their
    garbage): the collector here is on and nothing is frozen by the product's imports."""
    import aapf_service.heap  # noqa: F401

    assert gc.isenabled()
    assert gc.get_freeze_count() == 0
