"""The codec in-process: binary arrays, round trips, decode errors naming field and rule,
Accept negotiation, fuzzing (with the wire schema behind it), no torch."""

from __future__ import annotations

import contextlib
import math
import subprocess
import sys
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from sqpd.client import codec
from sqpd.client.schema import PredictRequest, RecognizeRequest, RepulseRequest


def test_client_modules_do_not_import_torch() -> None:
    code = (
        "import sys; import sqpd.client.schema, sqpd.client.codec; "
        "assert 'torch' not in sys.modules, 'torch imported'; print('ok')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "ok"


@pytest.mark.parametrize("dtype", ["float32", "float64", "int32", "uint8", "bool"])
def test_binary_arrays_round_trip(dtype: str) -> None:
    array = (np.arange(24).reshape(2, 3, 4) % 2).astype(dtype)
    packed = codec.encode({"a": array, "n": [1, 2.5, "x", None]}, codec.MSGPACK)
    raw = msgpack.unpackb(packed)
    assert raw["a"]["dtype"] == dtype
    assert raw["a"]["shape"] == [2, 3, 4]
    assert len(raw["a"]["data"]) == array.nbytes
    back = codec.decode(packed)
    np.testing.assert_array_equal(back["a"], array)
    assert back["n"] == [1, 2.5, "x", None]


def test_big_endian_and_strided_arrays_are_sent_little_endian_row_major() -> None:
    array = np.arange(12, dtype=">f8").reshape(3, 4).T
    raw = msgpack.unpackb(codec.encode(array, codec.MSGPACK))
    assert raw["dtype"] == "float64"
    assert raw["shape"] == [4, 3]
    np.testing.assert_array_equal(np.frombuffer(raw["data"], "<f8").reshape(4, 3), array)


def test_decode_errors_name_the_field_and_rule() -> None:
    bad = {"a": [{"b": {"dtype": "float32", "shape": [3], "data": b"\0" * 8}}]}
    with pytest.raises(codec.CodecError) as info:
        codec.decode(codec.encode(bad, codec.MSGPACK))
    assert info.value.field == "a.0.b"
    assert info.value.rule == "array_byte_count"
    deep: Any = 1
    for _ in range(40):
        deep = [deep]
    with pytest.raises(codec.CodecError) as info:
        codec.decode(codec.encode(deep, codec.MSGPACK))
    assert info.value.rule == "max_depth"
    with pytest.raises(codec.CodecError) as info:
        codec.decode(b"[" * 100_000, codec.JSON)
    with pytest.raises(codec.CodecError) as info:
        codec.decode(b"\x91" * 100_000)
    assert info.value.rule == "max_depth"
    with pytest.raises(codec.CodecError) as info:
        codec.decode(msgpack.packb({1: 2}))
    assert info.value.rule == "map_key"
    with pytest.raises(codec.CodecError) as info:
        codec.decode(msgpack.packb(msgpack.ExtType(5, b"x")))
    assert info.value.rule == "unsupported_type"
    with pytest.raises(codec.CodecError) as info:
        codec.decode(b"x" * 100, limits=codec.Limits(max_bytes=10))
    assert info.value.rule == "max_bytes"
    with pytest.raises(codec.CodecError):
        codec.encode({"x": math.nan}, codec.JSON)


@pytest.mark.parametrize(
    "shape", [[0, 2**63], [0, 1_000_001], [0] + [1_000_000] * 7], ids=["2**63", "1e6+1", "7x1e6"]
)
def test_zero_size_arrays_of_absurd_shapes_are_codec_errors(shape: list[int]) -> None:
    # Zero elements and zero bytes, so only the dimensions are wrong (numpy's reshape used to
    # raise its own ValueError here).
    payload = codec.encode({"p": {"dtype": "float32", "shape": shape, "data": b""}}, codec.MSGPACK)
    with pytest.raises(codec.CodecError) as info:
        codec.decode(payload)
    assert (info.value.field, info.value.rule) == ("p", "array_shape")


def test_accept_negotiation() -> None:
    assert codec.negotiate(None) == codec.JSON
    assert codec.negotiate("application/msgpack") == codec.MSGPACK
    assert codec.negotiate("application/json;q=0.4, application/x-msgpack") == codec.MSGPACK
    assert codec.negotiate("text/html, */*;q=0.1") == codec.JSON
    assert codec.negotiate("text/html") is None
    assert codec.negotiate("application/msgpack;q=0") is None


def _tree() -> st.SearchStrategy[Any]:
    leaf = (
        st.none() | st.booleans() | st.floats() | st.integers(-(2**63), 2**64 - 1)
        | st.text(max_size=10) | st.binary(max_size=32)
    )  # fmt: skip
    keys = st.sampled_from(["dtype", "shape", "data", "points", "objects", "size"]) | st.text(
        max_size=5
    )
    arrays = st.fixed_dictionaries(
        {
            "dtype": st.sampled_from(["float32", "<f8", "int8", "bool", "c8", "", "float32 "]),
            "shape": st.lists(st.integers(-2, 5), max_size=4)
            | st.integers(-(2**63), 2**63 - 1)
            | st.text(max_size=3),
            "data": st.binary(max_size=64),
        }
    )
    return st.recursive(
        leaf | arrays,
        lambda children: (
            st.lists(children, max_size=5) | st.dictionaries(keys, children, max_size=5)
        ),
        max_leaves=30,
    )


@settings(max_examples=400, deadline=None)
@given(data=st.binary(max_size=256))
def test_fuzz_decoder_random_bytes(data: bytes) -> None:
    for media in (codec.MSGPACK, codec.JSON):
        with contextlib.suppress(codec.CodecError):
            codec.decode(data, media)


@settings(max_examples=400, deadline=None)
@given(tree=_tree(), cut=st.integers(0, 64), flip=st.integers(0, 255))
def test_fuzz_decoder_structured_and_corrupted(tree: Any, cut: int, flip: int) -> None:
    packed = msgpack.packb(tree, use_bin_type=True)
    mutated = bytearray(packed[: max(0, len(packed) - cut)])
    if mutated:
        mutated[flip % len(mutated)] ^= 0xFF
    for payload in (packed, bytes(mutated)):
        try:
            value = codec.decode(payload)
        except codec.CodecError:
            continue
        for model in (RepulseRequest, RecognizeRequest, PredictRequest):
            try:
                model.model_validate(value)
            except ValidationError as exc:
                exc.errors(include_url=False, include_context=False, include_input=False)
