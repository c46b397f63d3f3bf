"""Offline jobs on a Ray cluster (the optional extra ``ray``): connecting and running tasks.

``sqpd data generate --ray ADDRESS`` and ``sqpd eval --ray ADDRESS`` send their simulations
here; the driver (the calling process) keeps everything else: what to compute, in which order,
and every file. ``ADDRESS`` is ``local`` (start a one-node cluster in this process, on
loopback, one CPU per core), ``auto`` (the cluster ``ray start`` made on this machine) or
``host:port`` (a cluster's head node). The nodes need sqpd and its ``sim`` extra installed.

Every wait is bounded: connecting to a cluster (:data:`CONNECT_TIMEOUT_S`; starting a
``local`` one is bounded by Ray's own start-up timeouts) and each task's result
(:data:`TASK_TIMEOUT_S` without any task finishing) raise :class:`RayUnavailableError` instead of
hanging. Ray resolves a loopback address to the machine's interface address; a cluster that
listens on loopback only is then never reached, so for loopback addresses (and ``local``)
this module keeps Ray on loopback (:func:`use_loopback`).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any, TypeVar

LOCAL = "local"
#: Seconds to connect to a running cluster (``SQPD_RAY_CONNECT_TIMEOUT_S`` overrides it).
CONNECT_TIMEOUT_S = float(os.environ.get("SQPD_RAY_CONNECT_TIMEOUT_S", "30"))
#: Seconds the driver waits for the next task to finish before giving up.
TASK_TIMEOUT_S = 600.0
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1", "[::1]")


class RayUnavailableError(ValueError):
    """No Ray cluster answered at the address, or no task finished in time (a ValueError, so
    that the ``sqpd`` commands report it in one line)."""


T = TypeVar("T")
R = TypeVar("R")


def _ray() -> Any:
    """The ``ray`` module, or a ValueError saying how to install it."""
    try:
        import ray
    except ImportError as exc:
        raise ValueError('--ray needs Ray: pip install "sqpd[ray]" (tested with ray 2.61)') from exc
    return ray


def is_loopback(address: str) -> bool:
    """Whether ``address`` (``local``, ``auto`` or ``host:port``) names this machine's
    loopback (``local`` does: the cluster it starts listens there)."""
    if address == LOCAL:
        return True
    host = address.rsplit(":", 1)[0] if ":" in address else address
    return host in LOOPBACK_HOSTS


def use_loopback() -> None:
    """Keep Ray's address resolution on loopback in this process and the processes it starts
    (Ray otherwise replaces 127.0.0.1 by the interface address before connecting)."""
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    from ray._private import ray_constants

    ray_constants.ENABLE_RAY_CLUSTER = False


def _bounded(call: Callable[[], object], timeout_s: float, what: str) -> None:
    """Run ``call`` in a daemon thread; TimeoutError naming ``what`` past ``timeout_s``."""
    failure: list[BaseException] = []

    def target() -> None:
        try:
            call()
        except BaseException as exc:  # handed to the caller below
            failure.append(exc)

    thread = threading.Thread(target=target, daemon=True, name="ray-connect")
    thread.start()
    thread.join(timeout_s)
    if thread.is_alive():
        raise TimeoutError(f"{what} within {timeout_s:.0f} s")
    if failure:
        raise failure[0]


@contextmanager
def ray_cluster(address: str, timeout_s: float | None = None) -> Iterator[None]:
    """Be connected to the Ray cluster at ``address`` for the block (see the module docstring).

    A process already connected (``ray.init`` called before, by a caller or an outer block)
    stays connected and uses that cluster; otherwise the connection made here is closed at
    the end (a ``local`` cluster stops with it).

    Raises:
        ValueError: Ray is not installed, or ``address`` is empty.
        RayUnavailableError: the cluster refused the connection or did not answer within
            ``timeout_s`` (default :data:`CONNECT_TIMEOUT_S`).
    """
    if not address:
        raise ValueError("--ray: give local, auto or HOST:PORT")
    ray = _ray()
    if ray.is_initialized():
        yield
        return
    if is_loopback(address):
        use_loopback()
    options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                               "configure_logging": False}  # fmt: skip
    if address == LOCAL:
        # On this thread: the processes Ray starts die with the thread that started them
        # (PR_SET_PDEATHSIG), and Ray bounds its own start-up.
        ray.init(num_cpus=os.cpu_count() or 1, _node_ip_address="127.0.0.1", **options)
    else:
        try:
            wait = CONNECT_TIMEOUT_S if timeout_s is None else timeout_s
            _bounded(lambda: ray.init(address=address, **options), wait, "no answer")
        except (TimeoutError, ConnectionError) as exc:
            raise RayUnavailableError(f"--ray {address}: no Ray cluster there ({exc})") from exc
    try:
        yield
    finally:
        ray.shutdown()


def map_unordered(
    function: Callable[[T], R], items: Sequence[T], timeout_s: float = TASK_TIMEOUT_S
) -> Iterator[tuple[int, R]]:
    """``(k, function(items[k]))`` for every item, each computed by a Ray task (one CPU), in
    the order they finish. Needs a connection (:func:`ray_cluster`).

    Raises:
        RayUnavailableError: no task finished within ``timeout_s`` (the rest are cancelled).
        Whatever a task raised.
    """
    ray = _ray()
    remote = ray.remote(num_cpus=1, max_retries=1)(function)
    pending = {remote.remote(item): k for k, item in enumerate(items)}
    try:
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1, timeout=timeout_s)
            if not done:
                raise RayUnavailableError(
                    f"Ray: no task of {function.__name__} finished within {timeout_s:.0f} s "
                    f"({len(pending)} of {len(items)} outstanding)"
                )
            for ref in done:
                yield pending.pop(ref), ray.get(ref)
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)


def map_ordered(
    function: Callable[[T], R], items: Sequence[T], timeout_s: float = TASK_TIMEOUT_S
) -> list[R]:
    """``[function(item) for item in items]``, computed by Ray tasks (see
    :func:`map_unordered`)."""
    results: dict[int, R] = dict(map_unordered(function, items, timeout_s))
    return [results[k] for k in range(len(items))]


__all__ = [
    "CONNECT_TIMEOUT_S",
    "LOCAL",
    "TASK_TIMEOUT_S",
    "RayUnavailableError",
    "is_loopback",
    "map_ordered",
    "map_unordered",
    "ray_cluster",
    "use_loopback",
]
