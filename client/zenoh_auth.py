"""The bearer token on Zenoh (no torch): how a query proves its client and an answer its service.

- **Queries and stream scenes** carry the token as their Zenoh *attachment* (the UTF-8 bytes of
  the token, nothing else); the service compares it in constant time and answers a missing or
  wrong one with an ``unauthorized`` (401) error reply (a stream scene is dropped).
- **Answers** (query replies and stream predictions) carry as attachment
  ``hex(HMAC-SHA256(token, key_expr + "\\n" + payload))``: a client holding the token accepts
  only answers of a peer that holds it too, so a spoofed ``predictions/<robot>`` sample or a
  rogue queryable's reply is reported, not believed. An answer can be replayed on its own key;
  the token itself never travels in an answer.

The token travels in clear in a query's attachment, like an HTTP bearer token without TLS: on a
shared network use Zenoh's TLS endpoints (``tls/...``) and its access-control rules as well
(``zenoh_config_file``).
"""

from __future__ import annotations

import hashlib
import hmac


def token_bytes(token: str) -> bytes:
    """The attachment a query or stream scene carries for ``token``."""
    return token.encode("utf-8")


def sign(token: str, key_expr: str, payload: bytes) -> bytes:
    """The attachment of an answer published or replied on ``key_expr``."""
    message = key_expr.encode("utf-8") + b"\n" + payload
    return hmac.new(token_bytes(token), message, hashlib.sha256).hexdigest().encode("ascii")


def verify(token: str, key_expr: str, payload: bytes, attachment: bytes | None) -> bool:
    """Whether ``attachment`` is the service's signature of ``payload`` on ``key_expr``."""
    if attachment is None:
        return False
    return hmac.compare_digest(sign(token, key_expr, payload), attachment)


__all__ = ["sign", "token_bytes", "verify"]
