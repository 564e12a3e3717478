"""The registrar's solve thread: results and errors reach the loop, in order, on one thread for
every solve (a thread per solve spread the freed clouds over malloc arenas), and a stop never
waits for a solve in flight (a pool's workers are joined at exit: a long solve held the stop
past the supervisor's grace)."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from fusionkit_services.registrar.service import DaemonWorker


def test_the_result_and_an_exception_reach_the_awaiting_coroutine_on_one_thread():
    worker = DaemonWorker("t")
    threads = []

    def answer(x: int) -> int:
        threads.append(threading.current_thread())
        return x

    async def run():
        ok = await worker.submit(lambda: answer(6 * 7))
        with pytest.raises(ZeroDivisionError):
            await worker.submit(lambda: 1 / 0)
        both = await asyncio.gather(
            worker.submit(lambda: answer(1)), worker.submit(lambda: answer(2))
        )
        return ok, both

    assert asyncio.run(run()) == (42, [1, 2])
    assert len(set(threads)) == 1 and threads[0] is not threading.main_thread()
    assert threads[0].daemon


def test_a_process_stopping_during_a_solve_exits_without_waiting_for_it():
    # the "solve" would take 60 s; the process ends its loop after it started
    script = textwrap.dedent(
        """
        import asyncio, time
        from fusionkit_services.registrar.service import DaemonWorker

        async def main():
            solve = DaemonWorker("solve").submit(lambda: time.sleep(60))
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
