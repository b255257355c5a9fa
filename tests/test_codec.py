"""Every message type round-trips through msgpack exactly, arrays included (dtype and shape)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common import codec, messages as m
from common.message import Message
from common.message_examples import EXAMPLES


def test_every_message_type_has_an_example():
    assert set(Message.REGISTRY.values()) - set(EXAMPLES) == set()


@pytest.mark.parametrize("msg", list(EXAMPLES.values()), ids=lambda msg: type(msg).__name__)
def test_round_trip_is_exact(msg):
    decoded = type(msg).decode(msg.encode())
    assert decoded == msg
    for f in dataclasses.fields(msg):
        a, b = getattr(msg, f.name), getattr(decoded, f.name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


@pytest.mark.parametrize("dtype", ["<f4", "<f8", "<i4", "<i8", "|u1", "<u2", "|b1"])
def test_codec_keeps_dtype_and_shape(dtype):
    a = (np.arange(24) % 2).astype(dtype).reshape(2, 3, 4)
    b = codec.unpack(codec.pack({"a": a}))["a"]
    assert b.dtype == a.dtype and b.shape == a.shape and np.array_equal(a, b)


def test_codec_refuses_object_arrays():
    with pytest.raises(m.KpamError) as err:
        codec.pack(np.array([object()]))
    assert err.value.code is m.ErrorCode.INVALID_FIELD
