"""The tests' progress-based waits (tests/integration/meshutil.py) on their own."""

import time

import pytest

from tests.integration.meshutil import wait_until


def test_time_the_waiter_was_not_running_does_not_count_against_its_deadline(monkeypatch):
    # The first sleep between polls lasts 1.5 s (as a descheduled process or a held event loop
    # would make it): a 1 s deadline must not run out on time nothing could be seen in.
    import tests.integration.meshutil as meshutil

    real_sleep, naps = time.sleep, []

    def sleep(s):
        naps.append(s)
        real_sleep(1.5 if len(naps) == 1 else s)

    monkeypatch.setattr(meshutil.time, "sleep", sleep)
    calls = []

    def ready():
        calls.append(time.monotonic())
        return len(calls) >= 3

    assert wait_until(ready, timeout_s=1.0, interval_s=0.01)


def test_a_slow_predicate_still_counts_against_the_deadline():
    # A poll that itself takes 0.4 s (a query waiting for a reply) is not oversleep: a wait
    # that never comes true fails after its timeout, not never (a suite hung on this).
    def slow():
        time.sleep(0.4)
        return False

    start = time.monotonic()
    with pytest.raises(AssertionError, match="slow"):
        wait_until(slow, timeout_s=1.0, interval_s=0.01, what="slow")
    assert time.monotonic() - start < 5.0


def test_a_wait_that_never_comes_true_fails_naming_it_and_the_longest_gap():
    with pytest.raises(AssertionError, match=r"waiting for nothing.*longest oversleep"):
        wait_until(lambda: False, timeout_s=0.2, interval_s=0.01, what="nothing")
