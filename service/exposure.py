"""Whether ``sqpd serve`` would be reachable beyond this machine: an HTTP bind address, a Zenoh
listen or connect endpoint off loopback, or multicast scouting. ``sqpd serve`` refuses such a
start without a bearer token unless told ``--insecure`` (setting ``insecure``)."""

from __future__ import annotations

import ipaddress
import socket

from sqpd.service.settings import Settings

#: Zenoh link protocols that never leave the machine.
LOCAL_PROTOCOLS = frozenset({"unixsock-stream", "unixpipe", "vsock"})


def is_loopback_host(host: str) -> bool:
    """Whether ``host`` (an address or a name) means this machine only; a name counts only when
    every address it resolves to is a loopback address."""
    name = host.strip().strip("[]")
    if name.lower() in ("localhost", "localhost.localdomain"):
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(name, None)
    except (socket.gaierror, UnicodeError):
        return False
    return bool(infos) and all(ipaddress.ip_address(i[4][0]).is_loopback for i in infos)


def is_loopback_endpoint(endpoint: str) -> bool:
    """Whether a Zenoh endpoint (``proto/address[?metadata][#config]``) stays on this machine."""
    protocol, _, address = endpoint.partition("/")
    if protocol in LOCAL_PROTOCOLS:
        return True
    address = address.split("?", 1)[0].split("#", 1)[0]
    host = address.rsplit(":", 1)[0] if address.count(":") == 1 or "]" in address else address
    return bool(host) and is_loopback_host(host)


def exposure(settings: Settings) -> list[str]:
    """What of the service would be reachable beyond loopback, in words (empty: nothing)."""
    out = []
    if not is_loopback_host(settings.host):
        out.append(f"HTTP on {settings.host}:{settings.port}")
    if settings.zenoh_enabled:
        listen = settings.zenoh_listen if settings.zenoh_mode == "peer" else []
        out += [f"Zenoh listen {e}" for e in listen if not is_loopback_endpoint(e)]
        out += [f"Zenoh connect {e}" for e in settings.zenoh_connect if not is_loopback_endpoint(e)]
        if settings.zenoh_multicast_scouting:
            out.append("Zenoh multicast scouting")
        if settings.zenoh_config_file is not None:
            out.append(f"Zenoh configuration {settings.zenoh_config_file} (not inspected)")
    return out


def refusal(settings: Settings) -> str | None:
    """The one-line reason ``sqpd serve`` refuses to start, or None: something is reachable
    beyond loopback, no token is set and ``insecure`` is not."""
    if settings.auth_token is not None or settings.insecure:
        return None
    reachable = exposure(settings)
    if not reachable:
        return None
    return (
        f"refusing to serve beyond loopback without a token ({'; '.join(reachable)}): set "
        "SQPD_AUTH_TOKEN (or --token), bind 127.0.0.1, or pass --insecure"
    )


__all__ = ["exposure", "is_loopback_endpoint", "is_loopback_host", "refusal"]
