"""Fixtures for integration tests on real Zenoh sessions (127.0.0.1, multicast off).

The helpers live in `tests.integration.meshutil` (import them directly in helpers/modules);
these fixtures hand the same functions to tests that prefer fixtures.
"""

from __future__ import annotations

import pytest

from tests.integration.meshutil import (
    MeshPair,
    async_wait_until,
    free_port,
    loopback_pair,
    wait_until,
)


@pytest.fixture(name="free_port")
def free_port_fixture():
    """The `free_port()` function: a currently free TCP port on 127.0.0.1."""
    return free_port


@pytest.fixture(name="wait_until")
def wait_until_fixture():
    """The `wait_until(predicate, timeout_s=5.0, interval_s=0.01, *, what=None, progress=None)`
    deadline loop."""
    return wait_until


@pytest.fixture(name="async_wait_until")
def async_wait_until_fixture():
    """The asyncio twin of `wait_until` (await it inside the test's asyncio.run)."""
    return async_wait_until


@pytest.fixture
def mesh_pair() -> MeshPair:
    """Two MeshSettings: `a` listens on tcp/127.0.0.1:<free port>, `b` listens on
    tcp/127.0.0.1:0 and connects to `a`; multicast scouting off.

    Open both with ``async with mesh_pair.open() as (sa, sb):`` inside ``asyncio.run``.
    """
    return loopback_pair()
