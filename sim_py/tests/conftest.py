import pytest

import slotscope_sim


@pytest.fixture(scope="session")
def pick():
    s = slotscope_sim.Session("PickCube-v1", resolution=128)
    yield s
    s.close()


@pytest.fixture(scope="session")
def stack():
    s = slotscope_sim.Session("StackCube-v1", resolution=128)
    yield s
    s.close()
