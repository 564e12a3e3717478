"""The registrar's solve thread: results and errors reach the loop, and a stop never waits for
a solve in flight (a pool's workers are joined at exit: a long solve held the stop past the
supervisor's grace)."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import textwrap
import time

import pytest

from fusionkit_services.registrar.service import in_daemon_thread


def test_the_result_and_an_exception_reach_the_awaiting_coroutine():
    async def run():
        ok = await in_daemon_thread(lambda: 6 * 7, "t")
        with pytest.raises(ZeroDivisionError):
            await in_daemon_thread(lambda: 1 / 0, "t")
        return ok

    assert asyncio.run(run()) == 42


def test_a_process_stopping_during_a_solve_exits_without_waiting_for_it():
    # the "solve" would take 60 s; the process ends its loop after it started
    script = textwrap.dedent(
        """
        import asyncio, time
        from fusionkit_services.registrar.service import in_daemon_thread

        async def main():
            solve = in_daemon_thread(lambda: time.sleep(60), "solve")
            await asyncio.sleep(0.2)
            solve.cancel()  # the service stopping: the solve loop is cancelled
            print("stopped", flush=True)

        asyncio.run(main())
        """
    )
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=50)
    took = time.monotonic() - t0
    assert out.returncode == 0 and "stopped" in out.stdout, out.stderr
    assert took < 30, f"the exit waited {took:.0f} s for the solve"
