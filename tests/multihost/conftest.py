"""Fixtures of the multi-host tests: two emulated hosts, and processes started in them."""

from __future__ import annotations

import os
import subprocess
import sys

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


@pytest.fixture
def background_load(request) -> int:
    """``FUSIONKIT_TEST_LOAD=N``: N busy processes (one Python loop each, at the services'
    priority) for the test's length, to take its figures on a loaded machine; 0 by default.
    They are killed at the end."""
    n = int(os.environ.get("FUSIONKIT_TEST_LOAD", "0") or 0)
    busy = [
        subprocess.Popen([sys.executable, "-c", "while True: pass"], start_new_session=True)
        for _ in range(n)
    ]

    def stop() -> None:
        for p in busy:
            p.kill()
            p.wait()

    request.addfinalizer(stop)
    return n
