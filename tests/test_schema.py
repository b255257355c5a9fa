"""The generated JSON Schema and message page are current, and they agree with the decoder on examples."""

from __future__ import annotations

import json

import jsonschema
import numpy as np
import pytest

from common import codec
from common.message_examples import EXAMPLES
from common.messages import ResetRequest, RobotState, ServoCommand
from common.schema import MESSAGES_DOC, SCHEMA_PATH, messages_markdown, schema_document, to_json

DOC = schema_document()


def validator(name: str) -> jsonschema.Draft202012Validator:
    return jsonschema.Draft202012Validator({**DOC, "$ref": f"#/$defs/{name}"})


def json_view(msg) -> dict:
    return json.loads(json.dumps(to_json(codec.unpack(msg.encode()))))


def test_the_checked_in_schema_and_page_are_current():
    assert json.loads(SCHEMA_PATH.read_text()) == json.loads(json.dumps(DOC)), "run `python -m common.schema`"
    assert MESSAGES_DOC.read_text() == messages_markdown(DOC), "run `python -m common.schema`"


@pytest.mark.parametrize("msg", list(EXAMPLES.values()), ids=lambda msg: type(msg).__name__)
def test_every_example_validates_against_its_schema(msg):
    validator(type(msg).__name__).validate(json_view(msg))


@pytest.mark.parametrize("msg_type,change", [
    (ResetRequest, {"world_id": "$x"}),
    (ServoCommand, {"sim": "a/b"}),
    (ServoCommand, {"_v": True}),
    (ServoCommand, {"extra": 1}),
    (RobotState, {"q": {"dtype": "<f8", "shape": [7], "data": ["nan"] * 7}}),
    (RobotState, {"q": {"dtype": "<f8", "shape": [6], "data": [0.0] * 6}}),
], ids=["world-chunk", "sim-slash", "bool-version", "unknown-field", "nan", "shape"])
def test_what_the_decoder_refuses_the_schema_refuses(msg_type, change):
    view = json_view(EXAMPLES[msg_type])
    view.update(change)
    assert not validator(msg_type.__name__).is_valid(view)


def test_the_json_view_spells_out_arrays_and_non_finite_values():
    view = to_json(codec.unpack(EXAMPLES[RobotState].encode()))
    assert view["q"] == {"dtype": "<f8", "shape": [7], "data": np.linspace(-1, 1, 7).tolist()}
    assert to_json(np.array([np.nan, np.inf, 1.0]))["data"] == ["nan", "inf", 1.0]
