"""bench/soak.py end to end for a few seconds at low concurrency against a real service process:
every kind and transport is answered with the status its request must get, no 5xx, and the
report holds the memory figures."""

from __future__ import annotations

import re

import pytest

from bench.soak import main
from tests.helpers import BUNDLED_WEIGHTS

pytestmark = [
    pytest.mark.timeout(300),
    pytest.mark.skipif(
        not (BUNDLED_WEIGHTS / "dynamics.json").exists(), reason="no bundled checkpoints"
    ),
]


def test_a_short_soak_answers_every_request_as_it_must(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--seconds", "8", "--warmup", "4", "--concurrency", "4", "--seed", "3"]) == 0
    out = capsys.readouterr().out
    assert "| 5xx answers | 0 |" in out
    assert "Unexpected statuses: 0" in out
    rows = re.findall(r"^\| (gt|r|hostile) \| (http|zenoh) \| (\d+) \| (\d+) \|$", out, re.M)
    assert {(kind, transport) for kind, transport, _, _ in rows} >= {
        ("gt", "http"), ("gt", "zenoh"), ("hostile", "http"), ("hostile", "zenoh")
    }  # fmt: skip
    assert {int(status) for kind, _, status, _ in rows if kind == "hostile"} <= {
        400, 401, 413, 422
    }  # fmt: skip
    assert re.search(r"^\| growth \(median [^|]*\) \| [+-]\d+\.\d\d % \|$", out, re.M)
    assert "/readyz after the soak: 200" in out
