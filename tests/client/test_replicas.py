"""The client's replica bookkeeping (no processes): keys, picking the fewest outstanding,
quarantine after an unanswered query, tokens going away, deliveries."""

from __future__ import annotations

import gc

from sqpd.client.replicas import (
    Delivery,
    ReplicaSet,
    delivery_of,
    operation_key,
    record_delivery,
    replica_of,
    token_key,
    tokens_key,
)


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def answered_picks(replicas: ReplicaSet, count: int) -> list[str]:
    """``count`` picks in turn, each settled as answered."""
    chosen = []
    for _ in range(count):
        replica = replicas.pick()
        assert replica is not None
        replicas.settle(replica, answered=True)
        chosen.append(replica)
    return chosen


def test_keys_round_trip() -> None:
    assert token_key("sqpd/v1", "r-1") == "sqpd/v1/replica/r-1"
    assert operation_key("sqpd/v1", "r-1", "predict") == "sqpd/v1/replica/r-1/predict"
    assert replica_of(token_key("sqpd/v1", "r-1"), "sqpd/v1") == "r-1"
    assert replica_of("sqpd/v1/replica/r-1/predict", "sqpd/v1") is None
    assert replica_of("other/replica/r-1", "sqpd/v1") is None
    assert tokens_key("sqpd/v1") == "sqpd/v1/replica/*"


def test_no_replica_no_pick() -> None:
    assert ReplicaSet().pick() is None


def test_pick_prefers_fewest_outstanding_and_takes_turns_on_ties() -> None:
    replicas = ReplicaSet()
    replicas.alive("a")
    replicas.alive("b")
    first, second = replicas.pick(), replicas.pick()
    assert {first, second} == {"a", "b"}  # a tie goes to the other one in turn
    assert first is not None
    replicas.settle(first, answered=True)
    assert replicas.pick() == first  # the other still has one outstanding
    stats = replicas.metrics().replicas
    assert (stats[first].sent, stats[first].answered, stats[first].outstanding) == (2, 1, 1)


def test_turns_spread_sequential_requests() -> None:
    replicas = ReplicaSet()
    for name in ("a", "b", "c"):
        replicas.alive(name)
    chosen = answered_picks(replicas, 30)
    assert {name: chosen.count(name) for name in "abc"} == {"a": 10, "b": 10, "c": 10}


def test_an_unanswered_replica_is_quarantined_while_another_lives() -> None:
    clock = Clock()
    replicas = ReplicaSet(quarantine_s=3.0, clock=clock)
    replicas.alive("a")
    replicas.alive("b")
    replicas.pick()  # a or b: settle "a" unanswered regardless of which was counted
    replicas.settle("a", answered=False)
    assert set(answered_picks(replicas, 6)) == {"b"}
    clock.now += 3.1
    assert set(answered_picks(replicas, 6)) == {"a", "b"}
    assert replicas.metrics().replicas["a"].unanswered == 1


def test_a_quarantined_replica_still_serves_when_alone() -> None:
    replicas = ReplicaSet(quarantine_s=3.0, clock=Clock())
    replicas.alive("a")
    replicas.settle("a", answered=False)
    assert replicas.pick() == "a"


def test_gone_replicas_are_not_picked_and_come_back() -> None:
    replicas = ReplicaSet()
    replicas.alive("a")
    replicas.alive("b")
    replicas.gone("a")
    assert replicas.live() == ["b"]
    assert {replicas.pick() for _ in range(4)} == {"b"}
    assert replicas.pick(exclude=frozenset({"b"})) is None
    replicas.alive("a")
    assert replicas.live() == ["a", "b"]
    assert replicas.metrics().replicas["a"].alive


def test_delivery_lives_as_long_as_its_answer() -> None:
    class Answer:
        pass

    answer = Answer()
    delivery = Delivery("b", "sqpd/v1/replica/b/predict", 2, ("a",))
    record_delivery(answer, delivery)
    assert delivery_of(answer) == delivery
    assert delivery.retried
    assert delivery_of(Answer()) is None
    del answer
    gc.collect()
    from sqpd.client import replicas as module

    assert all(d is not delivery for d in module._DELIVERIES.values())
