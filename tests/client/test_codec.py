"""The codec and the wire schema in-process: round trips, hard caps, fuzzing, no torch."""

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
from sqpd.client.schema import (
    MAX_OBJECTS,
    MAX_POINTS,
    PredictRequest,
    Push,
    RecognizeRequest,
    RepulseRequest,
)
from tests.service.helpers import scene_objects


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


def test_points_travel_binary_and_as_lists_alike() -> None:
    points = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32)
    binary = codec.decode(codec.encode({"point_cloud": {"points": points}}, codec.MSGPACK))
    nested = codec.decode(codec.encode({"point_cloud": {"points": points.tolist()}}, codec.MSGPACK))
    as_json = codec.decode(
        codec.encode({"point_cloud": {"points": points}}, codec.JSON), codec.JSON
    )
    for data in (binary, nested, as_json):
        request = RecognizeRequest.model_validate(data)
        np.testing.assert_array_equal(request.point_cloud.points, points)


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


def test_accept_negotiation() -> None:
    assert codec.negotiate(None) == codec.JSON
    assert codec.negotiate("application/msgpack") == codec.MSGPACK
    assert codec.negotiate("application/json;q=0.4, application/x-msgpack") == codec.MSGPACK
    assert codec.negotiate("text/html, */*;q=0.1") == codec.JSON
    assert codec.negotiate("text/html") is None
    assert codec.negotiate("application/msgpack;q=0") is None


def test_hard_caps_hold_without_a_context() -> None:
    objects = scene_objects(1, seed=0) * (MAX_OBJECTS + 1)
    with pytest.raises(ValidationError) as info:
        RepulseRequest.model_validate({"objects": objects})
    assert info.value.errors()[0]["loc"] == ("objects",)
    RepulseRequest.model_validate({"objects": objects[:MAX_OBJECTS]})
    points = np.zeros((MAX_POINTS + 1, 3), np.float32)
    with pytest.raises(ValidationError) as info:
        RecognizeRequest.model_validate({"point_cloud": {"points": points}})
    assert info.value.errors()[0]["type"] == "too_many_points"
    RecognizeRequest.model_validate({"point_cloud": {"points": points[:MAX_POINTS]}})
    with pytest.raises(ValidationError):  # a context cannot raise the hard cap
        RepulseRequest.model_validate({"objects": objects}, context={"max_objects": 100})


def test_push_direction_is_normalised_in_the_table_plane() -> None:
    push = Push.model_validate({"start": [0, 0, 0], "direction": [3.0, 4.0, 0.01]})
    assert push.direction == pytest.approx((0.6, 0.8, 0.0))
    request = PredictRequest.model_validate(
        {"objects": scene_objects(2, seed=1), "push": {"start": [0, 0, 0], "direction": [0, 2, 0]}}
    )
    assert request.push.direction == (0.0, 1.0, 0.0)
    assert request.repulsion is True
    assert request.table_z is None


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
