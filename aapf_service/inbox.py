"""Obstacle messages on their way to the tick: the newest per source, decoded off its thread.

Perception may publish thousands of spheres per message, from many sources, faster than the
loop ticks. Decoding and validating each queued message inside the tick let one busy source
stall the loop for seconds. Here the Zenoh callback only keeps the raw bytes of the newest
message of each source (a per-source latest value: an older set is superseded, not queued); a
worker thread decodes, validates and packs them (:func:`~aapf_service.perception.pack_body`);
the tick takes what is ready, at most one set per source, already packed. So the work any input
adds to a tick is bounded by the number of sources, and a malformed message is still rejected
with its reason (the last good set of its source stays). A set whose spheres are those of the
source's last good set (a fixed scene published again) is only re-stamped, not validated and
packed again. Decoding is Python and holds the interpreter lock: the worker pauses as long as
it worked (at most ``DECODER_DUTY`` of the time), so the tick's thread is never starved.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from aapf_service.obstacles import ObstacleArrays
from aapf_service.perception import pack_body
from aapf_service.protocol import (
    ProtocolError,
    obstacle_header,
    unpack_message,
)

log = logging.getLogger("aapf_service")

DECODER_DUTY = 0.5
"""Largest share of the time the decoder thread may work (it holds the interpreter lock)."""


@dataclass(frozen=True, eq=False)
class DecodedSet:
    """A source's obstacle set, validated and packed.

    Attributes:
        source: The perception source.
        arrays: Its spheres, ids prefixed with the source.
        ttl: How long it stays valid after it was received [s].
        received: When its bytes arrived [s, service clock].
    """

    source: str
    arrays: ObstacleArrays
    ttl: float
    received: float

    def remaining(self, now: float) -> float:
        """Share of the ttl left at ``now`` [s, the same clock], in [0, 1] (0: expired)."""
        return min(max(1.0 - (now - self.received) / self.ttl, 0.0), 1.0)


@dataclass(frozen=True, eq=False)
class RejectedSet:
    """A message that failed validation (the source keeps its last good set)."""

    source: str
    error: ProtocolError
    received: float


class ObstacleInbox:
    """Newest raw message per source -> decoder thread -> newest decoded set per source.

    Args:
        source_of: The source named by a key expression (raises ``ProtocolError``).
        default_gain: Gain of spheres that carry none [N m^3].
        clock: The service's clock [s].
    """

    def __init__(
        self,
        source_of: Callable[[str], str],
        default_gain: float,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._source_of = source_of
        self._default_gain = default_gain
        self._clock = clock
        self._lock = threading.Lock()
        self._raw: dict[str, tuple[str, bytes, float]] = {}
        self._ready: dict[str, DecodedSet | RejectedSet] = {}
        self._wake = threading.Event()
        self._closed = False
        self.superseded = 0
        """Raw messages replaced by a newer one of their source before they were decoded."""
        self.decoded = 0
        """Messages decoded (good or rejected)."""
        self._last: dict[str, tuple[object, ObstacleArrays]] = {}
        """Per source, the spheres of its last good set as received, and their packing."""
        self._thread = threading.Thread(target=self._run, name="obstacle-decoder", daemon=True)
        self._thread.start()

    def put(self, key: str, payload: bytes) -> None:
        """From the Zenoh callback: keep the bytes as their source's newest message."""
        received = self._clock()
        with self._lock:
            if key in self._raw:
                self.superseded += 1
            self._raw[key] = (key, payload, received)
        self._wake.set()

    def take(self) -> list[DecodedSet | RejectedSet]:
        """What was decoded since the last call: at most one entry per source."""
        with self._lock:
            ready, self._ready = self._ready, {}
        return list(ready.values())

    def close(self) -> None:
        """Stop the decoder thread."""
        self._closed = True
        self._wake.set()
        self._thread.join(timeout=2.0)

    def _run(self) -> None:
        while not self._closed:
            self._wake.wait(timeout=0.5)
            self._wake.clear()
            with self._lock:
                raw, self._raw = self._raw, {}
            for key, payload, received in raw.values():
                started = time.perf_counter()
                entry = self._decode(key, payload, received)
                with self._lock:
                    self._ready[entry.source] = entry
                self.decoded += 1
                worked = time.perf_counter() - started
                time.sleep(worked * (1.0 - DECODER_DUTY) / DECODER_DUTY)

    def _decode(self, key: str, payload: bytes, received: float) -> DecodedSet | RejectedSet:
        try:
            source = self._source_of(key)
        except ProtocolError as error:
            return RejectedSet(key, error, received)
        try:
            body = unpack_message(key, payload)
            layouts = [body[k] for k in ("spheres", "sphere_columns") if k in body]
            spheres = layouts[0] if len(layouts) == 1 else None  # none, or both: refused below
            last = self._last.get(source)
            if last is not None and spheres is not None and spheres == last[0]:
                _, ttl = obstacle_header(key, body)
                return DecodedSet(source, last[1], ttl, received)
            arrays, ttl = pack_body(key, source, body, self._default_gain)
            self._last[source] = (spheres, arrays)
            return DecodedSet(source, arrays, ttl, received)
        except ProtocolError as error:
            return RejectedSet(source, error, received)
        except Exception as error:  # a bug here must not kill the decoder: say what it was
            log.exception("decoding obstacles from %s failed", key)
            return RejectedSet(source, ProtocolError(key, "", repr(error)), received)


class LatestSample:
    """The newest sample of a topic (a one-slot mailbox), and an event when one arrives.

    The Zenoh callback only stores the bytes; the tick decodes them. ``wait`` lets a loop tick
    as soon as a sample arrives (phase-locked to its publisher) with a timeout as watchdog.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._sample: tuple[str, bytes] | None = None
        self._arrived = threading.Event()
        self.superseded = 0
        """Samples replaced by a newer one before they were taken."""

    def put(self, key: str, payload: bytes) -> None:
        with self._lock:
            if self._sample is not None:
                self.superseded += 1
            self._sample = (key, payload)
        self._arrived.set()

    def wait(self, timeout: float) -> bool:
        """Until a sample is waiting or ``timeout`` [s] passed; True if one is waiting."""
        return self._arrived.wait(timeout)

    def take(self) -> tuple[str, bytes] | None:
        """The newest sample since the last call, or ``None``."""
        with self._lock:
            sample, self._sample = self._sample, None
            self._arrived.clear()
        return sample
