"""Replicas behind a Zenoh router mesh, with real processes on loopback: two ``sqpd router``
processes meshed, two ``sqpd serve --replica-id`` processes on the bundled models, and the
SDK's :class:`ZenohClient` under load from threads of the test.

The tests share one mesh and run in file order; each leaves two live replicas behind, except
the last (it kills one). Replica ``a`` reaches the mesh through router 1 first, ``b`` through
router 2 first; the client through router 1.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

from sqpd.client import RetryPolicy
from sqpd.client.replicas import delivery_of
from sqpd.client.schema import PredictResponse
from sqpd.client.zenoh_client import ZenohClient
from tests.service.helpers import free_port, metric, scene_objects, wait_ready
from tests.service.hostile import PUSH

pytestmark = pytest.mark.slow

SRC = str(Path(__file__).resolve().parents[2] / "src")
#: A client's query deadline here: a stopped replica costs a request at most this, then failover.
QUERY_TIMEOUT_S = 2.5


def _sqpd(*args: str) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONPATH": SRC, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "sqpd.service.cli", *args],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


@dataclass
class Replica:
    name: str
    process: subprocess.Popen[bytes]
    url: str

    def zenoh_answered(self) -> float:
        """Zenoh queries this replica answered with 200, from its own /metrics."""
        text = httpx.get(f"{self.url}/metrics", timeout=5).text
        return sum(
            metric(text, "sqpd_requests_total", f'operation="{op}",status="200",transport="zenoh"')
            for op in ("predict", "repulse", "recognize", "rollout")
        )


@dataclass
class Mesh:
    routers: list[str]
    router_processes: list[subprocess.Popen[bytes]]
    replicas: dict[str, Replica]
    client: ZenohClient


def _wait(condition: Callable[[], bool], timeout: float, what: str) -> float:
    start = time.monotonic()
    while not condition():
        if time.monotonic() - start > timeout:
            raise TimeoutError(f"{what} not within {timeout} s")
        time.sleep(0.05)
    return time.monotonic() - start


@pytest.fixture(scope="module")
def mesh() -> Iterator[Mesh]:
    routers = [f"tcp/127.0.0.1:{free_port()}" for _ in range(2)]
    processes = [_sqpd("router", "--listen", routers[0])]
    processes.append(_sqpd("router", "--listen", routers[1], "--connect", routers[0]))
    replicas: dict[str, Replica] = {}
    client = None
    try:
        time.sleep(0.5)  # client-mode sessions fail at once without a router
        for name, order in (("a", routers), ("b", routers[::-1])):
            port = free_port()
            connect = [arg for r in order for arg in ("--zenoh-connect", r)]
            process = _sqpd("serve", "--replica-id", name, "--port", str(port), "--zenoh-mode",
                            "client", *connect, "--log-level", "warning")  # fmt: skip
            replicas[name] = Replica(name, process, f"http://127.0.0.1:{port}")
        for replica in replicas.values():
            wait_ready(replica.url, timeout=180, process=_Alive(replica.process))
        client = ZenohClient(routers, mode="client", timeout=QUERY_TIMEOUT_S,
                             retry=RetryPolicy(attempts=8, max_delay=1.0, seed=0))  # fmt: skip
        live = client.replicas.live
        _wait(lambda: live() == ["a", "b"], 20, "both replica tokens")
        yield Mesh(routers, processes, replicas, client)
    finally:
        if client is not None:
            client.close()
        for process in [r.process for r in replicas.values()] + processes:
            if process.poll() is None:
                os.kill(process.pid, signal.SIGCONT)
                process.terminate()
        for process in [r.process for r in replicas.values()] + processes:
            try:
                process.wait(10)
            except subprocess.TimeoutExpired:  # pragma: no cover
                process.kill()


class _Alive:
    """``wait_ready``'s process protocol over a Popen."""

    def __init__(self, process: subprocess.Popen[bytes]) -> None:
        self.process = process

    def is_alive(self) -> bool:
        return self.process.poll() is None

    @property
    def exitcode(self) -> int | None:
        return self.process.returncode


@dataclass
class Load:
    """``threads`` threads sending GT predictions through ``client`` until stopped; every
    answer and every error is kept with its send time."""

    client: ZenohClient
    threads: int = 4
    answers: list[tuple[float, PredictResponse]] = field(default_factory=list)
    errors: list[tuple[float, float, BaseException]] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)
    _workers: list[threading.Thread] = field(default_factory=list)

    def _run(self, seed: int) -> None:
        objects = scene_objects(3, seed)
        while not self._stop.is_set():
            sent = time.monotonic()
            try:
                answer = self.client.predict(objects=objects, push=PUSH)
            except Exception as exc:
                self.errors.append((sent, time.monotonic() - sent, exc))
            else:
                self.answers.append((sent, answer))

    def __enter__(self) -> Load:
        self._workers = [threading.Thread(target=self._run, args=(i,)) for i in range(self.threads)]
        for worker in self._workers:
            worker.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        for worker in self._workers:
            worker.join(30)

    def answered_by(self, since: float = 0.0, until: float = float("inf")) -> dict[str | None, int]:
        """Answers per replica, of the requests sent in [since, until)."""
        counts: dict[str | None, int] = {}
        for sent, answer in list(self.answers):
            if since <= sent < until:
                delivery = delivery_of(answer)
                assert delivery is not None
                counts[delivery.replica] = counts.get(delivery.replica, 0) + 1
        return counts


def _sent(mesh: Mesh, name: str) -> int:
    return mesh.client.metrics.replicas[name].sent


def _both_live(mesh: Mesh) -> None:
    _wait(lambda: mesh.client.replicas.live() == ["a", "b"], 20, "both replicas live again")


def test_both_replicas_receive_a_share(mesh: Mesh) -> None:
    before = {n: r.zenoh_answered() for n, r in mesh.replicas.items()}
    with Load(mesh.client) as load:
        _wait(lambda: len(load.answers) >= 80, 60, "80 answers")
    assert not load.errors
    by = load.answered_by()
    assert set(by) == {"a", "b"}, by
    assert min(by.values()) >= 0.1 * sum(by.values()), by  # fewest outstanding, not turns
    served = {n: r.zenoh_answered() - before[n] for n, r in mesh.replicas.items()}
    assert all(served[n] >= by[n] for n in ("a", "b")), (served, by)  # the replicas agree


def test_a_stopped_replica_stops_receiving_within_3_s(mesh: Mesh) -> None:
    stopped = mesh.replicas["a"].process
    with Load(mesh.client) as load:
        _wait(lambda: len(load.answers) >= 20, 60, "20 answers")
        os.kill(stopped.pid, signal.SIGSTOP)
        t_stop = time.monotonic()
        try:
            time.sleep(3.0)
            sent_at_3s = _sent(mesh, "a")
            time.sleep(2.0)
            sent_at_5s = _sent(mesh, "a")
        finally:
            t_resume = time.monotonic()
            os.kill(stopped.pid, signal.SIGCONT)
    assert not load.errors, load.errors[:3]
    assert sent_at_5s == sent_at_3s, "the stopped replica still got queries 3 s on"
    assert mesh.client.metrics.failovers >= 1  # queries in flight to it moved on
    # Requests sent after SIGCONT may go to "a" again, rightly; the window ends before it.
    late = load.answered_by(since=t_stop + QUERY_TIMEOUT_S, until=t_resume)
    assert set(late) == {"b"}, late  # only replicas that answered are counted
    _both_live(mesh)


def test_killing_a_router_loses_no_request(mesh: Mesh) -> None:
    failed = mesh.client.metrics.failed
    with Load(mesh.client) as load:
        _wait(lambda: len(load.answers) >= 20, 60, "20 answers")
        mesh.router_processes[0].kill()
        t_kill = time.monotonic()
        mesh.router_processes[0].wait(10)
        _wait(lambda: sum(load.answered_by(since=t_kill + 1.0).values()) >= 40, 60,
              "40 answers after the router died")  # fmt: skip
    assert not load.errors, (t_kill, load.errors[:3], mesh.client.metrics)
    assert mesh.client.metrics.failed == failed
    _both_live(mesh)


def test_killing_a_replica_under_load_fails_no_request(mesh: Mesh) -> None:
    killed = mesh.replicas["b"].process
    failed = mesh.client.metrics.failed
    with Load(mesh.client) as load:
        _wait(lambda: len(load.answers) >= 20, 60, "20 answers")
        killed.kill()
        t_kill = time.monotonic()
        killed.wait(10)
        _wait(lambda: sum(load.answered_by(since=t_kill + 1.0).values()) >= 40, 60,
              "40 answers from 1 s after the kill")  # fmt: skip
    assert not load.errors, load.errors[:3]
    assert mesh.client.metrics.failed == failed
    late = load.answered_by(since=t_kill + 1.0)
    assert set(late) == {"a"}, late
    _wait(lambda: mesh.client.replicas.live() == ["a"], 5, "b's token gone")
