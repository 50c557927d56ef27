"""``aapf-record``: every topic of a namespace into an MCAP file.

The Zenoh callback only queues the message with the time it arrived (a bounded queue: a
message that finds it full is counted as dropped, never waited for); the main thread writes the
queue to the file, asks the planner for its parameters until it answers, and on SIGINT, SIGTERM
or the end of ``--duration`` writes the rest and the file's index, so the file is complete.
With ``--split`` it writes a new file every so often into a directory and keeps the newest
``--keep`` (a black box beside a robot: what happened before a protective stop is on disk).
"""

from __future__ import annotations

import logging
import queue
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from aapf_service.client import planner_config
from aapf_service.errors import ConfigError, RecordingError
from aapf_service.processes import Stoppable
from aapf_service.protocol import SENSOR_KINDS, Keys
from aapf_service.recording.mcap_file import RecordedMessage, RecordingWriter
from aapf_service.session import ZenohOptions

log = logging.getLogger("aapf_service.recording")


@dataclass(frozen=True)
class RecorderConfig:
    """A recording.

    Attributes:
        zenoh: How to join the network, and the namespace to record.
        out: The MCAP file to write; with ``split``, the directory for the files.
        duration: Stop after this long [s]; ``None``: until SIGINT or SIGTERM.
        split: Start a new file every this long [s] (``None``: one file), named
            ``{ns}-{UTC start time, ms}Z.mcap``: a recorder that runs for days beside a robot.
        keep: With ``split``, remove the oldest of this namespace's files beyond this many
            (0: keep every file).
        queue_size: Most messages waiting to be written.
        config_retry: How often to ask an absent planner for its parameters [s].
        sensors: Also record depth images and point clouds (left out by default: a camera
            adds megabytes a second; the obstacles made from them are recorded).
    """

    zenoh: ZenohOptions
    out: Path
    duration: float | None = None
    split: float | None = None
    keep: int = 0
    queue_size: int = 100_000
    config_retry: float = 2.0
    sensors: bool = False

    def __post_init__(self) -> None:
        if self.duration is not None and not self.duration > 0.0:
            raise ConfigError("duration", self.duration, "a time > 0 s")
        if self.split is not None and not self.split >= 1.0:
            raise ConfigError("split", self.split, "a time >= 1 s")
        if self.keep < 0 or (self.keep and self.split is None):
            raise ConfigError("keep", self.keep, "a count >= 0, with split")


class RecordingFiles:
    """The file being written: one, or with ``split`` a new one every ``split`` seconds in the
    ``out`` directory, the oldest beyond ``keep`` removed (each file complete on its own:
    namespace, the planner's parameters once known, index)."""

    def __init__(
        self,
        config: RecorderConfig,
        keys: Keys,
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
    ) -> None:
        self.config = config
        self.keys = keys
        self._clock = clock
        self._wall = wall
        self._planner_config: dict[str, Any] | None = None
        self.closed: list[Path] = []
        """Every file completed so far, oldest first."""
        if config.split is not None:
            try:
                config.out.mkdir(parents=True, exist_ok=True)
            except OSError as error:
                raise RecordingError(
                    str(config.out), f"cannot make the directory: {error}"
                ) from None
        self.writer = self._open()

    def _path(self) -> Path:
        if self.config.split is None:
            return self.config.out
        wall = self._wall()
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(wall))
        millis = int(1000 * (wall % 1.0))
        return self.config.out / f"{self.keys.ns}-{stamp}.{millis:03d}Z.mcap"

    def _open(self) -> RecordingWriter:
        writer = RecordingWriter(self._path(), self.keys)
        if self._planner_config is not None:
            writer.add_config(self._planner_config)
        self._opened = self._clock()
        return writer

    def add_config(self, config: Mapping[str, Any]) -> None:
        self._planner_config = dict(config)
        self.writer.add_config(config)

    @property
    def has_config(self) -> bool:
        return self._planner_config is not None

    def rotate_if_due(self) -> bool:
        """With ``split``: a new file once the current one is ``split`` seconds old."""
        split = self.config.split
        if split is None or self._clock() - self._opened < split:
            return False
        self._close_current()
        self.writer = self._open()
        self._prune()
        return True

    def _close_current(self) -> None:
        self.writer.close()
        self.closed.append(self.writer.path)

    def _prune(self) -> None:
        keep = self.config.keep
        if not keep:
            return
        mine = sorted(self.config.out.glob(f"{self.keys.ns}-*.mcap"))  # by name: by time
        for old in mine[: max(0, len(mine) - keep)]:
            if old == self.writer.path:  # the newest, being written
                continue
            old.unlink(missing_ok=True)
            log.info("removed the old recording %s (--keep %d)", old, keep)

    def close(self) -> None:
        self._close_current()
        self._prune()


class Recorder:
    """Queues every message of a namespace from Zenoh's callbacks and writes them on
    :meth:`drain` (from one thread)."""

    def __init__(
        self, session: zenoh.Session, keys: Keys, queue_size: int, sensors: bool = False
    ) -> None:
        self.dropped = 0
        self.sensor_messages = 0
        """Sensor messages left out (``sensors`` false)."""
        self._keys = keys
        self._sensors = sensors
        self._queue: queue.Queue[RecordedMessage] = queue.Queue(maxsize=queue_size)
        self._subscriber = session.declare_subscriber(keys.everything, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if not self._sensors and self._keys.kind_of(key) in SENSOR_KINDS:
            self.sensor_messages += 1
            return
        message = RecordedMessage(key, sample.payload.to_bytes(), time.time_ns())
        try:
            self._queue.put_nowait(message)
        except queue.Full:
            self.dropped += 1

    def drain(self, writer: RecordingWriter, timeout: float) -> int:
        """Write what is queued, waiting up to ``timeout`` [s] for a first message; how many."""
        written = 0
        try:
            message = self._queue.get(timeout=timeout)
            while True:
                writer.write(message)
                written += 1
                message = self._queue.get_nowait()
        except queue.Empty:
            return written

    def close(self, writer: RecordingWriter) -> None:
        """Stop listening and write what is still queued."""
        self._subscriber.undeclare()
        while self.drain(writer, 0.0):
            pass


def main(config: RecorderConfig, stop: Stoppable) -> int:
    """Record until ``stop`` or the duration; exit status 0 with complete files."""
    keys = config.zenoh.keys
    with config.zenoh.open() as session:
        files = RecordingFiles(config, keys)
        recorder = Recorder(session, keys, config.queue_size, config.sensors)
        # Declared once the subscription is: whoever waits for it (the demo) knows that the
        # recording hears what comes after.
        token = session.liveliness().declare_token(keys.alive_recorder)
        started = time.monotonic()
        log.info("recording %s to %s", keys.everything, files.writer.path)
        next_config_query = started
        messages = 0
        try:
            while not stop.is_set():
                now = time.monotonic()
                if config.duration is not None and now - started >= config.duration:
                    break
                if not files.has_config and now >= next_config_query:
                    answer = planner_config(session, keys, timeout=0.5)
                    if answer is not None:
                        files.add_config(answer)
                        log.info("the planner's parameters are in the recording")
                    next_config_query = now + config.config_retry
                messages += recorder.drain(files.writer, 0.05)
                if files.rotate_if_due():
                    log.info("recording to %s", files.writer.path)
        finally:
            token.undeclare()
            recorder.close(files.writer)
            files.close()
        log.info(
            "recorded %d messages in %.1f s to %s%s",
            messages,
            time.monotonic() - started,
            config.out,
            f" ({recorder.dropped} dropped: the disk was too slow)" if recorder.dropped else "",
        )
        if recorder.sensor_messages:
            log.info(
                "left out %d depth images and point clouds (--sensors records them)",
                recorder.sensor_messages,
            )
    return 0
