"""The micro-batcher on its own: batch-size cap, delay from the first request, full queue; and
the deadline timer (order, cancelling, sweeping cancelled entries)."""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from typing import Any

import pytest

from sqpd.service.batcher import BatcherClosed, DeadlineTimer, MicroBatcher, QueueFull
from tests.service.test_deadlines import Recorder


def _echo(calls: list[int]) -> Any:
    def handler(operation: str, payloads: Sequence[Any], deadlines: Sequence[Any]) -> list[Any]:
        calls.append(len(payloads))
        return [(operation, p) for p in payloads]

    return handler


def test_delay_is_counted_from_the_first_request() -> None:
    calls: list[int] = []
    batcher = MicroBatcher(_echo(calls), max_batch_size=8, max_delay_s=0.2)
    batcher.start()
    start = time.perf_counter()
    first = batcher.submit("a", 0)
    time.sleep(0.1)
    second = batcher.submit("a", 1)
    assert first.result(5).value == ("a", 0)
    assert second.result(5).value == ("a", 1)
    assert calls == [2]
    elapsed = time.perf_counter() - start
    assert 0.18 < elapsed < 0.35  # one deadline from the first request, not two
    assert first.result().queue_s > second.result().queue_s
    batcher.stop()


def test_batch_size_cap_and_operation_groups() -> None:
    calls: list[int] = []
    gate = threading.Event()

    def handler(operation: str, payloads: Sequence[Any], deadlines: Sequence[Any]) -> list[Any]:
        gate.wait(5)
        return _echo(calls)(operation, payloads, deadlines)  # type: ignore[no-any-return]

    batcher = MicroBatcher(handler, max_batch_size=3, max_delay_s=0.0)
    batcher.start()
    futures = [batcher.submit("a", 0)]
    time.sleep(0.05)  # the worker now waits in the handler with a batch of one
    futures += [batcher.submit("a" if i % 2 else "b", i) for i in range(1, 6)]
    gate.set()
    results = [f.result(5) for f in futures]
    assert [r.value[1] for r in results] == list(range(6))
    assert calls[0] == 1
    assert sum(calls) == 6
    assert max(r.batch_size for r in results) <= 3
    batcher.stop()


def test_full_queue_raises_queue_full_and_errors_reach_callers() -> None:
    gate = threading.Event()

    def handler(operation: str, payloads: Sequence[Any], deadlines: Sequence[Any]) -> list[Any]:
        gate.wait(5)
        return [ValueError(f"bad {p}") if p == "bad" else p for p in payloads]

    batcher = MicroBatcher(handler, max_batch_size=1, queue_size=1)
    batcher.start()
    running = batcher.submit("a", "bad")
    time.sleep(0.05)
    waiting = batcher.submit("a", "ok")
    with pytest.raises(QueueFull):
        batcher.submit("a", "more")
    gate.set()
    with pytest.raises(ValueError, match="bad bad"):
        running.result(5)
    assert waiting.result(5).value == "ok"
    batcher.stop()
    with pytest.raises(BatcherClosed):
        batcher.submit("a", 1)


def test_cancelled_requests_are_skipped() -> None:
    calls: list[int] = []
    gate = threading.Event()

    def handler(operation: str, payloads: Sequence[Any], deadlines: Sequence[Any]) -> list[Any]:
        gate.wait(5)
        return _echo(calls)(operation, payloads, deadlines)  # type: ignore[no-any-return]

    batcher = MicroBatcher(handler, max_batch_size=4)
    batcher.start()
    first = batcher.submit("a", 0)
    time.sleep(0.05)
    dropped = batcher.submit("a", 1)
    kept = batcher.submit("a", 2)
    assert dropped.cancel()
    gate.set()
    assert first.result(5).value == ("a", 0)
    assert kept.result(5).value == ("a", 2)
    assert calls == [1, 1]
    batcher.stop()


def test_a_request_that_breaks_the_batch_does_not_fail_its_batch_mates() -> None:
    """The handler raises for a whole batch holding "poison"; the others are retried alone."""
    calls: list[int] = []

    def handler(operation: str, payloads: Sequence[Any], deadlines: Sequence[Any]) -> list[Any]:
        calls.append(len(payloads))
        if "poison" in payloads:
            raise ValueError("poisoned batch")
        return list(payloads)

    recorder = Recorder()
    batcher = MicroBatcher(
        handler, max_batch_size=8, queue_size=16, max_delay_s=0.2, observer=recorder
    )
    batcher.start()
    futures = [batcher.submit("a", p) for p in ("x", "poison", "y")]
    assert futures[0].result(5).value == "x"
    assert futures[2].result(5).value == "y"
    with pytest.raises(ValueError, match="poisoned"):
        futures[1].result(5)
    assert calls[0] == 3  # one batch first, then each request alone
    assert calls[1:] == [1, 1, 1]
    assert recorder.isolations == [("a", 3)]  # reported (the service's metric counts it)
    batcher.stop()


def test_a_refusal_returned_in_place_fails_alone_without_reruns() -> None:
    """A handler that returns a request's error in its place (as the model core does for wrong
    input): one call for the batch, no reruns, the others answered."""
    calls: list[int] = []

    def handler(operation: str, payloads: Sequence[Any], deadlines: Sequence[Any]) -> list[Any]:
        calls.append(len(payloads))
        return [ValueError("refused") if p == "bad" else p for p in payloads]

    recorder = Recorder()
    batcher = MicroBatcher(handler, max_batch_size=8, max_delay_s=0.2, observer=recorder)
    batcher.start()
    futures = [batcher.submit("a", p) for p in ("x", "bad", "y")]
    assert [futures[i].result(5).value for i in (0, 2)] == ["x", "y"]
    assert futures[0].result().batch_size == 3
    with pytest.raises(ValueError, match="refused"):
        futures[1].result(5)
    assert calls == [3]
    assert recorder.isolations == []
    batcher.stop()


def test_deadline_timer_runs_due_callbacks_in_order_and_skips_cancelled_ones() -> None:
    timer = DeadlineTimer()
    fired: list[str] = []
    done = threading.Event()
    now = time.perf_counter()
    timer.schedule(now + 0.4, lambda: fired.append("later"))  # starts the thread
    cancelled = timer.schedule(now + 0.3, lambda: fired.append("cancelled"))
    timer.schedule(now + 0.2, lambda: fired.append("early"))  # wakes it: a new earliest one
    timer.schedule(now - 1.0, lambda: fired.append("overdue"))  # runs at once
    timer.schedule(now + 0.5, done.set)
    cancelled.cancel()
    cancelled.cancel()  # idempotent
    assert done.wait(5)
    assert fired == ["overdue", "early", "later"]
    assert len(timer) == 0
    timer.close()
    with pytest.raises(BatcherClosed):
        timer.schedule(now, done.set)


def test_deadline_timer_sweeps_cancelled_entries() -> None:
    """Answered requests cancel their entries: the heap must not keep them until their instant."""
    timer = DeadlineTimer()
    far = time.perf_counter() + 60
    handles = [timer.schedule(far, lambda: None) for _ in range(200)]
    for handle in handles[:150]:
        handle.cancel()
    assert len(timer) == 50
    assert len(timer._heap) < 150  # swept once tombstones were most of the heap
    timer.close()
    assert len(timer) == 0
