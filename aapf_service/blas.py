"""NumPy's BLAS in a real-time process: one thread.

NumPy's OpenBLAS starts as many threads as the machine has cores and splits any product above
a small size between them; between products its threads spin, waiting for the next. The
planner's products are small and come one after another (the floor's heights for a stop's
configurations, the clearance rows, the step rule's solves), so the second thread buys
nothing and burns a core that the robot side, the perception and the goal solver need. Found
in session 23 on this 2-core machine, the printer approach in process: 8.2-8.8 ms of CPU per
tick against 5.0-5.8 ms with one BLAS thread, for the same ticks (measured beside other
load; ``docs/performance.md``). :func:`single_blas_thread`, called once at start-up by every
process of the cell (planner, its goal solver, robot side, perception), limits BLAS to the
calling process's own thread with threadpoolctl; other libraries' threads are left alone.
"""

from __future__ import annotations

import logging

log = logging.getLogger("aapf_service")


def single_blas_thread() -> int:
    """Limit every BLAS library loaded in this process to one thread; returns how many
    threads the most threaded of them had before (0: no BLAS loaded)."""
    # load NumPy's and SciPy's BLAS first (both are the cell's dependencies): the limit
    # reaches only the libraries loaded when it is set
    import numpy  # noqa: F401
    import scipy.linalg  # noqa: F401
    from threadpoolctl import threadpool_info, threadpool_limits

    before = max(
        (int(p["num_threads"]) for p in threadpool_info() if p["user_api"] == "blas"), default=0
    )
    threadpool_limits(limits=1, user_api="blas")
    log.debug("BLAS limited to one thread (it had %d)", before)
    return before
