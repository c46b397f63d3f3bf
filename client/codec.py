"""Bytes ↔ Python values for the sqpd wire format: JSON and msgpack, one module for HTTP, Zenoh
and the client SDK (no torch).

msgpack carries numpy arrays as binary maps ``{"dtype": "float32", "shape": [N, 3], "data":
<bytes>}``: little-endian, row-major (C order), ``len(data) == prod(shape) * itemsize``. The
decoder turns such maps into read-only numpy arrays and also accepts nested lists; the encoder
writes every numpy array in the binary form. JSON carries arrays as nested lists.

The decoder is hardened for untrusted input: the payload size, nesting depth, container lengths
and element count are capped, only plain types are allowed (no msgpack extension types, map keys
must be strings), and every problem raises :class:`CodecError` naming the field (a dotted path)
and the rule. No other exception leaves :func:`decode`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
from pydantic import BaseModel

JSON = "application/json"
MSGPACK = "application/msgpack"
#: Media types accepted as msgpack (the first is the one the service answers with).
MSGPACK_TYPES = (MSGPACK, "application/x-msgpack", "application/vnd.msgpack")
MEDIA_TYPES = (JSON, *MSGPACK_TYPES)

#: dtype names accepted in binary arrays → little-endian numpy dtype.
DTYPES: dict[str, np.dtype[Any]] = {
    name: np.dtype(code)
    for names, code in (
        (("float32", "<f4", "f4"), "<f4"),
        (("float64", "<f8", "f8"), "<f8"),
        (("float16", "<f2", "f2"), "<f2"),
        (("int32", "<i4", "i4"), "<i4"),
        (("int64", "<i8", "i8"), "<i8"),
        (("int16", "<i2", "i2"), "<i2"),
        (("int8", "i1", "|i1"), "i1"),
        (("uint8", "u1", "|u1"), "u1"),
        (("uint16", "<u2", "u2"), "<u2"),
        (("uint32", "<u4", "u4"), "<u4"),
        (("bool", "|b1", "b1"), "?"),
    )
    for name in names
}
_ARRAY_KEYS = frozenset(("dtype", "shape", "data"))


class CodecError(ValueError):
    """A payload that cannot be decoded (or a value that cannot be encoded).

    Attributes:
        field: dotted path of the offending value ("" for the whole payload).
        rule: short name of the rule broken, e.g. "max_depth", "array_byte_count".
    """

    def __init__(self, message: str, field: str = "", rule: str = "decode_error") -> None:
        super().__init__(f"{field}: {message}" if field else message)
        self.field = field
        self.rule = rule
        self.reason = message


@dataclass(frozen=True)
class Limits:
    """Caps the decoder enforces on untrusted payloads.

    Attributes:
        max_bytes: payload size, bytes.
        max_depth: nesting depth of maps and lists (a binary array counts as one level).
        max_length: items in one list or map, and elements in one binary array.
        max_elements: values in the whole payload (list items, map entries, array elements
            count one each for lists, array elements are counted by ``max_length`` only).
        max_ndim: dimensions of a binary array.
    """

    max_bytes: int = 64 * 1024 * 1024
    max_depth: int = 32
    max_length: int = 1_000_000
    max_elements: int = 2_000_000
    max_ndim: int = 8


DEFAULT_LIMITS = Limits()


def media_type(value: str | None) -> str | None:
    """The canonical media type of a Content-Type / Accept item (parameters dropped), or None
    when it is neither JSON nor msgpack."""
    if value is None:
        return None
    base = value.split(";", 1)[0].strip().lower()
    if base == JSON or (base.startswith("application/") and base.endswith("+json")):
        return JSON
    if base in MSGPACK_TYPES:
        return MSGPACK
    return None


def negotiate(accept: str | None, default: str = JSON) -> str | None:
    """The response media type for an ``Accept`` header: JSON or msgpack, honouring q-values;
    ``default`` when the header is missing or allows anything; None when nothing acceptable."""
    if accept is None or not accept.strip():
        return default
    best: tuple[float, int, str] | None = None
    for position, item in enumerate(accept.split(",")):
        parts = [p.strip() for p in item.split(";")]
        base = parts[0].lower()
        quality = 1.0
        for param in parts[1:]:
            key, _, val = param.partition("=")
            if key.strip() == "q":
                try:
                    quality = float(val)
                except ValueError:
                    quality = 0.0
        if not (quality > 0):
            continue
        if base in ("*/*", "application/*"):
            candidate: str | None = default
        else:
            candidate = media_type(base)
        if candidate is None:
            continue
        if best is None or (quality, -position) > (best[0], -best[1]):
            best = (quality, position, candidate)
    return None if best is None else best[2]


# ---------------------------------------------------------------------------------- encoding


def _msgpack_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return encode_array(value)
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, tuple | set | frozenset):
        return list(value)
    raise TypeError(f"cannot encode {type(value).__name__} in msgpack")


def encode_array(array: np.ndarray[Any, Any]) -> dict[str, Any]:
    """The binary msgpack form of ``array``: ``{dtype, shape, data}``, little-endian, C order."""
    dtype = array.dtype
    if dtype.kind not in "biuf":
        raise CodecError(f"cannot encode arrays of dtype {dtype}", rule="array_dtype")
    little = dtype.newbyteorder("<") if dtype.byteorder == ">" else dtype
    name = "bool" if dtype.kind == "b" else little.name
    data = np.ascontiguousarray(array, dtype=little).tobytes()
    return {"dtype": name, "shape": list(array.shape), "data": data}


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, tuple | set | frozenset):
        return list(value)
    if isinstance(value, bytes):
        raise TypeError("bytes cannot be encoded in JSON")
    raise TypeError(f"cannot encode {type(value).__name__} in JSON")


def encode(value: Any, media: str = JSON) -> bytes:
    """``value`` (a pydantic model or plain data with numpy arrays) as JSON or msgpack bytes.

    Raises:
        CodecError: for an unknown media type, non-finite floats in JSON, or values that
            neither format can carry.
    """
    kind = media_type(media)
    if kind is None:
        raise CodecError(f"unsupported media type {media!r}", rule="media_type")
    try:
        if kind == JSON:
            if isinstance(value, BaseModel):
                return value.model_dump_json(exclude_none=False).encode()
            return json.dumps(
                value, default=_json_default, allow_nan=False, separators=(",", ":")
            ).encode()
        data = value.model_dump(mode="python") if isinstance(value, BaseModel) else value
        packed: bytes = msgpack.packb(data, default=_msgpack_default, use_bin_type=True)
        return packed
    except CodecError:
        raise
    except (TypeError, ValueError, OverflowError) as exc:
        raise CodecError(f"cannot encode: {exc}", rule="encode_error") from None


# ---------------------------------------------------------------------------------- decoding


def _within(exc: CodecError, key: str | int) -> CodecError:
    """``exc`` raised inside ``key`` of a container, its field prefixed with that key (the
    paths are built only on the way out of a refused payload, not for every value)."""
    if exc.rule == "max_elements":  # the whole payload's count: no field
        return exc
    field = f"{key}.{exc.field}" if exc.field else str(key)
    return CodecError(exc.reason, field, exc.rule)


def _decode_array(node: Mapping[str, Any], limits: Limits) -> Any:
    dtype_name, shape, data = node["dtype"], node["shape"], node["data"]
    if not isinstance(dtype_name, str) or dtype_name not in DTYPES:
        raise CodecError(
            f"binary array dtype must be one of {sorted({d.name for d in DTYPES.values()})} "
            f"(little-endian), got {str(dtype_name)[:40]!r}",
            rule="array_dtype",
        )
    if not isinstance(data, bytes | bytearray):
        raise CodecError("binary array data must be bytes", rule="array_data")
    if (
        not isinstance(shape, list)
        or len(shape) > limits.max_ndim
        or not all(type(d) is int and 0 <= d <= limits.max_length for d in shape)
    ):
        raise CodecError(
            f"binary array shape must be a list of at most {limits.max_ndim} integers, each in "
            f"[0, {limits.max_length}]",
            rule="array_shape",
        )
    count = math.prod(shape)
    if count > limits.max_length:
        raise CodecError(
            f"binary array has {count} elements, more than {limits.max_length}",
            rule="array_too_large",
        )
    dtype = DTYPES[dtype_name]
    expected = count * dtype.itemsize
    if len(data) != expected:
        raise CodecError(
            f"binary array data has {len(data)} bytes, but shape {shape} of {dtype.name} needs "
            f"{expected}",
            rule="array_byte_count",
        )
    try:
        array = np.frombuffer(bytes(data), dtype=dtype).reshape(shape)
    except ValueError as exc:  # numpy's own dimension limits (e.g. a huge zero-size shape)
        raise CodecError(f"binary array shape {shape} is not allowed: {exc}",
                         rule="array_shape") from None  # fmt: skip
    if dtype.byteorder == "<" and np.little_endian is False:  # pragma: no cover - big-endian
        array = array.astype(dtype.newbyteorder("="))
    return array


#: The scalar types a payload may hold (None too).
_SCALARS = frozenset((float, int, str, bool, bytes))


class _Walk:
    """One payload's check (depth, lengths, types, the element budget) and restore (binary-
    array maps → numpy arrays), in place, recursive: the depth is capped at ``max_depth``."""

    __slots__ = ("budget", "limits", "max_depth", "max_length")

    def __init__(self, limits: Limits) -> None:
        self.limits = limits
        self.budget = limits.max_elements
        self.max_depth, self.max_length = limits.max_depth, limits.max_length

    def refuse(self, value: dict[Any, Any] | list[Any], depth: int) -> CodecError:
        """The error of a map or list too deep or too long, or past the element budget."""
        kind = "map" if type(value) is dict else "list"
        if depth >= self.max_depth:
            return CodecError(f"nested deeper than {self.max_depth} levels", rule="max_depth")
        if len(value) > self.max_length:
            what = "entries" if kind == "map" else "items"
            return CodecError(
                f"{kind} has {len(value)} {what}, more than {self.max_length}", rule="max_length"
            )
        return CodecError(
            f"payload holds more than {self.limits.max_elements} values", rule="max_elements"
        )

    def value(self, value: Any, depth: int) -> Any:
        """``value`` checked, restored in place (a binary array: the numpy array)."""
        kind = type(value)
        if kind is dict or kind is list:
            self.budget -= len(value)
            if depth >= self.max_depth or len(value) > self.max_length or self.budget < 0:
                raise self.refuse(value, depth)
        if kind is dict:
            if (
                len(value) == 3
                and value.keys() == _ARRAY_KEYS
                and isinstance(value["data"], bytes | bytearray)
            ):
                return _decode_array(value, self.limits)
            for k, v in value.items():
                if type(k) is not str:
                    raise CodecError(
                        f"map keys must be strings, got {type(k).__name__}", rule="map_key"
                    )
                if type(v) in _SCALARS or v is None:
                    continue
                try:
                    value[k] = self.value(v, depth + 1)
                except CodecError as exc:
                    raise _within(exc, k) from None
            return value
        if kind is list:
            for i, v in enumerate(value):
                if type(v) in _SCALARS or v is None:
                    continue
                try:
                    value[i] = self.value(v, depth + 1)
                except CodecError as exc:
                    raise _within(exc, i) from None
            return value
        if kind in _SCALARS or value is None:
            return value
        raise CodecError(f"unsupported value of type {kind.__name__}", rule="unsupported_type")


def _restore(root: Any, limits: Limits) -> Any:
    """Check depth, lengths and types; turn binary-array maps into numpy arrays."""
    try:
        return _Walk(limits).value(root, 0)
    except RecursionError:  # only with a max_depth near the interpreter's recursion limit
        raise CodecError(
            f"nested deeper than {limits.max_depth} levels", rule="max_depth"
        ) from None


def _reject_ext(code: int, data: bytes) -> Any:
    raise CodecError(f"msgpack extension type {code} is not allowed", rule="unsupported_type")


def decode(
    data: bytes | bytearray | memoryview, media: str = MSGPACK, limits: Limits | None = None
) -> Any:
    """Plain Python data (dicts, lists, numbers, strings, numpy arrays) from JSON or msgpack.

    Raises:
        CodecError: for anything that is not a well-formed payload within ``limits``; the only
            exception this function raises.
    """
    lim = limits or DEFAULT_LIMITS
    kind = media_type(media)
    if kind is None:
        raise CodecError(f"unsupported media type {media!r}", rule="media_type")
    raw = bytes(data)
    if len(raw) > lim.max_bytes:
        raise CodecError(
            f"payload has {len(raw)} bytes, more than {lim.max_bytes}", rule="max_bytes"
        )
    try:
        if kind == JSON:
            value = json.loads(raw)
        else:
            value = msgpack.unpackb(
                raw,
                raw=False,
                use_list=True,
                strict_map_key=False,
                ext_hook=_reject_ext,
                timestamp=0,
                max_str_len=lim.max_bytes,
                max_bin_len=lim.max_bytes,
                max_array_len=lim.max_length,
                max_map_len=lim.max_length,
            )
    except CodecError:
        raise
    except (RecursionError, msgpack.exceptions.StackError):
        raise CodecError(f"nested deeper than {lim.max_depth} levels", rule="max_depth") from None
    except (ValueError, TypeError, UnicodeDecodeError, OverflowError, MemoryError) as exc:
        name = "JSON" if kind == JSON else "msgpack"
        raise CodecError(f"malformed {name}: {str(exc)[:200]}", rule="malformed") from None
    except Exception as exc:  # msgpack's own exceptions (ExtraData, FormatError, StackError)
        raise CodecError(f"malformed msgpack: {str(exc)[:200]}", rule="malformed") from None
    return _restore(value, lim)
