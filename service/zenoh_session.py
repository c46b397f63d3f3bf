"""The service's Zenoh session: its configuration from the settings, and opening it with errors
turned into one line.

Peer mode on loopback by default (multicast scouting off, explicit ``tcp/127.0.0.1``
endpoints); client mode against a ``zenohd`` router via ``zenoh_mode`` and ``zenoh_connect``.
TLS and access control are Zenoh configuration: pass a JSON5 file as ``zenoh_config_file``
(``transport/link/tls``, ``access_control``) and use ``tls/`` endpoints. The session's
``transport/link/rx/max_message_size`` is the body cap plus :data:`MESSAGE_HEADROOM`.
"""

from __future__ import annotations

import json
import logging
import re
import time
from typing import Any

import zenoh

from sqpd.service.replica import link_lease_ms
from sqpd.service.settings import Settings

log = logging.getLogger(__name__)

#: Bytes a Zenoh message may hold beyond the body cap (key, attachment, headers).
MESSAGE_HEADROOM = 64 * 1024


def zenoh_config(settings: Settings) -> Any:
    """A ``zenoh.Config`` from the settings (file first, explicit settings on top)."""
    conf = (
        zenoh.Config.from_file(str(settings.zenoh_config_file))
        if settings.zenoh_config_file is not None
        else zenoh.Config()
    )
    conf.insert_json5("mode", json.dumps(settings.zenoh_mode))
    if settings.zenoh_mode == "peer":
        conf.insert_json5("listen/endpoints", json.dumps(settings.zenoh_listen))
    conf.insert_json5("connect/endpoints", json.dumps(settings.zenoh_connect))
    max_message = settings.max_body_bytes + MESSAGE_HEADROOM
    conf.insert_json5("transport/link/rx/max_message_size", json.dumps(max_message))
    lease = link_lease_ms(settings)
    if lease is not None:
        conf.insert_json5("transport/link/tx/lease", json.dumps(lease))
    multicast = json.dumps(settings.zenoh_multicast_scouting)
    conf.insert_json5("scouting/multicast/enabled", multicast)
    conf.insert_json5("scouting/gossip/enabled", multicast)
    return conf


class ZenohStartError(RuntimeError):
    """The Zenoh session cannot open; the message (one line) names the endpoint, the cause and
    the flags that change them."""


_RUST_LOCATION = re.compile(r"\s*at /\S+\.rs:\d+\.?")
_CONFIG_MESSAGE = re.compile(r'msg: "(.+?)"')
_LISTEN_FAILED = re.compile(r"bound to (?P<endpoint>\S+?): \[\S+: (?P<reason>[^(\]]+)")


def _start_error(settings: Settings, exc: Exception) -> ZenohStartError:
    """A one-line :class:`ZenohStartError` from Zenoh's error text (Rust source locations cut)."""
    text = " ".join(_RUST_LOCATION.sub("", str(exc)).split())
    listen = _LISTEN_FAILED.search(text)
    if listen is not None:
        reason = listen["reason"].strip().lower().replace("already in use", "in use")
        return ZenohStartError(
            f"Zenoh cannot listen on {listen['endpoint']} ({reason}); "
            "pass --zenoh-listen ENDPOINT or --no-zenoh"
        )
    if text.startswith("Unable to connect"):
        where = ", ".join(settings.zenoh_connect) or "any scouted router"
        return ZenohStartError(
            f"Zenoh cannot connect to {where} (is the router up?); "
            "pass --zenoh-connect ENDPOINT or --no-zenoh"
        )
    config = _CONFIG_MESSAGE.search(text)
    if config is not None:
        return ZenohStartError(f"invalid Zenoh configuration: {config[1]}; pass --no-zenoh")
    return ZenohStartError(f"the Zenoh session cannot open: {text}; pass --no-zenoh")


def open_session(settings: Settings) -> Any:
    """Open the service's Zenoh session; in client mode retry while the router is not up yet
    (10 s).

    Raises:
        ZenohStartError: the session cannot open (a listen endpoint in use or not on this
            machine, no router reachable, an invalid configuration).
    """
    attempts = 20 if settings.zenoh_mode == "client" else 1
    for attempt in range(attempts):
        try:
            return zenoh.open(zenoh_config(settings))
        except Exception as exc:
            error = _start_error(settings, exc)
            if attempt == attempts - 1 or "cannot connect" not in str(error):
                raise error from None
            level = logging.INFO if attempt == 0 else logging.DEBUG
            log.log(level, "zenoh router not reachable yet, retrying for %.0f s", attempts / 2)
            time.sleep(0.5)
    raise AssertionError("unreachable")  # pragma: no cover


__all__ = ["MESSAGE_HEADROOM", "ZenohStartError", "open_session", "zenoh_config"]
