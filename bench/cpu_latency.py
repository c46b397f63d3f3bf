"""Hold the CPUs' wake-up latency at 0 µs while a benchmark runs (Linux PM QoS).

An idle CPU halts; waking it costs time, and on a virtual machine a halted virtual CPU may give
its core to the host, which refills the caches when it comes back. A request served between idle
gaps then runs slower than the same call back to back (``bench/RESULTS.md``, 2026-12-15). Writing
0 to ``/dev/cpu_dma_latency`` and keeping the file open asks the kernel's idle loop to poll
instead of halting, for as long as it stays open: the setting of tuned's
``latency-performance`` profile and of ``cyclictest``. It is system-wide (the service process
benefits while this process holds it), needs root, and costs power on idle cores, so it is a
deployment choice and never the service's default; ``bench/service.py --cpu-latency-hold``
measures with it.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

DEVICE = Path("/dev/cpu_dma_latency")


def current_us(device: Path | None = None) -> int:
    """The latency the kernel's idle loop honours now, microseconds (2 000 000 000: none)."""
    value: int = struct.unpack("<i", (device or DEVICE).read_bytes()[:4])[0]
    return value


@contextmanager
def held(microseconds: int = 0, device: Path | None = None) -> Iterator[None]:
    """Request ``microseconds`` of wake-up latency at most while the block runs.

    Raises:
        OSError: the device cannot be opened for writing (not Linux, or not root).
    """
    if microseconds < 0:
        raise ValueError(f"microseconds must be >= 0, got {microseconds}")
    fd = os.open(device or DEVICE, os.O_WRONLY)
    try:
        os.write(fd, struct.pack("<i", microseconds))
        yield
    finally:
        os.close(fd)  # the request ends with its last open file
