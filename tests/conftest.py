"""Fixtures shared by every test folder: one server per module on the tiny model."""
import pytest

from harness import Server


@pytest.fixture(scope="module")
def server():
    s = Server()
    yield s
    assert s.stop() == 0, s.logs()
