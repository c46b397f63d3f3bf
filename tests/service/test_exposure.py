"""``sqpd serve`` refuses to be reachable beyond loopback without a token unless ``--insecure``:
the rule on settings, and the command itself (one line, exit 2; or it serves)."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import httpx
import pytest
from pydantic import SecretStr

from sqpd.service.exposure import exposure, is_loopback_endpoint, refusal
from sqpd.service.settings import Settings
from tests.service.helpers import free_port

pytestmark = pytest.mark.timeout(180)


@pytest.mark.parametrize(
    ("endpoint", "loopback"),
    [
        ("tcp/127.0.0.1:7447", True),
        ("tcp/[::1]:7447", True),
        ("tcp/localhost:7447", True),
        ("tls/127.0.0.2:7447#iface=lo", True),
        ("unixsock-stream//tmp/sqpd.sock", True),
        ("tcp/0.0.0.0:7447", False),
        ("tcp/[::]:7447", False),
        ("udp/192.168.1.20:7447", False),
        ("tcp/router:7447", False),  # a name that does not resolve here: not loopback
    ],
)
def test_which_zenoh_endpoints_stay_on_the_machine(endpoint: str, loopback: bool) -> None:
    assert is_loopback_endpoint(endpoint) is loopback


def test_the_rule_on_settings() -> None:
    assert exposure(Settings()) == []  # the defaults: loopback only
    wide = Settings(host="0.0.0.0", zenoh_listen=["tcp/0.0.0.0:7447"])
    assert exposure(wide) == ["HTTP on 0.0.0.0:8000", "Zenoh listen tcp/0.0.0.0:7447"]
    reason = refusal(wide)
    assert reason is not None
    assert "--insecure" in reason
    assert "SQPD_AUTH_TOKEN" in reason
    assert refusal(wide.model_copy(update={"auth_token": SecretStr("t")})) is None
    assert refusal(wide.model_copy(update={"insecure": True})) is None
    routed = Settings(zenoh_mode="client", zenoh_connect=["tcp/192.168.1.2:7447"])
    assert exposure(routed) == ["Zenoh connect tcp/192.168.1.2:7447"]
    assert exposure(Settings(zenoh_multicast_scouting=True)) == ["Zenoh multicast scouting"]


def _serve(*argv: str) -> subprocess.Popen[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SQPD_")}
    env["PYTHONPATH"] = os.pathsep.join(sys.path)
    return subprocess.Popen(
        [sys.executable, "-m", "sqpd.service.cli", "serve", "--no-zenoh", *argv],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def test_serve_on_all_interfaces_without_a_token_stops_with_one_line() -> None:
    child = _serve("--host", "0.0.0.0", "--port", str(free_port()))
    _, err = child.communicate(timeout=60)
    assert child.returncode == 2
    assert err.strip().count("\n") == 0, err
    assert err.startswith("sqpd serve: error: refusing to serve beyond loopback without a token")


@pytest.mark.parametrize(
    "flags", [["--insecure"], ["--token", "s3cret"]], ids=["insecure", "token"]
)
def test_serve_on_all_interfaces_with_insecure_or_a_token_serves(flags: list[str]) -> None:
    port = free_port()
    child = _serve("--host", "0.0.0.0", "--port", str(port), *flags)
    try:
        deadline = time.monotonic() + 60
        while True:
            assert child.poll() is None, child.communicate()[1][-2000:]
            try:
                if httpx.get(f"http://127.0.0.1:{port}/livez", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline
            time.sleep(0.2)
    finally:
        child.terminate()
        child.communicate(timeout=20)
