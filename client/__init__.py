"""What a robot stack installs: wire schema, codec, HTTP and Zenoh clients, point-cloud sources.

Imports and runs without torch. Units: metres, radians, quaternions (x, y, z, w).

``SqpdClient`` / ``AsyncSqpdClient`` (HTTP, :mod:`sqpd.client.http`), ``ZenohClient``
(:mod:`sqpd.client.zenoh_client`, needs ``eclipse-zenoh``; imported on first use), ``SqpdError``
and ``RetryPolicy``; ``prior_from`` (the prior of a closed loop from the last answer); sources
in :mod:`sqpd.client.sources`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from sqpd.client._common import RetryPolicy, SqpdError
from sqpd.client._operations import prior_from
from sqpd.client.http import AsyncSqpdClient, SqpdClient

if TYPE_CHECKING:
    from sqpd.client.zenoh_client import ZenohClient

__all__ = [
    "AsyncSqpdClient", "RetryPolicy", "SqpdClient", "SqpdError", "ZenohClient", "prior_from",
]  # fmt: skip


def __getattr__(name: str) -> Any:
    if name == "ZenohClient":
        from sqpd.client.zenoh_client import ZenohClient

        return ZenohClient
    raise AttributeError(f"module 'sqpd.client' has no attribute {name!r}")
