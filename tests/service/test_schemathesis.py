"""Schemathesis against ``/openapi.json`` of a real uvicorn process: generated valid and invalid
requests (examples, coverage and fuzzing phases) must never give a 5xx other than the documented
503 of a missing model, crash the service or hang.

The service runs on an empty models folder with the test dynamics double (so predict and rollout
run their full GT path, repulsion included); the R path (recognize, point clouds) answers the
documented 503 ``model_not_loaded``, which is why 503 is an expected status for the
``not_a_server_error`` check. The metrics then prove that no request of the run got a 500 or 504
and that repulse (which needs no model) never got a 503.

The service process runs under an address-space limit (``MEMORY_LIMIT_BYTES``): a generated
scene that needs more memory fails inside the service (a 500 this test reports) instead of
pushing the shared machine into the kernel's OOM killer.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from sqpd.service.settings import Settings
from tests.service.helpers import free_port

#: Test cases per operation and phase; with the coverage phase the run makes about 1000 requests
#: in 5-15 s on 2 cores.
MAX_EXAMPLES = 20
SEED = 20261212
HARD_TIMEOUT_S = 90
MEMORY_LIMIT_BYTES = 4 * 1024**3
ROOT = Path(__file__).resolve().parents[2]
SERVE = """\
import resource, sys
resource.setrlimit(resource.RLIMIT_AS, ({limit}, {limit}))
from tests.service.helpers import run_service
run_service(sys.argv[1], "tests.service.helpers:fake_dynamics_core")
"""
CONFIG = """\
[checks.not_a_server_error]
expected-statuses = ["2xx", "3xx", "4xx", "503"]
"""


def schemathesis_cli() -> str:
    beside = Path(sys.executable).parent / "st"
    if not beside.exists():
        pytest.skip("schemathesis is not installed (pip install schemathesis)")
    return str(beside)


class Service:
    """The service in a subprocess under an address-space limit."""

    def __init__(self, settings: Settings) -> None:
        self.url = f"http://127.0.0.1:{settings.port}"
        code = SERVE.format(limit=MEMORY_LIMIT_BYTES)
        paths = [p for p in (os.environ.get("PYTHONPATH"), str(ROOT)) if p]
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(paths)}
        self.process = subprocess.Popen(
            [sys.executable, "-c", code, settings.model_dump_json()], cwd=ROOT, env=env
        )

    def alive(self) -> bool:
        return self.process.poll() is None

    def wait_ready(self, timeout: float = 90.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            assert self.alive(), f"service exited with {self.process.returncode}"
            try:
                if httpx.get(f"{self.url}/readyz", timeout=1.0).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise TimeoutError(f"{self.url} not ready within {timeout} s")

    def stop(self) -> None:
        self.process.terminate()
        try:
            self.process.wait(10)
        except subprocess.TimeoutExpired:  # pragma: no cover
            self.process.kill()
            self.process.wait(5)


@pytest.fixture(scope="module")
def service() -> Iterator[Service]:
    settings = Settings(
        models_dir=Path(tempfile.mkdtemp(prefix="sqpd-st-models-")),
        port=free_port(),
        zenoh_enabled=False,
        max_body_bytes=1024 * 1024,
        max_points=1000,
    )
    process = Service(settings)
    try:
        process.wait_ready()
        yield process
    finally:
        process.stop()


def requests_by_status(metrics: str) -> dict[tuple[str, str], float]:
    """(operation, status) → count of ``sqpd_requests_total`` over HTTP."""
    out: dict[tuple[str, str], float] = {}
    pattern = r'^sqpd_requests_total\{operation="(\w+)",status="(\d+)",transport="http"\} (\S+)$'
    for op, status, value in re.findall(pattern, metrics, flags=re.MULTILINE):
        out[(op, status)] = out.get((op, status), 0.0) + float(value)
    return out


def test_schemathesis_finds_no_server_error(service: Service, tmp_path: Path) -> None:
    st = schemathesis_cli()
    (tmp_path / "schemathesis.toml").write_text(CONFIG)
    command = [
        st, "run", f"{service.url}/openapi.json",
        "--checks", "not_a_server_error",
        "--phases", "examples,coverage,fuzzing",
        "--max-examples", str(MAX_EXAMPLES),
        "--seed", str(SEED),
        "--workers", "1",
        "--request-timeout", "20",
        "--no-color",
    ]  # fmt: skip
    start = time.monotonic()
    try:
        run = subprocess.run(
            command, cwd=tmp_path, capture_output=True, text=True, timeout=HARD_TIMEOUT_S,
            check=False,
        )  # fmt: skip
    except subprocess.TimeoutExpired as exc:
        out = exc.stdout.decode() if isinstance(exc.stdout, bytes) else str(exc.stdout)
        pytest.fail(f"schemathesis did not finish in {HARD_TIMEOUT_S} s (hang?):\n{out[-5000:]}")
    took = time.monotonic() - start
    report = run.stdout[-12000:] + run.stderr[-2000:]
    assert run.returncode == 0, f"schemathesis failed (seed {SEED}):\n{report}"
    assert re.search(r"\d+ generated", run.stdout), report
    assert took < HARD_TIMEOUT_S

    # The service survived: live, ready, and no 500/504 (nor a 503 where no model is needed).
    assert service.alive(), f"the service died (exit {service.process.returncode})"
    assert httpx.get(f"{service.url}/livez", timeout=5).status_code == 200
    assert httpx.get(f"{service.url}/readyz", timeout=5).status_code == 200
    counts = requests_by_status(httpx.get(f"{service.url}/metrics", timeout=5).text)
    assert sum(counts.values()) > 100, counts
    bad = {k: v for k, v in counts.items() if k[1] in ("500", "504")}
    assert not bad, f"server errors in the service's metrics: {bad}"
    assert counts.get(("repulse", "503"), 0.0) == 0.0, counts
    # Every operation was exercised and answered 200 or 422: the volume cap is not expressible
    # in OpenAPI, so most random scenes are refused as too large; none may fail with a 5xx.
    for operation in ("repulse", "predict"):
        answered = counts.get((operation, "200"), 0.0) + counts.get((operation, "422"), 0.0)
        assert answered > 0, counts
