"""bench/cpu_latency.py: the PM QoS request holds while its block runs, and ends with it."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from bench import cpu_latency
from bench.service import main

writable = cpu_latency.DEVICE.exists() and os.access(cpu_latency.DEVICE, os.W_OK)


@pytest.mark.skipif(not writable, reason="needs a writable /dev/cpu_dma_latency (Linux, root)")
def test_the_request_holds_inside_the_block_and_ends_after_it() -> None:
    before = cpu_latency.current_us()
    with cpu_latency.held(0):
        assert cpu_latency.current_us() == 0
    assert cpu_latency.current_us() == before


def test_a_negative_latency_is_refused() -> None:
    with pytest.raises(ValueError, match="microseconds must be >= 0"), cpu_latency.held(-1):
        pass


def test_the_service_bench_says_what_the_hold_needs_when_it_cannot_take_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(cpu_latency, "DEVICE", tmp_path / "cpu_dma_latency")  # absent
    with pytest.raises(SystemExit) as exit_:
        main(["--quick", "--cpu-latency-hold"])
    assert exit_.value.code == 2
    assert "--cpu-latency-hold needs" in capsys.readouterr().err
