"""The tests' progress-based waits (tests/integration/meshutil.py) on their own."""

import time

import pytest

from tests.integration.meshutil import wait_until


def test_time_the_waiter_was_not_running_does_not_count_against_its_deadline():
    # The first poll holds the waiter for 1.5 s (as a descheduled process or a held event loop
    # would): a 1 s deadline must not run out on time nothing could be seen in.
    calls = []

    def ready():
        calls.append(time.monotonic())
        if len(calls) == 1:
            time.sleep(1.5)
        return len(calls) >= 3

    assert wait_until(ready, timeout_s=1.0, interval_s=0.01)


def test_a_wait_that_never_comes_true_fails_naming_it_and_the_longest_gap():
    with pytest.raises(AssertionError, match=r"waiting for nothing.*longest gap between polls"):
        wait_until(lambda: False, timeout_s=0.2, interval_s=0.01, what="nothing")
