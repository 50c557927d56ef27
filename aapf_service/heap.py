"""The garbage collector in a real-time process: the heap built at start-up is frozen out of
its scans.

CPython's cyclic collector scans every tracked object of a generation when it collects it; its
oldest generation holds everything a process built at start-up (Pinocchio's model, Zenoh, numpy,
the modules: some 150,000 objects in the planner). Found in session 21: a full collection of
that heap took 95 ms inside one tick of the planner at 500 Hz on this 2-core machine (the
bridge's command timeout is 0.1 s, and a UR controller's watchdog as the bridge sets it 0.1 s).
:func:`freeze_startup_heap`, called once the process is built and before its loop starts,
collects once and moves what is left to the collector's permanent generation
(:func:`gc.freeze`): later collections scan only what was made after it, a few milliseconds at
most. Reference counting still frees everything as before; only cycles among the frozen objects
would stay (there are none the loop makes).
"""

from __future__ import annotations

import gc
import logging
import time

log = logging.getLogger("aapf_service")


def freeze_startup_heap() -> int:
    """Collect once, then leave every object alive now out of later collections; returns how
    many were frozen."""
    started = time.perf_counter()
    gc.collect()
    gc.freeze()
    frozen = gc.get_freeze_count()
    log.debug(
        "start-up heap frozen: %d objects out of the collector's scans (%.0f ms)",
        frozen,
        1e3 * (time.perf_counter() - started),
    )
    return frozen
