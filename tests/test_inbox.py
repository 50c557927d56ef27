"""Inputs on their way to the tick: newest per source, decoded off the tick's thread."""

from __future__ import annotations

import threading
import time

import msgpack
import numpy as np
import pytest

from aapf_service.inbox import DecodedSet, LatestSample, ObstacleInbox, RejectedSet
from aapf_service.perception import _pack_fast, pack_body, pack_set
from aapf_service.protocol import (
    Keys,
    ObstacleSet,
    ProtocolError,
    Sphere,
    SphereColumns,
    encode_obstacle_columns,
    encode_obstacles,
    obstacles_from_body,
)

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


def _random_body(rng: np.random.Generator, count: int) -> dict:
    """An unpacked obstacle message of ``count`` spheres, each with or without the optional
    fields, numbers as ints or floats."""
    spheres = []
    for k in range(count):
        sphere: dict = {
            "id": f"s{k}",
            "center": [float(v) for v in rng.uniform(-1, 1, 3)],
            "radius": float(rng.uniform(0, 0.1)) if k % 7 else 0,
            "influence": float(rng.uniform(0.01, 0.3)),
        }
        if k % 3 == 0:
            sphere["gain"] = float(rng.uniform(0, 2)) if k % 2 else 1
        if k % 4 == 0:
            sphere["adaptive"] = bool(k % 8)
        if k % 5 == 0:
            sphere["velocity"] = [float(v) for v in rng.uniform(-0.5, 0.5, 3)]
        spheres.append(sphere)
    return {"v": 1, "stamp": 1.5, "ttl": 0.5, "spheres": spheres}


def _arrays_equal(a, b) -> bool:
    return a.ids == b.ids and all(
        np.array_equal(getattr(a, name), getattr(b, name))
        for name in ("centers", "radii", "influences", "gains", "adaptive", "velocities")
    )


KEY = "ur5/obstacles/cam"


@pytest.mark.parametrize("seed", range(6))
def test_packing_a_message_directly_gives_what_decoding_then_packing_gives(seed):
    """``pack_body`` (no object per sphere) against ``obstacles_from_body`` + ``pack_set``, on
    seeded messages of 0 to 512 spheres with every optional field present or absent."""
    rng = np.random.default_rng(seed)
    count = [0, 1, 17, 200, 511, 512][seed]
    body = _random_body(rng, count)
    arrays, ttl = pack_body(KEY, "cam", body, 0.7)
    reference = pack_set("cam", obstacles_from_body(KEY, body), 0.7)
    assert ttl == 0.5 and len(arrays) == count
    assert _arrays_equal(arrays, reference)
    assert _pack_fast("cam", body["spheres"], 0.7) is not None  # the fast path took it


BROKEN = [
    ("a sphere not a map", lambda s: s.__setitem__(3, [1, 2, 3])),
    ("id missing", lambda s: s[3].pop("id")),
    ("id not a string", lambda s: s[3].__setitem__("id", 7)),
    ("id empty", lambda s: s[3].__setitem__("id", "")),
    ("id too long", lambda s: s[3].__setitem__("id", "x" * 200)),
    ("duplicate id", lambda s: s[3].__setitem__("id", "s1")),
    ("centre of two numbers", lambda s: s[3].__setitem__("center", [0.1, 0.2])),
    ("centre with a string", lambda s: s[3].__setitem__("center", [0.1, "0.2", 0.3])),
    ("centre with a bool", lambda s: s[3].__setitem__("center", [0.1, True, 0.3])),
    ("centre not a list", lambda s: s[3].__setitem__("center", 0.3)),
    ("centre NaN", lambda s: s[3].__setitem__("center", [0.1, float("nan"), 0.3])),
    ("radius negative", lambda s: s[3].__setitem__("radius", -0.01)),
    ("radius a bool", lambda s: s[3].__setitem__("radius", True)),
    ("radius a string", lambda s: s[3].__setitem__("radius", "0.1")),
    ("radius infinite", lambda s: s[3].__setitem__("radius", float("inf"))),
    ("influence zero", lambda s: s[3].__setitem__("influence", 0.0)),
    ("influence missing", lambda s: s[3].pop("influence")),
    ("gain negative", lambda s: s[3].__setitem__("gain", -1.0)),
    ("gain null", lambda s: s[3].__setitem__("gain", None)),
    ("adaptive a number", lambda s: s[3].__setitem__("adaptive", 1)),
    ("velocity of four", lambda s: s[3].__setitem__("velocity", [0.0, 0.0, 0.0, 0.0])),
    ("velocity NaN", lambda s: s[3].__setitem__("velocity", [0.0, float("nan"), 0.0])),
    ("too many spheres", lambda s: s.extend(dict(s[0], id=f"x{k}") for k in range(600))),
]


@pytest.mark.parametrize("what, breaks", BROKEN, ids=[what for what, _ in BROKEN])
def test_a_malformed_message_packed_directly_is_refused_with_the_decoders_reason(what, breaks):
    """Every way a sphere can be wrong: refused by the direct packing with the error the
    field-by-field decoder gives (the fast path declines, the decoder says why)."""
    body = _random_body(np.random.default_rng(1), 20)
    breaks(body["spheres"])
    with pytest.raises(ProtocolError) as expected:
        obstacles_from_body(KEY, body)
    assert _pack_fast("cam", body["spheres"], 0.7) is None
    with pytest.raises(ProtocolError) as raised:
        pack_body(KEY, "cam", body, 0.7)
    assert str(raised.value) == str(expected.value), what


def test_what_only_the_direct_packing_declines_is_packed_the_decoders_way():
    """A centre given as a tuple (no msgpack decoder makes one, the decoder takes it): packed
    all the same, through the decoder."""
    body = _random_body(np.random.default_rng(2), 5)
    body["spheres"][2]["center"] = (0.1, 0.2, 0.3)
    assert _pack_fast("cam", body["spheres"], 0.7) is None
    arrays, _ = pack_body(KEY, "cam", body, 0.7)
    assert _arrays_equal(arrays, pack_set("cam", obstacles_from_body(KEY, body), 0.7))


def _uniform_gains(body: dict, gain: float | None) -> dict:
    """``body`` with every sphere given ``gain`` (or none): the compact layout's rule."""
    for sphere in body["spheres"]:
        sphere.pop("gain", None)
        if gain is not None:
            sphere["gain"] = gain
    return body


@pytest.mark.parametrize("seed", range(6))
def test_the_compact_layout_packs_to_what_the_list_of_maps_packs_to(seed):
    """The same seeded spheres (0 to 512, optional fields present or absent) sent as columns
    and as maps: the same arrays, bit for bit, and the same ttl."""
    rng = np.random.default_rng(seed)
    count = [0, 1, 17, 200, 511, 512][seed]
    body = _uniform_gains(_random_body(rng, count), None if seed % 2 else 0.3)
    message = obstacles_from_body(KEY, body)
    compact = msgpack.unpackb(encode_obstacles(message, layout="columns"))
    assert "sphere_columns" in compact and "spheres" not in compact
    arrays, ttl = pack_body(KEY, "cam", compact, 0.7)
    assert ttl == 0.5
    assert _arrays_equal(arrays, pack_set("cam", message, 0.7))


def test_spheres_sent_as_columns_without_ids_are_named_by_their_index():
    columns = SphereColumns(
        centers=np.zeros((3, 3)), radii=np.full(3, 0.01), influences=np.full(3, 0.1)
    )
    body = msgpack.unpackb(encode_obstacle_columns(0.0, 1.0, columns))
    arrays, _ = pack_body(KEY, "cam", body, 0.7)
    assert arrays.ids == ("cam/0", "cam/1", "cam/2")
    assert np.array_equal(arrays.gains, np.full(3, 0.7)) and not arrays.adaptive.any()
    assert np.array_equal(arrays.velocities, np.zeros((3, 3)))


def test_the_inbox_takes_columns_re_stamps_a_repeat_and_refuses_a_message_without_spheres(inbox):
    """A set sent again in the compact layout is only re-stamped; a later message with
    neither ``spheres`` nor ``sphere_columns``, or with the repeated columns and a list of
    spheres, is refused (the repeat check must not take either for a repeat)."""
    key = f"{KEYS.obstacles_prefix}camera"
    spheres = tuple(Sphere(f"s{k}", (0.5, 0.01 * k, 0.3), 0.02, 0.05) for k in range(64))
    inbox.put(key, encode_obstacles(ObstacleSet(0.0, 1.0, spheres), layout="columns"))
    (first,) = wait_for(inbox, 1)
    assert isinstance(first, DecodedSet) and first.arrays.ids[63] == "camera/s63"
    inbox.put(key, encode_obstacles(ObstacleSet(5.0, 2.5, spheres), layout="columns"))
    (second,) = wait_for(inbox, 2)
    assert second.arrays is first.arrays and second.ttl == 2.5
    inbox.put(key, msgpack.packb({"v": 1, "stamp": 6.0}))
    (third,) = wait_for(inbox, 3)
    assert isinstance(third, RejectedSet) and third.error.field == "spheres"
    both = msgpack.unpackb(encode_obstacles(ObstacleSet(7.0, 1.0, spheres), layout="columns"))
    both["spheres"] = []  # the repeated columns and a list: malformed, not a repeat
    inbox.put(key, msgpack.packb(both))
    (fourth,) = wait_for(inbox, 4)
    assert isinstance(fourth, RejectedSet) and "not both" in str(fourth.error)
