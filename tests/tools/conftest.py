"""The tools (client CLI and TLS, Python client and package, load generator and soak) against
the real server binary."""
import pytest

from harness import BINARY, CLIENT, LOADTEST


@pytest.fixture(scope="session", autouse=True)
def built():
    for b in [BINARY, CLIENT, LOADTEST]:
        assert b.exists(), f"{b} missing: cargo build --release --workspace"
