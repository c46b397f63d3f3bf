"""set_torch_threads holds torch's thread count through numba's first pool launch."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

# In a fresh interpreter (numba's pool not launched yet): set the count one way, run torch (the
# change shows only once torch's OpenMP runtime has started in the thread), then launch the
# pool as a compiled kernel does from 4 scenes on, and print torch's count.
_SCRIPT = """
import sys
import numba, torch
from sqpd.models.threads import set_torch_threads

if sys.argv[1] == "plain":
    torch.set_num_threads(1)
else:
    set_torch_threads(1)
torch.ones(64, 64) @ torch.ones(64, 64)
assert torch.get_num_threads() == 1
numba.get_num_threads()
print(torch.get_num_threads())
"""


def _threads_after_launch(way: str) -> str:
    env = {**os.environ, "NUMBA_NUM_THREADS": "2", "OMP_NUM_THREADS": "2"}
    out = subprocess.run(
        [sys.executable, "-c", _SCRIPT, way], env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_set_torch_threads_survives_numbas_pool_launch() -> None:
    assert _threads_after_launch("held") == "1"


def test_plain_set_num_threads_is_changed_by_the_launch() -> None:
    """The reason for set_torch_threads (numba's OpenMP layer; others may leave it alone)."""
    seen = _threads_after_launch("plain")
    if seen == "1":
        pytest.skip("this numba threading layer leaves torch's count alone")
    assert seen == "2"
