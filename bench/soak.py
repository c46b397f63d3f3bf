"""Soak test of the service: a long mixed load at high concurrency, with memory and probes watched.

Run: ``python bench/soak.py --seconds 600`` (the issue's 10-minute soak; ``--quick``: 20 s, to
see that it works). Starts the service on the bundled models in a spawned process
(``tests.service.helpers.ServiceProcess``: uvicorn + Zenoh, peer mode on loopback, 1 torch
thread, a bearer token, ``max_delay_ms=2``) and drives it from ``--concurrency`` (64) client
threads in a closed loop, each request drawn from a seeded mix (``--seed``) and sent over HTTP
(msgpack) or a Zenoh query, alternately:

- GT path (``predict`` of 4 non-penetrating objects, ``repulse`` of 4 penetrating ones): 200;
- R path (``predict`` of a 2048-point cloud of 4 objects: the ``data/push`` test split's camera
  clouds when present, else synthetic box clouds, as ``bench/service.py``): 200;
- hostile: every case of ``tests.service.hostile.HOSTILE`` (its 4xx), a request without the
  token (401), an undecodable body (400) and, over HTTP, a body over the cap (413);
- with ``--fresh F`` (default 0), a share F of GT ``predict`` requests whose 4 objects have
  shapes never sent before (a new seed per request), as a robot's measured sizes are: the
  surface stage keeps the compact samples of up to 2048 shapes (``refinement_kernel._Library``,
  ~16–50 kB each since session 7, ~0.4 MB before), so such traffic grows resident memory until
  that cache starts afresh.

Every answer is checked against the status its request must get. Reports the answers by kind
and status, the 5xx count, the unexpected statuses, latency per kind, ``/readyz`` probe times
(one probe every 0.5 s from a process of its own, so that the 64 client threads do not delay
it), and the service's resident memory (``VmRSS`` in ``/proc``) after the
warm-up (``--warmup`` seconds of the same load, not counted) and at the end, and its growth:
the median of the samples of the run's last quarter over the median of its first quarter (one
sample is noisy: a batch of large requests in flight holds tens of MiB for a moment). The
issue's bar: no 5xx, growth < 5 % over 10 minutes at concurrency 64. The client threads share
the machine's cores with the service; the load average (``os.getloadavg``) is printed.
"""

from __future__ import annotations

import argparse
import datetime
import itertools
import math
import multiprocessing as mp
import os
import platform
import random
import statistics
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: make ``bench`` and ``tests`` importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import httpx
from pydantic import SecretStr

from bench.service import DATA, r_scenes
from sqpd.client import codec
from sqpd.service.settings import Settings
from tests.service.helpers import ServiceProcess, free_port, scene_objects, zenoh_session
from tests.service.hostile import HOSTILE, PUSH, TOKEN

#: Share of each kind in the mix (GT, R path, hostile); ``--fresh`` takes its share from GT.
MIX = {"gt": 0.6, "r": 0.15, "hostile": 0.25}
FRESH_SEEDS = 10**6  # seeds of the fresh shapes start here
SCENES = 16  # distinct bodies per GT operation
R_SCENES = 8
MAX_BODY_BYTES = 2 * 1024 * 1024
PROBE_EVERY_S = 0.5


@dataclass(frozen=True)
class Request:
    """One request of the mix: kind, name, operation, encoded body, the status it must get,
    whether it carries the token, and whether it may go over Zenoh."""

    kind: str
    name: str
    operation: str
    body: bytes
    expected: int
    token: bool = True
    zenoh: bool = True
    fresh: bool = False  # ``body`` is unused: a scene of new shapes is made per request


def requests(data: Path) -> dict[str, list[Request]]:
    """The mix's requests by kind."""

    def enc(body: Any) -> bytes:
        return codec.encode(body, codec.MSGPACK)

    gt = [
        Request("gt", "predict", "predict",
                enc({"objects": scene_objects(4, seed=200 + i, penetrating=False),
                     "push": PUSH}), 200)
        for i in range(SCENES)
    ] + [
        Request("gt", "repulse", "repulse", enc({"objects": scene_objects(4, seed=100 + i)}), 200)
        for i in range(SCENES)
    ]  # fmt: skip
    clouds, _ = r_scenes(data, R_SCENES)
    r = [Request("r", "predict-r", "predict", enc(body), 200) for body in clouds]
    hostile = [Request("hostile", c.name, c.operation, enc(c.body), c.status) for c in HOSTILE]
    small = enc({"objects": scene_objects(2, seed=1)})
    hostile += [
        Request("hostile", "no_token", "repulse", small, 401, token=False),
        Request("hostile", "undecodable", "repulse", b"\xc1\xff\x00", 400),
        Request("hostile", "over_the_cap", "repulse", b"\x00" * (MAX_BODY_BYTES + 1), 413,
                zenoh=False),
    ]  # fmt: skip
    fresh = [Request("fresh", "predict-fresh", "predict", b"", 200, fresh=True)]
    return {"gt": gt, "r": r, "hostile": hostile, "fresh": fresh}


_FRESH = itertools.count(FRESH_SEEDS)


def body_of(request: Request) -> bytes:
    """The bytes to send: the request's body, or a scene of new shapes for a fresh one."""
    if not request.fresh:
        return request.body
    scene = {"objects": scene_objects(4, seed=next(_FRESH), penetrating=False), "push": PUSH}
    return codec.encode(scene, codec.MSGPACK)


@dataclass
class Tally:
    """What the load saw (shared by the client threads, under ``lock``)."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    statuses: Counter[tuple[str, str, int]] = field(default_factory=Counter)  # kind, transport
    unexpected: Counter[tuple[str, int, int]] = field(default_factory=Counter)  # name, want, got
    latencies: dict[str, list[float]] = field(default_factory=dict)
    failures: Counter[str] = field(default_factory=Counter)  # client-side exceptions

    def add(self, request: Request, transport: str, status: int, ms: float) -> None:
        with self.lock:
            self.statuses[(request.kind, transport, status)] += 1
            self.latencies.setdefault(request.kind, []).append(ms)
            if status != request.expected:
                self.unexpected[(request.name, request.expected, status)] += 1


Send = Callable[[Request], int]


def http_sender(url: str) -> Callable[[], Send]:
    def make() -> Send:
        client = httpx.Client(timeout=120.0)

        def send(request: Request) -> int:
            headers = {"content-type": codec.MSGPACK, "accept": codec.MSGPACK}
            if request.token:
                headers["authorization"] = f"Bearer {TOKEN}"
            response = client.post(
                f"{url}/v1/{request.operation}", content=body_of(request), headers=headers
            )
            return response.status_code

        return send

    return make


def zenoh_sender(session: Any) -> Send:
    def send(request: Request) -> int:
        replies = list(
            session.get(
                f"sqpd/v1/{request.operation}",
                payload=body_of(request),
                timeout=120.0,
                attachment=TOKEN if request.token else None,
            )
        )
        if len(replies) != 1:
            return 0  # no answer (counted as unexpected)
        if replies[0].ok is not None:
            return 200
        body = codec.decode(replies[0].err.payload.to_bytes())
        return int(body["error"]["status"])

    return send


def rss(pid: int) -> int:
    """Resident bytes of process ``pid`` (``VmRSS`` of ``/proc/<pid>/status``, Linux)."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError(f"no VmRSS for process {pid}")


@dataclass
class Watch:
    """Probe latencies and memory samples taken while the load runs."""

    probe_ms: list[float] = field(default_factory=list)
    probe_failures: Counter[int] = field(default_factory=Counter)
    memory: list[tuple[float, int]] = field(default_factory=list)  # (seconds, bytes)


def watch(url: str, pid: int, started: Any, stop: Any, results: Any) -> None:
    """Process target (spawn): set ``started``, then probe ``/readyz`` and sample the service's
    memory every :data:`PROBE_EVERY_S` until ``stop`` is set; put a :class:`Watch` on
    ``results``."""
    out, begun = Watch(), time.perf_counter()
    with httpx.Client(timeout=10.0) as client:
        started.set()
        while not stop.is_set():
            asked = time.perf_counter()
            try:
                status = client.get(f"{url}/readyz").status_code
            except httpx.HTTPError:
                status = 0
            out.probe_ms.append(1e3 * (time.perf_counter() - asked))
            if status != 200:
                out.probe_failures[status] += 1
            out.memory.append((time.perf_counter() - begun, rss(pid)))
            stop.wait(PROBE_EVERY_S)
    results.put(out)


def drive(
    mix: dict[str, list[Request]],
    shares: dict[str, float],
    senders: tuple[Callable[[], Send], Send],
    concurrency: int,
    seconds: float,
    seed: int,
    tally: Tally | None,
) -> None:
    """``concurrency`` threads sending back to back for ``seconds`` (``tally`` None: not
    counted, the warm-up)."""
    make_http, zenoh_send = senders
    kinds = [kind for kind, share in shares.items() if share > 0]
    weights = [shares[kind] for kind in kinds]
    stop_at = time.perf_counter() + seconds

    def worker(index: int) -> None:
        rng = random.Random(seed * 1000 + index)
        http_send = make_http()
        n = 0
        while time.perf_counter() < stop_at:
            # Each kind once first, so that a short run (the test's) sees every kind.
            kind = kinds[n] if n < len(kinds) else rng.choices(kinds, weights)[0]
            request = rng.choice(mix[kind])
            over_zenoh = request.zenoh and (index + n) % 2 == 1
            n += 1
            asked = time.perf_counter()
            try:
                status = (zenoh_send if over_zenoh else http_send)(request)
            except Exception as exc:  # a transport failure is a result, not a crash
                if tally is not None:
                    with tally.lock:
                        tally.failures[type(exc).__name__] += 1
                continue
            if tally is not None:
                ms = 1e3 * (time.perf_counter() - asked)
                tally.add(request, "zenoh" if over_zenoh else "http", status, ms)

    with ThreadPoolExecutor(concurrency) as pool:
        list(pool.map(worker, range(concurrency)))


def _pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))] if ordered else 0.0


def _over_time(memory: list[tuple[float, int]]) -> str:
    """'0 s 610, 15 s 640, …' MiB: the samples nearest 0, 1/4, 1/2, 3/4 and the end of the run."""
    if not memory:
        return "no samples"
    picks = dict.fromkeys(memory[round(q * (len(memory) - 1))] for q in (0, 0.25, 0.5, 0.75, 1))
    return ", ".join(f"{t:.0f} s {b / 2**20:.0f}" for t, b in picks) + " MiB"


def _growth(memory: list[tuple[float, int]]) -> float:
    """Percent growth of resident memory: the median sample of the last quarter of the run
    over the median of the first quarter (NaN without enough samples)."""
    if len(memory) < 4:
        return math.nan
    quarter = len(memory) // 4
    first = statistics.median(b for _, b in memory[:quarter])
    last = statistics.median(b for _, b in memory[-quarter:])
    return 100.0 * (last - first) / first


def report(tally: Tally, probes: Watch, seconds: float, warm_rss: int, end_rss: int) -> str:
    total = sum(tally.statuses.values())
    five = sum(n for (_, _, status), n in tally.statuses.items() if status >= 500)
    lines = ["| kind | transport | status | answers |", "|---|---|---|---|"]
    for (kind, transport, status), n in sorted(tally.statuses.items()):
        lines.append(f"| {kind} | {transport} | {status} | {n} |")
    lines += ["", "| kind | answers | p50 ms | p99 ms |", "|---|---|---|---|"]
    for kind, values in sorted(tally.latencies.items()):
        lines.append(
            f"| {kind} | {len(values)} | {statistics.median(values):.0f} "
            f"| {_pct(values, 0.99):.0f} |"
        )
    unexpected = sum(tally.unexpected.values())
    lines += ["", f"Unexpected statuses: {unexpected}"]
    for (name, want, got), n in sorted(tally.unexpected.items()):
        lines.append(f"- {name}: wanted {want}, got {got} ({n}×)")
    failures = ", ".join(f"{k} {n}" for k, n in sorted(tally.failures.items())) or "none"
    growth = _growth(probes.memory)
    peak = max(b for _, b in probes.memory) if probes.memory else end_rss
    probe_fail = ", ".join(f"{s}: {n}" for s, n in sorted(probes.probe_failures.items()))
    lines += [
        "",
        "| measure | value |",
        "|---|---|",
        f"| answers | {total} ({total / seconds:.1f}/s) |",
        f"| 5xx answers | {five} |",
        f"| client-side failures (no answer) | {failures} |",
        f"| /readyz probes | {len(probes.probe_ms)}, p50 {statistics.median(probes.probe_ms):.1f} "
        f"ms, max {max(probes.probe_ms):.0f} ms, not 200: {probe_fail or 'none'} |"
        if probes.probe_ms else "| /readyz probes | none |",
        f"| resident memory after the warm-up | {warm_rss / 2**20:.0f} MiB |",
        f"| resident memory at the end | {end_rss / 2**20:.0f} MiB (peak {peak / 2**20:.0f} MiB) |",
        f"| growth (median of the last quarter's samples / the first quarter's) | "
        f"{growth:+.2f} % |",
        f"| resident memory over the run | {_over_time(probes.memory)} |",
    ]  # fmt: skip
    met = five == 0 and growth < 5.0
    lines += ["", f"Bar (no 5xx, growth < 5 %): {'met' if met else 'NOT met'}"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=600.0, help="measured load, seconds")
    parser.add_argument("--warmup", type=float, default=30.0, help="unmeasured load first, s")
    parser.add_argument("--concurrency", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--data", type=Path, default=DATA, help="dataset of the R-path clouds")
    parser.add_argument(
        "--fresh", type=float, default=0.0, help="share of GT predicts with never-seen shapes"
    )
    parser.add_argument("--quick", action="store_true", help="20 s after a 10 s warm-up")
    args = parser.parse_args(argv)
    seconds, warmup = (20.0, 10.0) if args.quick else (args.seconds, args.warmup)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if not 0.0 <= args.fresh <= MIX["gt"]:
        parser.error(f"--fresh must lie in [0, {MIX['gt']}]")
    mix = requests(args.data)
    shares = {**MIX, "gt": MIX["gt"] - args.fresh, "fresh": args.fresh}
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = Settings(
        port=free_port(),
        zenoh_listen=[endpoint],
        auth_token=SecretStr(TOKEN),
        max_delay_ms=2.0,
        max_body_bytes=MAX_BODY_BYTES,
    )
    started_at = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    load_before = os.getloadavg()
    service = ServiceProcess(settings).start()
    session = None
    try:
        service.wait()
        pid = service.process.pid
        assert pid is not None
        session = zenoh_session("peer", [endpoint])
        senders = (http_sender(service.url), zenoh_sender(session))
        drive(mix, shares, senders, args.concurrency, warmup, args.seed + 1, None)
        warm_rss = rss(pid)
        ctx = mp.get_context("spawn")
        tally, started, stop, results = Tally(), ctx.Event(), ctx.Event(), ctx.Queue()
        watcher = ctx.Process(
            target=watch, args=(service.url, pid, started, stop, results), daemon=True
        )
        watcher.start()
        if not started.wait(120):
            raise RuntimeError("the probing process did not start")
        begun = time.perf_counter()
        drive(mix, shares, senders, args.concurrency, seconds, args.seed, tally)
        measured = time.perf_counter() - begun
        stop.set()
        probes: Watch = results.get(timeout=60)
        watcher.join(10)
        end_rss = rss(pid)
        alive = httpx.get(f"{service.url}/readyz", timeout=5).status_code
    finally:
        if session is not None:
            session.close()
        service.stop()
    load_after = os.getloadavg()
    print(f"# Soak: {seconds:g} s at concurrency {args.concurrency} (after {warmup:g} s warm-up)")
    print()
    print(
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores; started "
        f"{started_at}; load average before {load_before[0]:.2f} {load_before[1]:.2f} "
        f"{load_before[2]:.2f}, after {load_after[0]:.2f} {load_after[1]:.2f} "
        f"{load_after[2]:.2f}; mix {shares}, HTTP msgpack and Zenoh alternately; seed {args.seed}"
    )
    print()
    print(report(tally, probes, measured, warm_rss, end_rss))
    print(f"\n/readyz after the soak: {alive}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
