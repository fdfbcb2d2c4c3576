"""Fixtures for tests that fly against a real ``sitl-mock`` process.

``mock_factory(*args)`` starts a mock (see :mod:`tests.sitl.mockproc`) and stops it at the end
of the test, whatever happens; ``mock`` is one with default options in lockstep.
"""

import pytest

from .mockproc import MockProcess, start_mock


@pytest.fixture
def mock_factory():
    started: list[MockProcess] = []

    def factory(*args: str) -> MockProcess:
        m = start_mock(*args)
        started.append(m)
        return m

    yield factory
    for m in started:
        m.cleanup()


@pytest.fixture
def mock(mock_factory) -> MockProcess:
    return mock_factory("--lockstep")


@pytest.fixture
def signing_key_file(tmp_path):
    key = bytes(range(100, 132))
    path = tmp_path / "key.hex"
    path.write_text(key.hex() + "\n")
    return key, str(path)
