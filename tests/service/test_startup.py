"""``sqpd serve`` as a user starts it (a subprocess on loopback ports): each problem it can see
before it starts stops it at once with one line on stderr; its log lines follow ``--log-level``
and ``--log-format``; ``/docs`` and ``/redoc`` need no CDN."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.service.helpers import free_port, zenoh_session

#: How soon a refused start must be over, seconds (the brief of the first hour: at once).
FAIL_WITHIN_S = 5.0


def serve_command(*flags: str) -> list[str]:
    return [sys.executable, "-m", "sqpd.service.cli", "serve", *flags]


def clean_env() -> dict[str, str]:
    """This environment without ``SQPD_*`` settings."""
    return {k: v for k, v in os.environ.items() if not k.startswith("SQPD_")}


def refused(*flags: str) -> str:
    """Run ``sqpd serve FLAGS``; assert it fails within :data:`FAIL_WITHIN_S` with exit 2 and
    exactly one line on stderr; that line."""
    start = time.monotonic()
    run = subprocess.run(
        serve_command(*flags), capture_output=True, text=True, timeout=FAIL_WITHIN_S,
        env=clean_env(), check=False,
    )  # fmt: skip
    assert time.monotonic() - start < FAIL_WITHIN_S
    assert run.returncode == 2, (run.returncode, run.stderr[-2000:])
    lines = run.stderr.splitlines()
    assert len(lines) == 1, run.stderr
    assert lines[0].startswith("sqpd serve: error: "), lines[0]
    return lines[0]


@pytest.fixture
def taken_port() -> Iterator[int]:
    """A loopback TCP port another process listens on."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        yield holder.getsockname()[1]


# ---------------------------------------------------------------------- refused starts


def test_a_taken_http_port_is_one_line(taken_port: int) -> None:
    line = refused("--port", str(taken_port), "--no-zenoh")
    assert f"HTTP cannot listen on 127.0.0.1:{taken_port} (address in use)" in line
    assert "--port PORT" in line


def test_a_taken_zenoh_port_is_one_line(taken_port: int) -> None:
    endpoint = f"tcp/127.0.0.1:{taken_port}"
    line = refused("--port", "0", "--zenoh-listen", endpoint)
    assert f"Zenoh cannot listen on {endpoint} (address in use)" in line
    assert "--zenoh-listen ENDPOINT or --no-zenoh" in line


def test_a_port_held_by_a_running_zenoh_peer_is_one_line() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    holder: Any = zenoh.open(conf)
    try:
        line = refused("--port", "0", "--zenoh-listen", endpoint)
    finally:
        holder.close()
    assert f"Zenoh cannot listen on {endpoint}" in line


def test_a_missing_models_folder_is_one_line() -> None:
    line = refused("--port", "0", "--no-zenoh", "--models", "/no/such/dir")
    assert "models folder /no/such/dir does not exist" in line
    assert "--models DIR" in line


def test_a_models_folder_without_checkpoints_is_one_line(tmp_path: Path) -> None:
    (tmp_path / "dynamics.json").write_text("{}")  # a sidecar without its tensors
    line = refused("--port", "0", "--no-zenoh", "--models", str(tmp_path))
    assert f"models folder {tmp_path} holds no checkpoint" in line


def test_an_invalid_setting_is_one_line() -> None:
    line = refused("--port", "70000", "--no-zenoh")
    assert "invalid settings: port: Input should be less than or equal to 65535" in line


# ------------------------------------------------------------------------ a running one


class Served:
    """``sqpd serve`` in a subprocess, its stderr in a file."""

    zenoh = ""  # its Zenoh listen endpoint, when it has one

    def __init__(self, log: Path, *flags: str) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = log
        self._file = log.open("w")
        self.process = subprocess.Popen(
            serve_command("--port", str(self.port), *flags),
            stdout=subprocess.DEVNULL, stderr=self._file, env=clean_env(),
        )  # fmt: skip

    def stderr(self) -> str:
        return self.log.read_text()

    def wait_for(self, text: str, timeout: float = 30.0) -> str:
        """The stderr once it holds ``text``."""
        deadline = time.monotonic() + timeout
        while text not in (err := self.stderr()):
            assert self.process.poll() is None, err[-3000:]
            assert time.monotonic() < deadline, f"no {text!r} in: {err[-3000:]}"
            time.sleep(0.1)
        return err

    def wait_ready(self, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while True:
            assert self.process.poll() is None, self.stderr()[-3000:]
            try:
                if httpx.get(f"{self.url}/readyz", timeout=1.0).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, f"not ready within {timeout} s"
            time.sleep(0.1)

    def stop(self) -> None:
        self.process.terminate()
        try:
            self.process.wait(15)
        except subprocess.TimeoutExpired:  # pragma: no cover
            self.process.kill()
            self.process.wait(5)
        self._file.close()


@pytest.fixture(scope="module")
def plain(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    """The bundled models, a Zenoh peer listener on loopback, info-level plain logs."""
    zenoh_endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = tmp_path_factory.mktemp("serve") / "stderr.log"
    served = Served(log, "--zenoh-listen", zenoh_endpoint, "--log-level", "info")
    served.zenoh = zenoh_endpoint
    try:
        served.wait_ready()
        yield served
    finally:
        served.stop()


def test_info_logs_show_the_service_lines(plain: Served) -> None:
    err = plain.wait_for("models loaded and warm")
    endpoint = plain.zenoh
    assert f"zenoh peer session on {endpoint} serving sqpd/v1/*" in err
    assert f"HTTP on http://127.0.0.1:{plain.port}" in err
    line = next(x for x in err.splitlines() if "models loaded and warm" in x)
    assert " INFO " in line
    assert "sqpd.service.engine" in line
    session = zenoh_session("peer", [endpoint])  # the logged endpoint answers
    session.close()


def test_docs_and_redoc_are_served_without_a_cdn(plain: Served) -> None:
    with httpx.Client(base_url=plain.url, timeout=10) as http:
        for page, asset in (("/docs", "swagger-ui-bundle.js"), ("/redoc", "redoc.standalone.js")):
            html = http.get(page)
            assert html.status_code == 200
            assert f"/docs-assets/{asset}" in html.text
            assert "cdn." not in html.text
            assert "fonts.googleapis" not in html.text
            script = http.get(f"/docs-assets/{asset}")
            assert script.status_code == 200
            assert len(script.content) > 100_000
        css = http.get("/docs-assets/swagger-ui.css")
        assert css.status_code == 200
        assert "text/css" in css.headers["content-type"]
        assert http.get("/docs/oauth2-redirect").status_code == 200
        assert http.get("/openapi.json").status_code == 200


def test_json_logs_are_one_object_a_line(tmp_path: Path) -> None:
    served = Served(tmp_path / "stderr.log", "--no-zenoh", "--log-format", "json")
    try:
        served.wait_for("models loaded and warm")
    finally:
        served.stop()
    entries = [json.loads(line) for line in served.stderr().splitlines()]
    assert all(set(e) == {"time", "level", "logger", "message"} for e in entries), entries
    loaded = [e for e in entries if e["message"].startswith("models loaded and warm")]
    assert loaded
    assert loaded[0]["level"] == "INFO"
    assert loaded[0]["logger"] == "sqpd.service.engine"
    assert any(e["message"] == "Application shutdown complete." for e in entries)


def test_warning_level_hides_the_info_lines(tmp_path: Path) -> None:
    served = Served(tmp_path / "stderr.log", "--no-zenoh", "--log-level", "warning")
    try:
        served.wait_ready()
    finally:
        served.stop()
    assert served.stderr() == ""
