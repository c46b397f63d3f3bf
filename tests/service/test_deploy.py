"""The deployment files without a Docker engine: hadolint on the Dockerfile, the Compose
specification on docker-compose.yml, and what the image runs (its CMD and HEALTHCHECK, executed
here against the installed project)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from sqpd.service.settings import Settings
from tests.service.helpers import free_port, zenoh_call, zenoh_session

ROOT = Path(__file__).resolve().parents[2]
DOCKERFILE = ROOT / "Dockerfile"
COMPOSE = ROOT / "docker-compose.yml"
IMAGE_PORT = "8000"  # the HTTP port the image's CMD and HEALTHCHECK use


def tool(name: str) -> str:
    """The path of a command-line tool: the venv's bin folder first, then PATH; else skip."""
    beside = Path(sys.executable).parent / name
    found = str(beside) if beside.exists() else shutil.which(name)
    if found is None:
        pytest.skip(f"{name} is not installed (pip install {name}-py / {name})")
    return found


# ----------------------------------------------------------------------- Dockerfile parsing


@dataclass
class Stage:
    """One build stage: its base image and its instructions (keyword, arguments)."""

    base: str
    instructions: list[tuple[str, str]] = field(default_factory=list)

    def last(self, keyword: str) -> str:
        values = [args for kw, args in self.instructions if kw == keyword]
        assert values, f"no {keyword} in the final stage"
        return values[-1]

    def env(self) -> dict[str, str]:
        """The stage's ENV values in ``KEY=VALUE`` form (quotes stripped, no expansion)."""
        out: dict[str, str] = {}
        for kw, args in self.instructions:
            if kw != "ENV":
                continue
            for item in args.split():
                key, sep, value = item.partition("=")
                if sep:
                    out[key] = value.strip("\"'")
        return out


def dockerfile_stages(text: str) -> list[Stage]:
    """Instructions per stage; comment lines dropped and continuation lines joined, as Docker
    reads them."""
    logical: list[str] = []
    current = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.endswith("\\"):
            current += line[:-1].rstrip() + " "
            continue
        logical.append(current + line)
        current = ""
    if current:
        logical.append(current)
    stages: list[Stage] = []
    for line in logical:
        keyword, _, args = line.partition(" ")
        keyword = keyword.upper()
        if keyword == "FROM":
            stages.append(Stage(base=args.split()[0]))
        elif stages:
            stages[-1].instructions.append((keyword, args.strip()))
    return stages


def exec_form(args: str) -> list[str]:
    """A JSON-array (exec form) argument list; fails for the shell form."""
    value = json.loads(args)
    assert isinstance(value, list), f"not exec form: {args}"
    assert all(isinstance(v, str) for v in value), args
    return [str(v) for v in value]


def healthcheck_command(args: str) -> list[str]:
    """The command of ``HEALTHCHECK [--options] CMD [...]`` (exec form)."""
    options, sep, command = args.partition("CMD ")
    assert sep, f"HEALTHCHECK without CMD: {args}"
    assert all(o.startswith("--") for o in options.split()), options
    return exec_form(command)


@pytest.fixture(scope="module")
def final_stage() -> Stage:
    stages = dockerfile_stages(DOCKERFILE.read_text())
    assert stages, "Dockerfile has no FROM"
    return stages[-1]


# ---------------------------------------------------------------------------- static checks


def test_hadolint_passes() -> None:
    """No hadolint finding above 'info'; every inline ignore is justified on the lines above."""
    hadolint = tool("hadolint")
    run = subprocess.run(
        [hadolint, "--no-fail", "--format", "json", str(DOCKERFILE)],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    findings: list[dict[str, Any]] = json.loads(run.stdout or "[]")
    serious = [f for f in findings if f["level"] not in ("info", "style")]
    assert not serious, json.dumps(serious, indent=1)
    lines = DOCKERFILE.read_text().splitlines()
    for n, line in enumerate(lines):
        if "hadolint ignore=" in line:
            codes = line.split("ignore=", 1)[1].split(",")
            above = "\n".join(lines[max(0, n - 3) : n])
            for code in codes:
                assert code.strip() in above, f"line {n + 1}: ignore {code} without a reason"


def test_dockerfile_shape(final_stage: Stage) -> None:
    """Slim Python 3.11, CPU torch, non-root, exposed ports, exec-form CMD, /readyz probe."""
    text = DOCKERFILE.read_text()
    assert "python:3.11-slim" in text
    assert "torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu" in text
    assert '".[service]"' in text
    user = final_stage.last("USER").split(":")[0]
    assert user not in ("root", "0"), user
    assert set(final_stage.last("EXPOSE").split()) >= {"8000", "7447"}
    cmd = exec_form(final_stage.last("CMD"))
    assert cmd[:2] == ["sqpd", "serve"]
    assert "/readyz" in " ".join(healthcheck_command(final_stage.last("HEALTHCHECK")))


def test_dockerignore_keeps_the_context_small() -> None:
    patterns = set((ROOT / ".dockerignore").read_text().split())
    assert {".venv", ".git", "data", "runs", "**/__pycache__"} <= patterns


def test_compose_file_matches_the_compose_spec() -> None:
    check = tool("check-jsonschema")
    run = subprocess.run(
        [check, "--builtin-schema", "vendor.compose-spec", str(COMPOSE)],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert run.returncode == 0, run.stdout + run.stderr


def compose() -> dict[str, Any]:
    yaml: Any = pytest.importorskip("yaml")
    data: dict[str, Any] = yaml.safe_load(COMPOSE.read_text())
    return data


#: The compose file's two Zenoh routers (a mesh).
ROUTERS = ("zenoh", "zenoh2")
#: How compose takes the token: from the environment, refusing to start without it.
TOKEN_FROM_ENV = "${SQPD_AUTH_TOKEN:?"


def test_compose_wiring(monkeypatch: pytest.MonkeyPatch) -> None:
    """Router healthy before the service, service healthy before the demo; the service's
    environment is valid ``Settings`` (lists as JSON) in client mode against the router, with
    the token from the environment."""
    services = compose()["services"]
    routers = {name: services[name] for name in ROUTERS}
    service, demo = services["sqpd"], services["demo"]
    for (name, router), published in zip(routers.items(), ("7447:7447", "7448:7447"),
                                         strict=True):  # fmt: skip
        assert router["image"].startswith("eclipse/zenoh")
        assert "healthcheck" in router
        assert [str(p).split("#")[0].strip() for p in router["ports"]] == [published]  # no REST
        assert "--rest-http-port" in router["command"]
        assert "transport/link/tx/lease:2000" in router["command"]
        assert service["depends_on"][name]["condition"] == "service_healthy"
    mesh = routers["zenoh2"]["command"]
    assert mesh[mesh.index("--connect") + 1] == "tcp/zenoh:7447"  # the two routers mesh
    assert str(service["environment"]["SQPD_AUTH_TOKEN"]).startswith(TOKEN_FROM_ENV)
    assert str(demo["environment"]["SQPD_DEMO_TOKEN"]).startswith(TOKEN_FROM_ENV)
    assert str(service["deploy"]["replicas"]).startswith("${SQPD_REPLICAS:-")
    assert "ports" not in service  # replicas: HTTP stays inside the network (DNS round robin)
    command = service["command"]
    assert command[:2] == ["sh", "-c"]
    assert '--replica-id "$$HOSTNAME"' in command[2]  # one id per container
    assert demo["depends_on"]["sqpd"]["condition"] == "service_healthy"
    assert demo["image"] == service["image"]
    for key in list(os.environ):
        if key.startswith("SQPD_"):
            monkeypatch.delenv(key)
    for key, value in service["environment"].items():
        text = str(value)
        monkeypatch.setenv(key, "t0ken" if text.startswith(TOKEN_FROM_ENV) else text)
    settings = Settings()
    assert settings.auth_token is not None
    assert settings.zenoh_mode == "client"
    assert settings.zenoh_connect == ["tcp/zenoh:7447", "tcp/zenoh2:7447"]
    assert json.loads(demo["environment"]["SQPD_DEMO_ZENOH_CONNECT"]) == settings.zenoh_connect


@pytest.mark.parametrize("name", [*ROUTERS, "sqpd", "demo"])
def test_every_compose_service_is_hardened(name: str) -> None:
    service = compose()["services"][name]
    assert service["read_only"] is True
    assert service["cap_drop"] == ["ALL"]
    assert "no-new-privileges:true" in service["security_opt"]
    assert service["pids_limit"] > 0
    assert str(service["mem_limit"])[-1] in "mg"
    assert "/tmp" in service["tmpfs"]  # the only writable place (matplotlib's config)


def test_the_image_command_refuses_to_serve_beyond_loopback_without_a_token(
    final_stage: Stage,
) -> None:
    """The CMD binds all interfaces: without SQPD_AUTH_TOKEN it stops at once with one line."""
    cmd = substitute(exec_form(final_stage.last("CMD")), {"--port": str(free_port())})
    env = {k: v for k, v in os.environ.items() if not k.startswith("SQPD_")}
    run = subprocess.run([tool("sqpd"), *cmd[1:]], env=env, capture_output=True, text=True,
                         timeout=60, check=False)  # fmt: skip
    assert run.returncode == 2
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1, run.stderr
    assert "refusing to serve beyond loopback without a token" in lines[0]
    assert "HTTP on 0.0.0.0" in lines[0]
    assert "Zenoh listen tcp/0.0.0.0:7447" in lines[0]


# ------------------------------------------------------------------- what the image runs


def substitute(cmd: list[str], replacements: dict[str, str]) -> list[str]:
    """``cmd`` with the value after each flag in ``replacements`` replaced."""
    out = list(cmd)
    for i, arg in enumerate(out[:-1]):
        if arg in replacements:
            out[i + 1] = replacements[arg]
    return out


def run_healthcheck(command: list[str], port: int) -> subprocess.CompletedProcess[str]:
    assert command[0] in ("python", "python3"), command
    args = [sys.executable, *(a.replace(f":{IMAGE_PORT}/", f":{port}/") for a in command[1:])]
    return subprocess.run(args, capture_output=True, text=True, timeout=30, check=False)


def test_image_command_serves_and_turns_healthy(final_stage: Stage, tmp_path: Path) -> None:
    """The Dockerfile's CMD (free loopback ports substituted) with the image's SQPD_* ENV: the
    HEALTHCHECK command fails before ready and passes after; the Zenoh listener answers; the
    compose demo client's script succeeds against it; SIGTERM stops it cleanly within Docker's
    10 s grace period."""
    cmd = exec_form(final_stage.last("CMD"))
    probe = healthcheck_command(final_stage.last("HEALTHCHECK"))
    assert cmd[cmd.index("--port") + 1] == IMAGE_PORT
    assert f"127.0.0.1:{IMAGE_PORT}/readyz" in " ".join(probe)
    port, zport = free_port(), free_port()
    replacements = {"--port": str(port), "--host": "127.0.0.1"}
    if "--no-zenoh" not in cmd:
        replacements["--zenoh-listen"] = f"tcp/127.0.0.1:{zport}"
    argv = substitute(cmd, replacements)
    sqpd = tool("sqpd")
    env = {k: v for k, v in os.environ.items() if not k.startswith("SQPD_")}
    env.update({k: v for k, v in final_stage.env().items() if k.startswith("SQPD_")})
    env["SQPD_AUTH_TOKEN"] = token = "deploy-test-s3cret"
    log = (tmp_path / "serve.log").open("w")
    server = subprocess.Popen(
        [sqpd, *argv[1:]], stdout=log, stderr=subprocess.STDOUT, env=env, cwd=tmp_path
    )
    try:
        first = run_healthcheck(probe, port)
        assert first.returncode != 0, "healthy before the server could have started"
        deadline = time.monotonic() + 120
        while True:
            assert server.poll() is None, (tmp_path / "serve.log").read_text()[-3000:]
            if run_healthcheck(probe, port).returncode == 0:
                break
            assert time.monotonic() < deadline, "HEALTHCHECK never passed within 120 s"
            time.sleep(0.5)

        if "--no-zenoh" not in cmd:
            session = zenoh_session("peer", [f"tcp/127.0.0.1:{zport}"])
            try:
                body = {"objects": compose_demo_objects()}
                ok, answer = zenoh_call(session, "sqpd/v1/repulse", body)
                assert not ok  # the token guards Zenoh too
                assert answer["error"]["code"] == "unauthorized"
                ok, answer = zenoh_call(session, "sqpd/v1/repulse", body, token=token)
                assert ok, answer
                assert len(answer["objects"]) == 2
            finally:
                session.close()
            demo_env = {
                **env,
                "SQPD_DEMO_URL": f"http://127.0.0.1:{port}",
                "SQPD_DEMO_ZENOH_MODE": "peer",
                "SQPD_DEMO_ZENOH_CONNECT": json.dumps([f"tcp/127.0.0.1:{zport}"]),
                "SQPD_DEMO_PREFIX": "sqpd/v1",
                "SQPD_DEMO_TOKEN": token,
            }
            demo = compose()["services"]["demo"]["command"]
            assert demo[0] == "python"
            run = subprocess.run(
                [sys.executable, *demo[1:]], env=demo_env, capture_output=True, text=True,
                timeout=60, check=False,
            )  # fmt: skip
            assert run.returncode == 0, run.stdout + run.stderr
            assert "http: object 1" in run.stdout
            assert "zenoh: object 1" in run.stdout
            assert "demo: ok" in run.stdout
    finally:
        server.send_signal(signal.SIGTERM)
        code: int | None
        try:
            code = server.wait(10)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait(10)
            code = None
        log.close()
    # uvicorn shuts down gracefully, then re-raises the signal it caught (exit -15; 143 in
    # Docker): either that or 0 is a clean stop, provided the lifespan shutdown completed.
    text = (tmp_path / "serve.log").read_text()
    assert code in (0, -signal.SIGTERM), f"exit {code} after SIGTERM: {text[-2000:]}"
    assert "Application shutdown complete" in text, text[-2000:]


def compose_demo_objects() -> list[dict[str, Any]]:
    """Two overlapping objects (a box and a cylinder), like the compose demo's."""
    up = [0.0, 0.0, 0.0, 1.0]
    return [
        {
            "shape": {"size": [0.04, 0.03, 0.02], "exponents": [0.2, 0.2]},
            "pose": {"position": [0.0, 0.0, 0.02], "orientation": up},
        },
        {
            "shape": {"size": [0.03, 0.03, 0.02], "exponents": [0.2, 1.0]},
            "pose": {"position": [0.06, 0.01, 0.02], "orientation": up},
        },
    ]
