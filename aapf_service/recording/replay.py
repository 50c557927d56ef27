"""``aapf-replay``: a recording back on the wire, at its own pace.

Every message of the file's ``msgpack`` channels is published on its key (moved to another
namespace with ``--ns``), in the order and at the spacing it was received (``--speed`` scales
it): a view, a tool or a test hears the run as it happened. Each message is due at an absolute
time from the replay's start; one that is late (the machine paused) goes out at once, and none
is skipped, so the sequence is the recorded one.

A replay never goes into a live cell: if a planner or a robot side holds its liveliness token
in the target namespace, the recorded commands and goals would reach them, so the replay
refuses before it publishes anything.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import zenoh

from aapf_service.errors import ConfigError, RecordingError
from aapf_service.processes import Stoppable
from aapf_service.protocol import Keys
from aapf_service.recording.mcap_file import RecordedMessage, RecordingFile
from aapf_service.session import ZenohOptions

log = logging.getLogger("aapf_service.recording")


@dataclass(frozen=True)
class ReplayConfig:
    """A replay.

    Attributes:
        zenoh: How to join the network (its ``ns`` is used only with ``namespace``).
        path: The recording.
        namespace: Publish into this namespace; ``""``: the recording's own.
        speed: Time scale: 2 replays twice as fast [1].
        wait_for_subscriber: Before the first message, wait up to this long for someone to
            subscribe to the status topic [s] (0: start at once).
    """

    zenoh: ZenohOptions
    path: Path
    namespace: str = ""
    speed: float = 1.0
    wait_for_subscriber: float = 0.0

    def __post_init__(self) -> None:
        if not self.speed > 0.0:
            raise ConfigError("speed", self.speed, "a time scale > 0")
        if self.wait_for_subscriber < 0.0:
            raise ConfigError("wait_for_subscriber", self.wait_for_subscriber, "a time >= 0 s")


@dataclass(frozen=True)
class ReplayReport:
    """What a replay did.

    Attributes:
        messages: How many it published.
        duration: How long it took [s].
        latest: The most a message went out after its due time [s].
    """

    messages: int
    duration: float
    latest: float


def retarget(key: str, source: Keys, target: Keys) -> str:
    """``key`` of namespace ``source`` as the same topic in ``target``."""
    prefix = source.ns + "/"
    if not key.startswith(prefix):
        return key
    return target.ns + "/" + key[len(prefix) :]


def replay(
    messages: Iterable[RecordedMessage],
    publish: Callable[[str, bytes], None],
    speed: float,
    stop: Stoppable,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> ReplayReport:
    """Publish ``messages`` at their recorded spacing divided by ``speed``."""
    started = clock()
    first: int | None = None
    count = 0
    latest = 0.0
    for message in messages:
        if stop.is_set():
            break
        if first is None:
            first = message.log_time_ns
        due = started + (message.log_time_ns - first) * 1e-9 / speed
        wait = due - clock()
        if wait > 0.0:
            sleep(wait)
        latest = max(latest, clock() - due)
        publish(message.key, message.payload)
        count += 1
    return ReplayReport(count, clock() - started, latest)


def live_tokens(session: zenoh.Session, keys: Keys, timeout: float = 1.0) -> list[str]:
    """The liveliness tokens of a planner or a robot side held in ``keys``' namespace."""
    held: list[str] = []
    for token in (keys.alive_planner, keys.alive_robot):
        replies = session.liveliness().get(token, timeout=timeout)
        held.extend(str(reply.ok.key_expr) for reply in replies if reply.ok is not None)
    return held


def _matching(publisher: zenoh.Publisher) -> bool:
    """Whether anyone subscribes to what ``publisher`` publishes (zenoh 1.10 returns a
    ``MatchingStatus`` where its stubs say ``bool``)."""
    status: object = publisher.matching_status
    return bool(getattr(status, "matching", status))


def main(config: ReplayConfig, stop: Stoppable) -> int:
    """Replay the file; exit status 0 when every message went out."""
    recording = RecordingFile(config.path)
    source = recording.keys
    target = Keys(config.namespace) if config.namespace else source
    with config.zenoh.open() as session:
        live = live_tokens(session, target)
        if live:
            raise RecordingError(
                str(config.path),
                f"namespace {target.ns} has a live cell ({', '.join(sorted(live))}): a replay "
                "would send it the recorded goals and commands; replay into another namespace "
                "with --ns",
            )
        publishers: dict[str, zenoh.Publisher] = {}

        def publish(key: str, payload: bytes) -> None:
            publisher = publishers.get(key)
            if publisher is None:
                publisher = publishers[key] = session.declare_publisher(
                    retarget(key, source, target)
                )
            publisher.put(payload)

        if config.wait_for_subscriber > 0.0:
            status = publishers[source.status] = session.declare_publisher(target.status)
            deadline = time.monotonic() + config.wait_for_subscriber
            while not _matching(status) and time.monotonic() < deadline:
                if stop.is_set():
                    return 1
                time.sleep(0.05)
        log.info("replaying %s into namespace %s at %gx", config.path, target.ns, config.speed)
        report = replay(recording.messages(), publish, config.speed, stop)
        for publisher in publishers.values():
            publisher.undeclare()
    log.info(
        "replayed %d messages in %.1f s (the latest %.1f ms after its time)",
        report.messages,
        report.duration,
        1000 * report.latest,
    )
    return 0 if not stop.is_set() else 1
