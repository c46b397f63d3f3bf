"""Fixtures of the client tests: one service process on the bundled models (HTTP and Zenoh peer
on free loopback ports) shared by the HTTP and Zenoh client tests."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import pytest

from sqpd.service.settings import Settings
from tests.service.helpers import ServiceProcess, free_port


@dataclass
class Service:
    process: ServiceProcess
    url: str
    zenoh: str


@pytest.fixture(scope="session")
def service() -> Iterator[Service]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    process = ServiceProcess(
        Settings(port=free_port(), zenoh_listen=[endpoint], max_points=1000, max_delay_ms=5.0)
    ).start()
    try:
        process.wait()
        yield Service(process, process.url, endpoint)
    finally:
        process.stop()
