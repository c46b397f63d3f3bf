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

from sqpd.service.settings import Settings
from tests.service.helpers import ServiceProcess, free_port, run_router, zenoh_session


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
def zenoh_a(services: Services) -> Iterator[Any]:
    session = zenoh_session("peer", [services.a_zenoh])
    yield session
    session.close()


@pytest.fixture(scope="session")
def zenoh_router(services: Services) -> Iterator[Any]:
    session = zenoh_session("client", [services.router])
    yield session
    session.close()
