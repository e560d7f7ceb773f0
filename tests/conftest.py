import numpy as np
import pytest

from sipnav.sim import UltrasoundWorld, get_subject


@pytest.fixture(scope="session")
def human1():
    return get_subject("human1")


@pytest.fixture(scope="session")
def world(human1):
    return UltrasoundWorld(human1, seed=0)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
