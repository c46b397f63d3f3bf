"""Torch's intra-op thread count, held against numba's first thread-pool launch.

numba's first thread-pool launch (its first ``numba.get_num_threads()``, which the compiled
kernels ask from 4 scenes on) sets the OpenMP thread count of the thread it runs in to
``NUMBA_NUM_THREADS``, and torch's intra-op count with it (measured: ``torch.set_num_threads(1)``
read 2 afterwards on a 2-core machine). So every place that sets torch's count goes through
:func:`set_torch_threads`, which launches the pool first.
"""

from __future__ import annotations


def set_torch_threads(threads: int) -> None:
    """Set the calling thread's torch intra-op thread count to ``threads`` after launching
    numba's thread pool (a no-op once launched), so that the launch cannot change it later."""
    import numba
    import torch

    numba.get_num_threads()
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)


__all__ = ["set_torch_threads"]
