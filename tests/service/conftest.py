"""Fixtures: the service in spawned processes (peer mode on loopback; client mode behind a Python
router session) and the test's own Zenoh sessions."""

from __future__ import annotations

import multiprocessing as mp
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from pydantic import SecretStr

from sqpd.service.settings import Settings
from tests.service.helpers import ServiceProcess, free_port, run_router, zenoh_session
from tests.service.hostile import TOKEN


@dataclass
class Services:
    """Service A: no dynamics checkpoint, peer mode. Service B: a test dynamics model, client
    mode through a router."""

    a: ServiceProcess
    a_zenoh: str
    b: ServiceProcess
    router: str


@pytest.fixture(scope="session")
def services() -> Iterator[Services]:
    a_zenoh = f"tcp/127.0.0.1:{free_port()}"
    router = f"tcp/127.0.0.1:{free_port()}"
    # Service a runs on an empty models folder: the state of a service without checkpoints.
    empty_models = Path(tempfile.mkdtemp(prefix="sqpd-no-models-"))
    a = ServiceProcess(
        Settings(
            models_dir=empty_models,
            port=free_port(),
            zenoh_listen=[a_zenoh],
            max_delay_ms=20.0,
            max_batch_size=32,
            max_body_bytes=1024 * 1024,
            max_points=1000,
        )
    )
    b = ServiceProcess(
        Settings(
            port=free_port(),
            zenoh_mode="client",
            zenoh_connect=[router],
            zenoh_prefix="robots/sqpd",
        ),
        factory="tests.service.helpers:fake_dynamics_core",
    )
    router_process = mp.get_context("spawn").Process(target=run_router, args=(router,), daemon=True)
    router_process.start()
    a.start()
    b.start()  # client mode retries... it fails at once without a router: router starts first
    try:
        a.wait()
        b.wait()
        yield Services(a=a, a_zenoh=a_zenoh, b=b, router=router)
    finally:
        a.stop()
        b.stop()
        router_process.terminate()
        router_process.join(10)


@pytest.fixture(scope="session")
def service() -> Iterator[ServiceProcess]:
    """An HTTP-only service on the bundled models, default settings (a module that needs other
    settings defines its own ``service``)."""
    process = ServiceProcess(Settings(port=free_port(), zenoh_enabled=False)).start()
    try:
        yield process.wait()
    finally:
        process.stop()


@pytest.fixture(scope="session")
def zenoh_a(services: Services) -> Iterator[Any]:
    session = zenoh_session("peer", [services.a_zenoh])
    yield session
    session.close()


@pytest.fixture(scope="session")
def zenoh_router(services: Services) -> Iterator[Any]:
    session = zenoh_session("client", [services.router])
    yield session
    session.close()


@dataclass
class Secured:
    """A service on the bundled models with a bearer token (HTTP and Zenoh peer), a 100 ms
    batching delay (batch-mates meet) and room for 8 Zenoh requests in flight."""

    process: ServiceProcess
    zenoh: str
    token: str = TOKEN

    @property
    def url(self) -> str:
        return self.process.url


@pytest.fixture(scope="session")
def secured() -> Iterator[Secured]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    process = ServiceProcess(
        Settings(
            port=free_port(),
            zenoh_listen=[endpoint],
            auth_token=SecretStr(TOKEN),
            max_delay_ms=100.0,
            zenoh_queue_size=8,
        )
    ).start()
    try:
        yield Secured(process.wait(), endpoint)
    finally:
        process.stop()


@pytest.fixture(scope="session")
def zenoh_secured(secured: Secured) -> Iterator[Any]:
    session = zenoh_session("peer", [secured.zenoh])
    yield session
    session.close()
