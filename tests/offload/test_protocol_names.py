"""A learn frame's place and visit names follow the dataset's rule (vision.names), so
a place taught can always be exported; a name against it is refused naming the rule."""

from __future__ import annotations

import re

import msgpack
import pytest
from pydantic import ValidationError

from offload.codec import WireError, decode
from offload.protocol import Frame
from vision.names import NAME_RULE

HEADER = {
    "v": 2,
    "kind": "frame",
    "sweep_id": "teach-1",
    "seq": 0,
    "mode": "learn",
    "place": "kitchen",
    "visit": "A",
    "heading_deg": 0.0,
    "width": 4,
    "height": 2,
    "nbytes": 3,
}


@pytest.mark.parametrize(
    "field, name", [("place", "my kitchen"), ("place", "küche"), ("visit", "B 2")]
)
def test_a_learn_named_against_the_rule_is_refused_naming_it_and_the_rule(field, name):
    with pytest.raises(ValidationError, match=re.escape(f"bad {field} name {name!r}: {NAME_RULE}")):
        Frame.model_validate({**HEADER, field: name})


def test_the_worker_answers_such_a_learn_bad_message_naming_the_rule():
    parts = [msgpack.packb({**HEADER, "place": "my kitchen"}), b"abc"]
    with pytest.raises(WireError) as info:
        decode(parts, requests_only=True)
    assert "bad_message" == info.value.code
    assert f"place: Value error, bad place name 'my kitchen': {NAME_RULE}" in str(info.value)


def test_a_learn_named_by_the_rule_is_taken():
    frame = Frame.model_validate({**HEADER, "visit": "20261217T093000"})
    assert ("kitchen", "20261217T093000") == (frame.place, frame.visit)
