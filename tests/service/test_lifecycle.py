"""Readiness, overload and auth against a real uvicorn in a thread, with injected cores."""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import httpx
from pydantic import SecretStr

from sqpd.client.schema import RepulseRequest, RepulseResponse
from sqpd.models.deadline import Deadline
from sqpd.service.core import ModelCore
from sqpd.service.engine import default_core
from sqpd.service.settings import Settings
from tests.service.helpers import ThreadServer, free_port, post, scene_objects

BODY = {"objects": scene_objects(2, seed=4)}


class GatedCore(ModelCore):
    """A core whose warm-up and repulse wait for gates (to observe not-ready and a full queue)."""

    def __init__(self, base: ModelCore) -> None:
        super().__init__(base.repulsion_config, infos=base.infos, missing=base.missing)
        self.warm_gate = threading.Event()
        self.work_gate = threading.Event()
        self.working = threading.Event()

    def warm_up(self) -> None:
        self.warm_gate.wait(30)
        super().warm_up()

    def repulse(
        self, requests: Sequence[RepulseRequest], deadline: Deadline | None = None
    ) -> list[RepulseResponse]:
        if self.warmed:
            self.working.set()
            self.work_gate.wait(30)
        return super().repulse(requests, deadline)


def _gated(holder: list[GatedCore]) -> Any:
    def factory(settings: Settings) -> ModelCore:
        core = GatedCore(default_core(settings))
        holder.append(core)
        return core

    return factory


def test_readyz_is_503_until_warm() -> None:
    holder: list[GatedCore] = []
    settings = Settings(port=free_port(), zenoh_enabled=False)
    with ThreadServer(settings, _gated(holder)) as server, httpx.Client(timeout=10) as client:
        assert client.get(f"{server.url}/livez").status_code == 200
        r = client.get(f"{server.url}/readyz")
        assert r.status_code == 503
        assert r.json()["error"]["code"] == "not_ready"
        status, answer = post(client, f"{server.url}/v1/repulse", BODY)
        assert status == 503
        assert answer["error"]["code"] == "not_ready"
        while not holder:
            time.sleep(0.01)
        holder[0].warm_gate.set()
        holder[0].work_gate.set()
        deadline = time.monotonic() + 20
        while client.get(f"{server.url}/readyz").status_code != 200:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert post(client, f"{server.url}/v1/repulse", BODY)[0] == 200


def test_full_queue_is_503_not_a_hang() -> None:
    holder: list[GatedCore] = []
    settings = Settings(port=free_port(), zenoh_enabled=False, queue_size=2, max_batch_size=1)
    with ThreadServer(settings, _gated(holder)) as server, httpx.Client(timeout=30) as client:
        while not holder:
            time.sleep(0.01)
        core = holder[0]
        core.warm_gate.set()
        while client.get(f"{server.url}/readyz").status_code != 200:
            time.sleep(0.05)
        engine = server.app.state.engine
        url = f"{server.url}/v1/repulse"
        with ThreadPoolExecutor(3) as pool:
            first = pool.submit(post, httpx.Client(timeout=30), url, BODY)
            assert core.working.wait(10)  # the worker holds request 1
            queued = [pool.submit(post, httpx.Client(timeout=30), url, BODY) for _ in range(2)]
            deadline = time.monotonic() + 10
            while engine.batcher.depth < 2:
                assert time.monotonic() < deadline
                time.sleep(0.01)
            start = time.perf_counter()
            status, answer = post(client, url, BODY)
            elapsed = time.perf_counter() - start
            assert status == 503
            assert answer["error"]["code"] == "queue_full"
            assert elapsed < 2.0
            core.work_gate.set()
            assert first.result(30)[0] == 200
            assert [f.result(30)[0] for f in queued] == [200, 200]
        text = client.get(f"{server.url}/metrics").text
        assert 'status="503"' in text


def test_bearer_token() -> None:
    settings = Settings(port=free_port(), zenoh_enabled=False, auth_token=SecretStr("s3cret"))
    with ThreadServer(settings) as server, httpx.Client(timeout=30) as client:
        url = f"{server.url}/v1/repulse"
        r = client.post(url, json=BODY)
        assert r.status_code == 401
        assert r.json()["error"]["code"] == "unauthorized"
        assert r.headers["www-authenticate"] == "Bearer"
        r = client.post(url, json=BODY, headers={"authorization": "Bearer wrong"})
        assert r.status_code == 401
        assert client.get(f"{server.url}/v1/models").status_code == 401
        assert client.get(f"{server.url}/livez").status_code == 200
        deadline = time.monotonic() + 20
        while client.get(f"{server.url}/readyz").status_code != 200:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        r = client.post(url, json=BODY, headers={"authorization": "Bearer s3cret"})
        assert r.status_code == 200
