"""``aapf-record``: every topic of a namespace into an MCAP file.

The Zenoh callback only queues the message with the time it arrived (a bounded queue: a
message that finds it full is counted as dropped, never waited for); the main thread writes the
queue to the file, asks the planner for its parameters until it answers, and on SIGINT, SIGTERM
or the end of ``--duration`` writes the rest and the file's index, so the file is complete.
"""

from __future__ import annotations

import logging
import queue
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from aapf_service.client import planner_config
from aapf_service.processes import Stoppable
from aapf_service.recording.mcap_file import RecordedMessage, RecordingWriter
from aapf_service.session import ZenohOptions

log = logging.getLogger("aapf_service.recording")


@dataclass(frozen=True)
class RecorderConfig:
    """A recording.

    Attributes:
        zenoh: How to join the network, and the namespace to record.
        out: The MCAP file to write.
        duration: Stop after this long [s]; ``None``: until SIGINT or SIGTERM.
        queue_size: Most messages waiting to be written.
        config_retry: How often to ask an absent planner for its parameters [s].
    """

    zenoh: ZenohOptions
    out: Path
    duration: float | None = None
    queue_size: int = 100_000
    config_retry: float = 2.0


class Recorder:
    """Queues every message of a namespace from Zenoh's callbacks and writes them on
    :meth:`drain` (from one thread)."""

    def __init__(self, session: zenoh.Session, writer: RecordingWriter, queue_size: int) -> None:
        self.writer = writer
        self.dropped = 0
        self._queue: queue.Queue[RecordedMessage] = queue.Queue(maxsize=queue_size)
        self._subscriber = session.declare_subscriber(writer.keys.everything, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        message = RecordedMessage(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())
        try:
            self._queue.put_nowait(message)
        except queue.Full:
            self.dropped += 1

    def drain(self, timeout: float) -> int:
        """Write what is queued, waiting up to ``timeout`` [s] for a first message; how many."""
        written = 0
        try:
            message = self._queue.get(timeout=timeout)
            while True:
                self.writer.write(message)
                written += 1
                message = self._queue.get_nowait()
        except queue.Empty:
            return written

    def close(self) -> None:
        """Stop listening and write what is still queued."""
        self._subscriber.undeclare()
        while self.drain(0.0):
            pass


def main(config: RecorderConfig, stop: Stoppable) -> int:
    """Record until ``stop`` or the duration; exit status 0 with a complete file."""
    keys = config.zenoh.keys
    with config.zenoh.open() as session:
        writer = RecordingWriter(config.out, keys)
        recorder = Recorder(session, writer, config.queue_size)
        # Declared once the subscription is: whoever waits for it (the demo) knows that the
        # recording hears what comes after.
        token = session.liveliness().declare_token(keys.alive_recorder)
        started = time.monotonic()
        log.info("recording %s to %s", keys.everything, config.out)
        next_config_query = started
        try:
            while not stop.is_set():
                now = time.monotonic()
                if config.duration is not None and now - started >= config.duration:
                    break
                if not writer.has_config and now >= next_config_query:
                    answer = planner_config(session, keys, timeout=0.5)
                    if answer is not None:
                        writer.add_config(answer)
                        log.info("the planner's parameters are in the recording")
                    next_config_query = now + config.config_retry
                recorder.drain(0.05)
        finally:
            token.undeclare()
            recorder.close()
            writer.close()
        log.info(
            "recorded %d messages in %.1f s to %s%s",
            writer.messages,
            time.monotonic() - started,
            config.out,
            f" ({recorder.dropped} dropped: the disk was too slow)" if recorder.dropped else "",
        )
    return 0
