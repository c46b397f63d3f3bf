"""The model worker keeps ``torch_threads`` torch threads once numba's pool has launched."""

from __future__ import annotations

import os
import subprocess
import sys

# In a fresh interpreter: numba's pool must not have launched before the engine's worker runs.
# The handler launches it as a compiled kernel does at 4 scenes (``numba.get_num_threads()``)
# and reports the torch thread count its own model code then runs with, on the next call too.
_SCRIPT = """
import numba, torch
from sqpd.service.engine import Engine
from sqpd.service.settings import Settings

engine = Engine(Settings(torch_threads=1, zenoh_enabled=False))
seen = []

def handler(operation, payloads, deadlines):
    numba.get_num_threads()
    seen.append(torch.get_num_threads())
    return payloads

engine.batcher._handler = handler
engine.batcher.start()
for _ in range(2):
    engine.batcher.submit("predict", 1).result(10)
engine.batcher.stop()
print(numba.threading_layer(), *seen)
"""


def test_numba_launch_keeps_the_workers_torch_threads() -> None:
    env = {**os.environ, "NUMBA_NUM_THREADS": "2", "OMP_NUM_THREADS": "2"}
    out = subprocess.run(
        [sys.executable, "-c", _SCRIPT], env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    layer, *counts = out.stdout.split()
    # Without set_torch_threads (sqpd.models.threads) the pool's launch in the first call
    # leaves 2 (omp).
    assert counts == ["1", "1"], (layer, counts)
