"""One BLAS thread in every process of the cell (aapf_service/blas.py)."""

from __future__ import annotations

import subprocess
import sys

PROBE = """
from threadpoolctl import threadpool_info
from aapf_service.blas import single_blas_thread
before = single_blas_thread()
after = [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]
print(before, *after)
"""


def test_every_blas_loaded_is_limited_to_one_thread():
    """In a fresh process (the test's own keeps its threads): NumPy's and SciPy's BLAS both
    loaded and each at one thread, whatever they had before."""
    out = subprocess.run(
        [sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=60, check=True
    )
    before, *after = (int(n) for n in out.stdout.split())
    assert before >= 1, out.stdout
    assert len(after) >= 1 and all(n == 1 for n in after), out.stdout
