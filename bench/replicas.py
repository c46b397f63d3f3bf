"""R-path throughput with 1, 2, ... replicas behind a Zenoh router, through the SDK.

Run: ``python bench/service.py --replicas 1,2 [--quick]`` (or ``python bench/replicas.py``).
For each replica count N: one ``sqpd router`` process, N ``sqpd serve --replica-id rK
--zenoh-mode client`` processes on the bundled models (one torch and one numba thread each,
batching delay 2 ms), and :class:`~sqpd.client.zenoh_client.ZenohClient` threads in this
process sending R-path predictions (2048-point clouds of 4 objects, repulsion on, the default
segmenter; the clouds of ``bench/service.py``'s R-path cells) to the replica with the fewest
outstanding requests.

Prints a table: answers/s, p50/p99 latency, errors, failovers, the share of each replica, and
the CPU (in cores) of the client (this process), of the router, of the replicas, and of other
processes (/proc/stat); then the throughput of each N against N = 1 (the baseline, run in the
same process). The client's CPU is part of the result: it shares the cores with the replicas.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: make ``bench`` and ``tests`` importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import httpx

from bench.service import DATA, R_OBJECTS, R_POINTS, SCENES, LoadMeter, fmt, r_scenes, run_cell
from sqpd.client import RetryPolicy
from sqpd.client.replicas import delivery_of
from sqpd.client.zenoh_client import ZenohClient
from tests.service.helpers import free_port

SRC = Path(__file__).resolve().parent.parent / "src"
#: Client threads per replica: enough to keep each replica's batcher fed.
THREADS_PER_REPLICA = 4
TARGET_RATIO = 1.5


def _sqpd(*args: str) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONPATH": str(SRC), "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "sqpd.service.cli", *args], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip


def _cpu_seconds(pids: list[int]) -> float:
    total = 0.0
    hz = os.sysconf("SC_CLK_TCK")
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                parts = f.read().rsplit(")", 1)[1].split()
            total += (int(parts[11]) + int(parts[12])) / hz
        except (FileNotFoundError, IndexError, ValueError):
            pass
    return total


@dataclass
class Row:
    replicas: int
    threads: int
    latencies_ms: list[float]
    errors: int
    seconds: float
    failovers: int
    shares: dict[str, int]
    client_cores: float
    router_cores: float
    replica_cores: float
    other_load: float

    @property
    def throughput(self) -> float:
        return len(self.latencies_ms) / self.seconds if self.seconds > 0 else 0.0


class Fleet:
    """A router and ``count`` replicas as processes; ``stop()`` ends them."""

    def __init__(self, count: int) -> None:
        self.router = f"tcp/127.0.0.1:{free_port()}"
        self.router_process = _sqpd("router", "--listen", self.router, "--log-level", "warning")
        time.sleep(0.5)  # client-mode sessions fail at once without a router
        self.urls = []
        self.processes = []
        for k in range(count):
            port = free_port()
            self.processes.append(
                _sqpd("serve", "--replica-id", f"r{k}", "--port", str(port), "--zenoh-mode",
                      "client", "--zenoh-connect", self.router, "--torch-threads", "1",
                      "--max-delay-ms", "2", "--log-level", "warning")
            )  # fmt: skip
            self.urls.append(f"http://127.0.0.1:{port}")

    def wait(self, timeout: float = 300.0) -> None:
        deadline = time.monotonic() + timeout
        for url, process in zip(self.urls, self.processes, strict=True):
            while True:
                if process.poll() is not None:
                    raise RuntimeError(f"replica at {url} exited with {process.returncode}")
                try:
                    if httpx.get(f"{url}/readyz", timeout=1.0).status_code == 200:
                        break
                except httpx.HTTPError:
                    pass
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{url} not ready within {timeout} s")
                time.sleep(0.2)

    def stop(self) -> None:
        for process in [*self.processes, self.router_process]:
            process.terminate()
        for process in [*self.processes, self.router_process]:
            try:
                process.wait(10)
            except subprocess.TimeoutExpired:
                process.kill()


def measure(count: int, scenes: list[dict[str, Any]], seconds: float) -> Row:
    """One row: ``count`` replicas driven by ``THREADS_PER_REPLICA × count`` SDK threads."""
    fleet = Fleet(count)
    try:
        fleet.wait()
        with ZenohClient([fleet.router], mode="client", timeout=60.0, validate=False,
                         retry=RetryPolicy(seed=0)) as client:  # fmt: skip
            deadline = time.monotonic() + 30
            while len(client.replicas.live()) < count:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{count} replica tokens not seen within 30 s")
                time.sleep(0.05)
            shares: dict[str, int] = {}

            def make() -> Callable[[int], tuple[str | None, int, int]]:
                def call(i: int) -> tuple[str | None, int, int]:
                    try:
                        answer = client.predict(scenes[i % len(scenes)])
                    except Exception as e:
                        return type(e).__name__, 0, 0
                    delivery = delivery_of(answer)
                    name = delivery.replica if delivery is not None else None
                    shares[str(name)] = shares.get(str(name), 0) + 1
                    return None, answer.batch_size, len(answer.objects)

                return call

            own = [os.getpid()]
            replica_pids = [p.pid for p in fleet.processes]
            router_pids = [fleet.router_process.pid]
            meter = LoadMeter([*own, *replica_pids, *router_pids])
            threads = THREADS_PER_REPLICA * count
            run_cell(make, threads, 0.0, warm=1)  # warm-up: every thread's first answer
            shares.clear()
            failovers = client.metrics.failovers
            before = [_cpu_seconds(p) for p in (own, router_pids, replica_pids)]
            meter.start()
            latencies, _batches, _objects, errors, wall = run_cell(make, threads, seconds, 0)
            other = meter.stop()
            after = [_cpu_seconds(p) for p in (own, router_pids, replica_pids)]
            client_c, router_c, replica_c = (
                (b - a) / wall for a, b in zip(before, after, strict=True)
            )
            return Row(count, threads, latencies, errors.total(), wall,
                       client.metrics.failovers - failovers, dict(shares), client_c, router_c,
                       replica_c, other)  # fmt: skip
    finally:
        fleet.stop()


def table(rows: list[Row]) -> str:
    lines = [
        "| replicas | client threads | answers/s | vs 1 replica | p50 ms | p99 ms | answers "
        "| errors | failovers | share per replica | client CPU (cores) | router CPU "
        "| replicas CPU | other load |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    base = rows[0].throughput if rows and rows[0].replicas == 1 else float("nan")
    for r in rows:
        ordered = sorted(r.latencies_ms)
        p50 = statistics.median(ordered) if ordered else float("nan")
        p99 = ordered[min(len(ordered) - 1, round(0.99 * (len(ordered) - 1)))] if ordered else p50
        total = max(1, sum(r.shares.values()))
        share = ", ".join(f"{k} {100 * v / total:.0f} %" for k, v in sorted(r.shares.items()))
        lines.append(
            f"| {r.replicas} | {r.threads} | {fmt(r.throughput)} | {fmt(r.throughput / base)}× "
            f"| {fmt(p50)} | {fmt(p99)} | {len(r.latencies_ms)} | {r.errors} | {r.failovers} "
            f"| {share} | {fmt(r.client_cores)} | {fmt(r.router_cores)} "
            f"| {fmt(r.replica_cores)} | {fmt(r.other_load)} |"
        )
    return "\n".join(lines)


def run(counts: list[int], seconds: float, data: Path = DATA) -> int:
    """Measure every replica count in ``counts`` (1 first: the baseline) and print the table."""
    counts = sorted(set(counts) | {1})
    scenes, source = r_scenes(data, SCENES)
    print("# Replicas: R-path throughput behind a Zenoh router\n")
    print(f"- machine: {os.cpu_count()} CPU cores; load average {os.getloadavg()} at the start")
    print(f"- {seconds:g} s per row after a warm-up of one answer per client thread; "
          f"{THREADS_PER_REPLICA} SDK threads per replica (closed loop), "
          "one `sqpd router`, replicas with 1 torch and 1 numba thread each, "
          "max_delay_ms 2")  # fmt: skip
    print(f"- requests: `/v1/predict` R path ({R_POINTS} points, {R_OBJECTS} objects, "
          f"repulsion, default segmenter); clouds: {source}\n")  # fmt: skip
    rows = []
    for count in counts:
        row = measure(count, scenes, seconds)
        rows.append(row)
        print(f"<!-- {count} replicas: {row.throughput:.1f}/s, {row.errors} errors -->",
              flush=True)  # fmt: skip
    print(table(rows))
    two = [r for r in rows if r.replicas == 2]
    if two:
        ratio = two[0].throughput / rows[0].throughput
        met = "yes" if ratio >= TARGET_RATIO else "no"
        print(f"\nTarget: 2 replicas ≥ {TARGET_RATIO}× one: {ratio:.2f}× ({met}). The "
              "client's own CPU is in the table: it shares the cores with them.")  # fmt: skip
    print(f"\n(load average at the end: {os.getloadavg()})")
    return 0


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--replicas", default="1,2", help="replica counts, comma-separated")
    parser.add_argument("--seconds", type=float, default=20.0, help="seconds per row")
    parser.add_argument("--quick", action="store_true", help="5 s per row")
    parser.add_argument("--data", type=Path, default=DATA, help="dataset of the R-path clouds")
    a = parser.parse_args()
    counts = [int(x) for x in a.replicas.split(",")]
    raise SystemExit(run(counts, 5.0 if a.quick else a.seconds, a.data))
