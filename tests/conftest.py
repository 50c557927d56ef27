"""Shared fixtures: robot models are built once per session (loading the URDF takes ~50 ms)."""

from __future__ import annotations

import signal

import numpy as np
import pytest
from hypothesis import settings

from aapf_service.blas import single_blas_thread
from aapf_service.kinematics import ModelParams, RobotModel

settings.register_profile("aapf", derandomize=True, database=None, deadline=None, max_examples=60)
settings.load_profile("aapf")


def pytest_configure(config: pytest.Config) -> None:
    """SIGTERM (``timeout``, a CI runner's cancel, ``kill``) interrupts the run as Ctrl-C does, so
    pytest tears the fixtures down and every process a test started is stopped; by default the
    signal ends pytest at once and leaves them running, each in its own session."""

    def interrupt(signum: int, _frame: object) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second one cannot cut the teardown short
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, interrupt)
    # as every process of the cell does (aapf_service/blas.py): the planner's code runs here
    # at the cost it has there, and two test workers do not run four BLAS threads on two cores
    single_blas_thread()


@pytest.fixture(scope="session")
def dense_robot() -> RobotModel:
    return RobotModel(ModelParams(layout="collision"))


@pytest.fixture(scope="session")
def paper_robot() -> RobotModel:
    return RobotModel(ModelParams(layout="paper"))


@pytest.fixture()
def rng() -> np.random.Generator:
    return np.random.default_rng(20261213)
