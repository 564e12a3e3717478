"""The service lifecycle (``fusionkit.mesh.service.serve``) on a real loopback session."""

from __future__ import annotations

import asyncio
import logging

import pytest

from fusionkit.mesh import service
from fusionkit.mesh.service import ServiceContext, serve
from tests.integration.meshutil import loopback_pair

pytestmark = pytest.mark.integration


def test_a_main_that_ignores_its_cancellation_is_closed_without_it_and_says_where(
    monkeypatch, caplog
):
    """A stop must end in a clean, logged exit inside the supervisor's grace, even when the
    service's main swallows the cancellation (a bug there must not turn a stop into a kill):
    serve closes the session after MAIN_STOP_S and logs the await it was stuck in."""
    monkeypatch.setattr(service, "MAIN_STOP_S", 0.5)
    entered = asyncio.Event()

    async def stubborn(ctx: ServiceContext) -> None:
        entered.set()
        while True:
            try:
                await asyncio.sleep(3600)
            except asyncio.CancelledError:
                continue  # the bug: a cancellation swallowed

    stuck: list[bool] = []

    async def run() -> int:
        stop = asyncio.Event()
        task = asyncio.ensure_future(
            serve(
                "stubborn",
                "t",
                loopback_pair().a,
                stubborn,
                stop=stop,
                handle_signals=False,
                on_stuck=lambda: stuck.append(True),
            )
        )
        await entered.wait()
        stop.set()
        return await asyncio.wait_for(task, 30)  # a guard against a hang, not a speed claim

    # not asyncio.run: its cleanup would wait for the stubborn task forever (run_service
    # leaves the process instead, on_stuck)
    loop = asyncio.new_event_loop()
    try:
        with caplog.at_level(logging.INFO, logger="stubborn"):
            code = loop.run_until_complete(run())
    finally:
        for task in asyncio.all_tasks(loop):
            task.get_coro().close()  # the stubborn main, left running by design
        loop.close()
    assert code == 1 and stuck == [True]  # a clean, logged stop, reported as failed
    errors = [r.getMessage() for r in caplog.records if r.levelno == logging.ERROR]
    assert any("did not stop within" in m and "stubborn" in m for m in errors), errors
    assert any(r.getMessage() == "stopped" for r in caplog.records)
