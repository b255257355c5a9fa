"""Decoding turns every kind of bad input into a typed error naming what was wrong."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from common import codec
from common.errors import ErrorCode, KpamError
from common.messages import ControlMode, FuseRequest, ObjectSpec, RenderRequest, RobotState, StepRequest
from common.message_examples import EXAMPLES


def wire(msg):
    return msg.to_wire()


def decode_error(cls, payload: bytes, **kw) -> KpamError:
    with pytest.raises(KpamError) as err:
        cls.decode(payload, **kw)
    return err.value


def test_malformed_msgpack():
    assert decode_error(StepRequest, b"\xc1\xff garbage").code is ErrorCode.MALFORMED


def test_not_a_map():
    assert decode_error(StepRequest, codec.pack([1, 2, 3])).code is ErrorCode.MALFORMED


def test_wrong_schema_version():
    d = wire(EXAMPLES[StepRequest])
    d["_v"] = 99
    err = decode_error(StepRequest, codec.pack(d))
    assert err.code is ErrorCode.WRONG_VERSION and "99" in err.message


def test_wrong_message_type():
    err = decode_error(StepRequest, EXAMPLES[RenderRequest].encode())
    assert err.code is ErrorCode.WRONG_TYPE and "RenderRequest" in err.message


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_or_inf_in_array(bad):
    d = wire(EXAMPLES[StepRequest])
    d["targets"] = d["targets"].copy()
    d["targets"][1, 3] = bad
    err = decode_error(StepRequest, codec.pack(d))
    assert err.code is ErrorCode.NOT_FINITE and "targets" in err.message


def test_nan_in_scalar():
    d = wire(EXAMPLES[RobotState])
    d["time"] = float("nan")
    assert decode_error(RobotState, codec.pack(d)).code is ErrorCode.NOT_FINITE


def test_wrong_shape():
    d = wire(EXAMPLES[StepRequest])
    d["targets"] = np.zeros((3, 6))
    err = decode_error(StepRequest, codec.pack(d))
    assert err.code is ErrorCode.INVALID_FIELD and "(N, 7)" in err.message


def test_rows_must_agree():
    d = wire(EXAMPLES[StepRequest])
    d["gripper_width"] = np.zeros(2)
    assert decode_error(StepRequest, codec.pack(d)).code is ErrorCode.INVALID_FIELD


def test_wrong_dtype():
    d = wire(EXAMPLES[RenderRequest])
    d["width"] = "wide"
    assert decode_error(RenderRequest, codec.pack(d)).code is ErrorCode.INVALID_FIELD


def test_out_of_range_number():
    d = wire(EXAMPLES[RenderRequest])
    d["width"] = 100_000
    assert decode_error(RenderRequest, codec.pack(d)).code is ErrorCode.OUT_OF_LIMITS


def test_missing_and_unknown_fields():
    d = wire(EXAMPLES[RenderRequest])
    del d["camera"]
    assert "camera" in decode_error(RenderRequest, codec.pack(d)).message
    d = wire(EXAMPLES[RenderRequest])
    d["colour"] = "red"
    assert "colour" in decode_error(RenderRequest, codec.pack(d)).message


def test_unknown_enum_value():
    d = wire(EXAMPLES[StepRequest])
    d["mode"] = "telekinesis"
    err = decode_error(StepRequest, codec.pack(d))
    assert err.code is ErrorCode.INVALID_FIELD and "telekinesis" in err.message


def test_not_a_rigid_transform():
    d = wire(EXAMPLES[ObjectSpec])
    d["X_WO"] = np.diag([2.0, 1.0, 1.0, 1.0])
    assert decode_error(ObjectSpec, codec.pack(d)).code is ErrorCode.INVALID_FIELD


def test_oversize_payload():
    payload = EXAMPLES[StepRequest].encode()
    assert decode_error(StepRequest, payload, max_bytes=len(payload) - 1).code is ErrorCode.OVERSIZE


def test_array_extension_lies_about_its_size():
    ext = msgpack.ExtType(codec.NDARRAY_EXT, msgpack.packb(["<f8", [7], b"\x00" * 8]))
    d = wire(EXAMPLES[StepRequest])
    d["targets"] = ext
    payload = msgpack.packb(d, default=codec._default, use_bin_type=True)
    assert decode_error(StepRequest, payload).code is ErrorCode.MALFORMED


@pytest.mark.parametrize("build, says", [
    (lambda: FuseRequest("mug", {"top_center": np.ones((2, 3))}, np.zeros((10, 3))), "the mug keypoints are"),
    (lambda: FuseRequest("banana", {"top_center": np.ones((2, 3))}, np.zeros((10, 3))), "unknown object category 'banana'"),
    (lambda: StepRequest(ControlMode.VELOCITY, np.zeros((3, 7)), still_from=1), "needs position mode"),
    (lambda: StepRequest(ControlMode.POSITION, np.zeros((3, 7)), still_from=3), "fewer than the 3 targets"),
    (lambda: StepRequest(ControlMode.POSITION, np.zeros((3, 7)), still_dq=0.0), "still_dq"),
])
def test_new_fields_are_checked_against_each_other(build, says):
    with pytest.raises(KpamError) as err:
        build()
    assert err.value.code in (ErrorCode.INVALID_FIELD, ErrorCode.OUT_OF_LIMITS) and says in err.value.message
