"""Fixtures of the multi-host tests: two emulated hosts, and processes started in them."""

from __future__ import annotations

import pytest

from tests.multihost.netns import Host, NetnsUnavailable, Process, TwoHosts


@pytest.fixture
def hosts(request) -> TwoHosts:
    pair = TwoHosts()
    request.addfinalizer(pair.cleanup)
    try:
        pair.setup()
    except NetnsUnavailable as exc:
        pytest.skip(f"cannot emulate two hosts: {exc}")
    return pair


@pytest.fixture
def processes(request, hosts):
    """Start processes with `start(name, host, argv)`; any still running are killed at the end.

    Depends on `hosts`, so it is torn down first: no process outlives its namespace.
    """
    started: list[Process] = []

    def start(name: str, host: Host, argv: list[str]) -> Process:
        proc = Process(name, host.command(argv))
        started.append(proc)
        return proc

    def kill_all() -> None:
        for proc in started:
            proc.kill()

    request.addfinalizer(kill_all)
    return start
