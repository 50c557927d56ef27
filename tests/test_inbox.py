"""Inputs on their way to the tick: newest per source, decoded off the tick's thread."""

from __future__ import annotations

import threading
import time

import pytest

from aapf_service.inbox import DecodedSet, LatestSample, ObstacleInbox, RejectedSet
from aapf_service.protocol import Keys, ObstacleSet, Sphere, encode_obstacles

KEYS = Keys("ur5")


def message(n: int, x: float = 0.5) -> bytes:
    spheres = tuple(Sphere(f"s{k}", (x, 0.01 * k, 0.3), 0.02, 0.05) for k in range(n))
    return encode_obstacles(ObstacleSet(0.0, 1.0, spheres))


def wait_for(inbox: ObstacleInbox, count: int, timeout: float = 10.0) -> list:
    deadline = time.monotonic() + timeout
    while inbox.decoded < count and time.monotonic() < deadline:
        time.sleep(0.005)
    return inbox.take()


@pytest.fixture()
def inbox():
    box = ObstacleInbox(KEYS.source_of, 1e-4)
    yield box
    box.close()


def test_only_the_newest_set_of_each_source_reaches_the_tick(inbox):
    """Three sets of one source in a burst and one of another: the tick sees each source at
    most once per take, and the camera's newest set last."""
    for x in (0.1, 0.2, 0.3):
        inbox.put(f"{KEYS.obstacles_prefix}camera", message(4, x))
    inbox.put(f"{KEYS.obstacles_prefix}lidar", message(2))
    seen: list = []
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        taken = inbox.take()
        assert len({e.source for e in taken}) == len(taken)  # one per source per take
        seen += taken
        cameras = [e for e in seen if e.source == "camera"]
        if cameras and cameras[-1].arrays.centers[0, 0] == pytest.approx(0.3):
            break
        time.sleep(0.005)
    cameras = [e for e in seen if e.source == "camera"]
    assert isinstance(cameras[-1], DecodedSet) and cameras[-1].arrays.ids[0] == "camera/s0"
    assert cameras[-1].arrays.centers[0, 0] == pytest.approx(0.3)
    assert len(cameras) + inbox.superseded == 3
    assert any(e.source == "lidar" for e in seen + wait_for(inbox, inbox.decoded))


def test_a_malformed_message_is_rejected_with_its_source(inbox):
    inbox.put(f"{KEYS.obstacles_prefix}camera", b"\x93not msgpack")
    (entry,) = wait_for(inbox, 1)
    assert isinstance(entry, RejectedSet) and entry.source == "camera"
    inbox.put(f"{KEYS.obstacles_prefix}camera/extra", message(1))
    (entry,) = wait_for(inbox, 2)
    assert isinstance(entry, RejectedSet) and "source" in str(entry.error)


def test_a_thousand_messages_of_one_source_cost_the_tick_one_set(inbox):
    for k in range(1000):
        inbox.put(f"{KEYS.obstacles_prefix}camera", message(8, 0.1 + k * 1e-4))
    time.sleep(0.5)
    entries = inbox.take()
    entries += wait_for(inbox, inbox.decoded)
    assert 1 <= len(entries) <= 2
    assert inbox.superseded > 900


def test_latest_sample_wakes_a_waiting_loop_and_keeps_only_the_newest():
    box = LatestSample()
    assert not box.wait(0.01) and box.take() is None
    woke = []
    thread = threading.Thread(target=lambda: woke.append(box.wait(5.0)))
    thread.start()
    box.put("a", b"1")
    box.put("a", b"2")
    thread.join(5.0)
    assert woke == [True]
    assert box.take() == ("a", b"2") and box.superseded == 1
    assert not box.wait(0.0)


def test_a_fixed_scene_published_again_is_not_decoded_again(inbox):
    key = f"{KEYS.obstacles_prefix}camera"
    inbox.put(key, message(64))
    (first,) = wait_for(inbox, 1)
    again = encode_obstacles(
        ObstacleSet(
            5.0, 2.5, tuple(Sphere(f"s{k}", (0.5, 0.01 * k, 0.3), 0.02, 0.05) for k in range(64))
        )
    )
    inbox.put(key, again)
    (second,) = wait_for(inbox, 2)
    assert second.arrays is first.arrays and second.ttl == 2.5
    inbox.put(key, message(64, x=0.6))
    (third,) = wait_for(inbox, 3)
    assert third.arrays is not first.arrays and third.arrays.centers[0, 0] == pytest.approx(0.6)
