"""Shared fixtures: robot models are built once per session (loading the URDF takes ~50 ms)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import settings

from aapf_service.kinematics import ModelParams, RobotModel

settings.register_profile("aapf", derandomize=True, database=None, deadline=None, max_examples=60)
settings.load_profile("aapf")


@pytest.fixture(scope="session")
def dense_robot() -> RobotModel:
    return RobotModel(ModelParams(layout="collision"))


@pytest.fixture(scope="session")
def paper_robot() -> RobotModel:
    return RobotModel(ModelParams(layout="paper"))


@pytest.fixture()
def rng() -> np.random.Generator:
    return np.random.default_rng(20261213)
