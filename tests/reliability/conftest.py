"""After each test, a server it started and left running (a failed assertion skips its `stop`) is
stopped, so it does not load the machine for the tests after it."""

import pytest

import harness


@pytest.fixture(autouse=True)
def stop_leftover_servers():
    yield
    for server in harness.Server.still_running():
        server.stop()
