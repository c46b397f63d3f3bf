"""bench/cpu_latency.py: the PM QoS request holds while its block runs, and ends with it."""

from __future__ import annotations

import os

import pytest

from bench import cpu_latency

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
