"""Where a GT predict request's time goes outside the model call, per transport: timestamps
along the path of each request.

Run: ``python bench/service_trace.py [--requests 400] [--no-trace]``. Starts the service in a
spawned process as ``bench/service.py`` does (uvicorn + Zenoh peer on loopback, 1 torch thread,
``max_delay_ms`` 0, bundled models) with stamps patched onto its request path (in the spawned
process only: ``time.perf_counter`` is one clock for both processes), then sends ``--requests``
GT predictions one at a time (concurrency 1, after 20 not counted) over HTTP-JSON, HTTP-msgpack
and Zenoh from this process, the pre-encoded bodies of ``bench/service.py``.

Prints per transport: end to end, ``timing_ms`` compute and queue and the rest (p50, as in
``bench/service.py``); then the p50 of each step between consecutive stamps (a stamp is
taken at its first occurrence after the previous one; one missing from a request joins its
neighbours into one step); then CPU per request (/proc): the whole service,
its model calls (the batcher thread's ``time.thread_time``), its event-loop thread (HTTP), and
this client process. ``--no-trace``: no stamps, only the end-to-end columns and the CPU. The
machine is shared: compare runs in alternation (old and new ``PYTHONPATH``), with the load.
"""

from __future__ import annotations

import argparse
import bisect
import functools
import json
import multiprocessing as mp
import os
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Awaitable, Callable, MutableMapping
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: make ``bench`` and ``tests`` importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import httpx

from sqpd.client import codec
from sqpd.service.settings import Settings
from tests.service.helpers import free_port, wait_ready, zenoh_session

#: The stamps of one request in path order, per transport.
CHAINS = {
    "http": ("client_send", "asgi_in", "endpoint_in", "body_read", "parse_out", "submit_out",
             "handle_in", "handle_out", "settle_in", "loop_resumed", "encoded",
             "send_start", "send_body", "client_received", "client_decoded"),
    "zenoh": ("client_send", "callback_in", "callback_out", "worker_in", "parse_out",
              "submit_out", "handle_in", "handle_out", "settle_in", "settle_out", "reply_in",
              "client_received", "client_decoded"),
}  # fmt: skip
TRANSPORTS = ("http-json", "http-msgpack", "zenoh")
WARM = 20
#: (label, perf_counter instant or, for ``model_cpu``, thread seconds, perf_counter instant)
Event = tuple[str, float, float]
ASGIApp = Callable[[MutableMapping[str, Any], Any, Any], Awaitable[None]]


# ------------------------------------------------------------------ the service's side


def _stamp(events: list[Event], label: str) -> None:
    now = time.perf_counter()
    events.append((label, now, now))


def _wrap(owner: Any, name: str, events: list[Event], before: str | None, after: str | None,
          cpu: bool = False) -> None:  # fmt: skip
    original = getattr(owner, name)

    @functools.wraps(original)
    def wrapped(*args: Any, **kwargs: Any) -> Any:
        if before is not None:
            _stamp(events, before)
        begin = time.thread_time()
        try:
            return original(*args, **kwargs)
        finally:
            if cpu:
                events.append(("model_cpu", time.thread_time() - begin, time.perf_counter()))
            if after is not None:
                _stamp(events, after)

    setattr(owner, name, wrapped)


def _instrument(events: list[Event]) -> None:
    """Stamps on the request path (process-wide patches: the spawned service only)."""
    from sqpd.service import app, engine, zenoh_server

    _wrap(engine.Engine, "parse", events, None, "parse_out")
    _wrap(engine.Engine, "submit", events, None, "submit_out")
    _wrap(engine.Engine, "_handle", events, "handle_in", "handle_out", cpu=True)
    _wrap(engine, "_settle", events, "settle_in", "settle_out")
    _wrap(app, "_encode", events, "loop_resumed", "encoded")
    _wrap(zenoh_server.ZenohServer, "_serve_query", events, "worker_in", None)
    _wrap(zenoh_server.ZenohServer, "_reply", events, "reply_in", "reply_out")
    read_body = app._read_body

    async def stamped_read(request: Any, cap: int) -> bytes:
        _stamp(events, "endpoint_in")
        body = await read_body(request, cap)
        _stamp(events, "body_read")
        return body

    app._read_body = stamped_read
    query_callback = zenoh_server.ZenohServer._query_callback

    def stamped_callback(self: Any, operation: str) -> Any:
        inner = query_callback(self, operation)

        def callback(query: Any) -> None:
            _stamp(events, "callback_in")
            inner(query)
            _stamp(events, "callback_out")

        return callback

    zenoh_server.ZenohServer._query_callback = stamped_callback  # type: ignore[method-assign]


def serve(settings_json: str, out: str, trace: bool) -> None:
    """Process target (spawn): the service with stamps; ``GET /__events`` writes them to
    ``out`` (JSON)."""
    import torch
    import uvicorn

    from sqpd.service.app import create_app

    torch.set_num_threads(1)
    events: list[Event] = []
    if trace:
        _instrument(events)
    settings = Settings.model_validate_json(settings_json)
    app = create_app(settings, None)

    async def asgi(scope: MutableMapping[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http" or not trace:
            return await app(scope, receive, send)
        if scope["path"] == "/__events":
            Path(out).write_text(json.dumps(list(events)))
            await send({"type": "http.response.start", "status": 200, "headers": []})
            await send({"type": "http.response.body", "body": b"ok"})
            return None
        _stamp(events, "asgi_in")

        async def stamped_send(message: MutableMapping[str, Any]) -> None:
            if message["type"] == "http.response.start":
                _stamp(events, "send_start")
            await send(message)
            if message["type"] == "http.response.body":
                _stamp(events, "send_body")

        await app(scope, receive, stamped_send)
        return None

    uvicorn.run(asgi, host=settings.host, port=settings.port, log_level="warning")


# -------------------------------------------------------------------- the client's side


def _thread_jiffies(pid: int) -> dict[int, int]:
    """utime + stime of each thread of ``pid``."""
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            fields = Path(f"/proc/{pid}/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[int(tid)] = int(fields[11]) + int(fields[12])
    return out


#: One answered request: (transport, sent, received, decoded, timing_ms queue, compute).
Row = tuple[str, float, float, float, float, float]


def drive(url: str, session: Any, pid: int, requests: int) -> tuple[list[Row], dict[str, Any]]:
    """``requests`` GT predictions per transport, one at a time; the rows and CPU per request
    (ms: service, its event-loop thread, this process)."""
    from bench.service import bodies

    rows: list[Row] = []
    cpu: dict[str, Any] = {}
    hz = os.sysconf("SC_CLK_TCK")
    for transport in TRANSPORTS:
        media = codec.JSON if transport == "http-json" else codec.MSGPACK
        payloads = [codec.encode(b, media) for b in bodies("predict")]
        before: dict[int, int] = {}
        mine = 0.0
        with httpx.Client(timeout=60.0) as client:
            for i in range(WARM + requests):
                if i == WARM:
                    before, mine = _thread_jiffies(pid), time.process_time()
                payload = payloads[i % len(payloads)]
                sent = time.perf_counter()
                if transport == "zenoh":
                    replies = list(session.get("sqpd/v1/predict", payload=payload, timeout=60.0))
                    received = time.perf_counter()
                    answer = codec.decode(replies[0].ok.payload.to_bytes())
                else:
                    r = client.post(f"{url}/v1/predict", content=payload,
                                    headers={"content-type": media, "accept": media})  # fmt: skip
                    received = time.perf_counter()
                    answer = codec.decode(r.content, media)
                decoded = time.perf_counter()
                if i >= WARM:
                    spent = answer["timing_ms"]
                    rows.append((transport, sent, received, decoded, spent["queue"],
                                 spent["compute"]))  # fmt: skip
        after = _thread_jiffies(pid)
        service = sum(after.values()) - sum(before.get(t, 0) for t in after)
        loop = after.get(pid, 0) - before.get(pid, 0)  # the main thread runs the event loop
        cpu[transport] = (1e3 * service / hz / requests, 1e3 * loop / hz / requests,
                          1e3 * (time.process_time() - mine) / requests)  # fmt: skip
    return rows, cpu


def report(rows: list[Row], events: list[Event], cpu: dict[str, Any]) -> None:
    stamps = sorted((e for e in events if e[0] != "model_cpu"), key=lambda e: e[1])
    at = [e[1] for e in stamps]
    med = statistics.median
    print("| transport | end to end | model call | queue | the rest | service CPU | of which "
          "model calls | event-loop thread CPU | client CPU |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    steps: dict[str, dict[str, list[float]]] = {}
    for transport in TRANSPORTS:
        mine = [r for r in rows if r[0] == transport]
        e2e = [1e3 * (r[3] - r[1]) for r in mine]
        rest = [1e3 * (r[3] - r[1]) - r[4] - r[5] for r in mine]
        model = [1e3 * e[1] for e in events
                 if e[0] == "model_cpu" and mine[0][1] <= e[2] <= mine[-1][3]]  # fmt: skip
        service, loop, client = cpu[transport]
        model_cpu = f"{statistics.fmean(model):.3f}" if model else "-"
        loop_cpu = f"{loop:.3f}" if transport != "zenoh" else "-"
        print(f"| {transport} | {med(e2e):.3f} | {med(r[5] for r in mine):.3f} "
              f"| {med(r[4] for r in mine):.3f} | {med(rest):.3f} | {service:.3f} | {model_cpu} "
              f"| {loop_cpu} | {client:.3f} |")  # fmt: skip
        chain = CHAINS["zenoh" if transport == "zenoh" else "http"]
        found = steps.setdefault(transport, {})
        for _, sent, received, decoded, _, _ in mine:
            seen: dict[str, list[float]] = {"client_received": [received]}
            for label, instant, _ in stamps[
                bisect.bisect_left(at, sent) : bisect.bisect_right(at, decoded)
            ]:
                seen.setdefault(label, []).append(instant)
            seen["client_decoded"] = [decoded]
            # Each stamp: its first occurrence after the previous one found (a thread still
            # busy with the previous request may stamp inside this one's window).
            previous, last = "client_send", sent
            for label in chain[1:]:
                after = [t for t in seen.get(label, ()) if t >= last]
                if not after:
                    continue
                found.setdefault(f"{previous} → {label}", []).append(1e3 * (min(after) - last))
                previous, last = label, min(after)
    print("\nms (p50 per request; CPU: mean per request). Steps (p50 ms, requests counted; "
          "steps in fewer than half the requests left out):\n")  # fmt: skip
    for transport, found in steps.items():
        if found:
            print(f"- {transport}: " + "; ".join(
                f"{name} {med(v):.3f} ({len(v)})" for name, v in found.items()
                if 2 * len(v) >= len(rows) / len(TRANSPORTS)))  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--requests", type=int, default=400, help="per transport")
    parser.add_argument("--no-trace", action="store_true", help="no stamps: end to end only")
    args = parser.parse_args(argv)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = Settings(port=free_port(), zenoh_listen=[endpoint], max_delay_ms=0.0,
                        max_batch_size=32, torch_threads=1)  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        out = str(Path(tmp) / "events.pkl")
        process = mp.get_context("spawn").Process(
            target=serve, args=(settings.model_dump_json(), out, not args.no_trace), daemon=True
        )
        process.start()
        url = f"http://127.0.0.1:{settings.port}"
        session = None
        try:
            wait_ready(url, process=process)
            session = zenoh_session("peer", [endpoint])
            time.sleep(0.5)  # let the Zenoh peers finish declaring
            assert process.pid is not None
            rows, cpu = drive(url, session, process.pid, args.requests)
            events: list[Event] = []
            if not args.no_trace:
                httpx.get(f"{url}/__events", timeout=30.0)
                stamped = json.loads(Path(out).read_text())
                events = [(str(n), float(t), float(c)) for n, t, c in stamped]
        finally:
            if session is not None:
                session.close()
            process.terminate()
            process.join(10)
    load = Path("/proc/loadavg").read_text().split()[:3]
    print(f"# GT predict, concurrency 1, max_delay_ms 0 ({args.requests} requests per transport; "
          f"load {' '.join(load)}; {threading.active_count()} client threads)\n")  # fmt: skip
    report(rows, events, cpu)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
