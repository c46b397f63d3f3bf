"""``sqpd router`` and the replica settings, in process: the configuration, one-line start
errors, a two-router mesh carrying a query, the replica's lease and key settings."""

from __future__ import annotations

import json
import socket
from collections.abc import Iterator
from typing import Any

import pytest

from sqpd.service.cli import StartError, build_parser, main, serve_settings
from sqpd.service.replica import REPLICA_LEASE_MS, link_lease_ms, queryable_keys
from sqpd.service.router import ROUTER_LEASE_MS, open_router, router_config
from sqpd.service.settings import Settings
from sqpd.service.zenoh_session import zenoh_config
from tests.service.helpers import free_port, zenoh_session


def test_print_config_is_the_router_configuration(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["router", "--listen", "tcp/127.0.0.1:7447", "--connect", "tcp/127.0.0.1:7448",
            "--print-config"]  # fmt: skip
    assert main(argv) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == router_config(["tcp/127.0.0.1:7447"], ["tcp/127.0.0.1:7448"])
    assert printed["mode"] == "router"
    assert printed["transport"]["link"]["tx"]["lease"] == ROUTER_LEASE_MS
    assert printed["scouting"]["multicast"]["enabled"] is False


def test_a_taken_router_port_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["router", "--listen", f"tcp/127.0.0.1:{port}"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith("sqpd router: error: the Zenoh router cannot start on ")
    assert "--listen ENDPOINT" in lines[0]


@pytest.fixture
def mesh() -> Iterator[tuple[str, str]]:
    first, second = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
    routers = [open_router([first])]
    routers.append(open_router([second], [first]))
    try:
        yield first, second
    finally:
        for router in routers:
            router.close()


def test_two_routers_carry_a_query_between_their_clients(mesh: tuple[str, str]) -> None:
    first, second = mesh
    server: Any = zenoh_session("client", [first])
    client: Any = zenoh_session("client", [second])
    try:
        queryable = server.declare_queryable(
            "test/echo", lambda q: q.reply(q.key_expr, bytes(q.payload.to_bytes()) + b"!")
        )
        answers: list[bytes] = []
        for _ in range(50):  # the declaration travels over the mesh first
            replies = list(client.get("test/echo", payload=b"hi", timeout=1.0))
            answers = [bytes(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]
            if answers:
                break
        assert answers == [b"hi!"]
        queryable.undeclare()
    finally:
        client.close()
        server.close()


def test_replica_settings() -> None:
    lone = Settings()
    assert link_lease_ms(lone) is None
    assert queryable_keys(lone, "predict") == ["sqpd/v1/predict"]
    replica = Settings(replica_id="r-1", zenoh_prefix="robots/sqpd/")
    assert link_lease_ms(replica) == REPLICA_LEASE_MS
    assert queryable_keys(replica, "predict") == [
        "robots/sqpd/predict",
        "robots/sqpd/replica/r-1/predict",
    ]
    assert link_lease_ms(Settings(replica_id="r-1", zenoh_link_lease_ms=5000)) == 5000
    lease = zenoh_config(replica).get_json("transport/link/tx/lease")
    assert json.loads(lease) == REPLICA_LEASE_MS


@pytest.mark.parametrize("bad", ["a/b", "*", "", "x" * 65])
def test_a_replica_id_that_is_no_key_chunk_is_refused(bad: str) -> None:
    args = build_parser().parse_args(["serve", "--replica-id", bad])
    with pytest.raises(StartError, match="replica_id"):
        serve_settings(args)
