"""The service's refusal of a request: an HTTP status and the :class:`ErrorBody` that names the
field and the rule. Raised (or returned per request) anywhere on the request path, the core
included; HTTP answers it with its status, Zenoh with an error reply carrying the same body."""

from __future__ import annotations

from collections.abc import Sequence

from sqpd.client.schema import ErrorBody, ErrorCode, ErrorDetail, ErrorInfo


class RequestError(Exception):
    """A request the service refuses, with its HTTP status and error body."""

    def __init__(
        self,
        status: int,
        code: ErrorCode,
        message: str,
        details: Sequence[ErrorDetail] = (),
        model: str | None = None,
    ) -> None:
        super().__init__(message)
        self.status = status
        self.code: ErrorCode = code
        self.message = message
        self.details = list(details)
        self.model = model

    def body(self) -> ErrorBody:
        return ErrorBody(
            error=ErrorInfo(
                status=self.status,
                code=self.code,
                message=self.message,
                details=self.details,
                model=self.model,
            )
        )


def invalid(field: str, rule: str, message: str) -> RequestError:
    """A 422 ``validation_error`` for one field and rule (``message`` says what is wrong)."""
    detail = ErrorDetail(field=field, rule=rule, message=message)
    return RequestError(422, "validation_error", f"invalid request: {field}: {message}", [detail])


__all__ = ["RequestError", "invalid"]
