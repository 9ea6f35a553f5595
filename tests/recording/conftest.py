"""Recording and replay: the real server writes MCAP, PyPI's mcap readers and the client
read it back."""
import pytest

from harness import BINARY, CLIENT, LOADTEST


@pytest.fixture(scope="session", autouse=True)
def built():
    for b in [BINARY, CLIENT, LOADTEST]:
        assert b.exists(), f"{b} missing: cargo build --release --workspace"
