"""The service's one shared secret: the bearer token (setting ``auth_token``), checked on HTTP
(``Authorization: Bearer <token>``) and on Zenoh (the query's or sample's attachment)."""

from __future__ import annotations

import hmac


def token_matches(given: str | bytes | None, expected: str) -> bool:
    """Whether ``given`` is the token ``expected``, compared in constant time as UTF-8 bytes (a
    non-ASCII or undecodable token is simply wrong, never an error)."""
    if given is None:
        return False
    raw = given if isinstance(given, bytes) else given.encode("utf-8", "surrogateescape")
    return hmac.compare_digest(raw, expected.encode("utf-8"))


__all__ = ["token_matches"]
