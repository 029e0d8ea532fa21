"""schemas/ is generated from the models and must not drift; messages validate against it."""

from __future__ import annotations

import base64
import json
import re
from pathlib import Path

import jsonschema
import msgpack
import pytest
import zenoh
from strategies import examples, model_strategy

from bunny import keys
from bunny.codec import encode
from bunny.messages import MESSAGE_TYPES, Message
from bunny_services.tools.schemas import drift

DEFAULT_DIR = Path(__file__).resolve().parents[1] / "schemas"  # this checkout's, not site-packages'


def test_schemas_folder_matches_the_models() -> None:
    assert drift(DEFAULT_DIR) == [], "run `bunny schemas` and commit schemas/"


def _as_json(value: object) -> object:
    """The msgpack body as JSON would carry it: bytes become base64 strings."""
    if isinstance(value, bytes):
        return base64.b64encode(value).decode()
    if isinstance(value, dict):
        return {k: _as_json(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_as_json(v) for v in value]
    return value


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_encoded_messages_validate_against_their_checked_in_schema(cls: type[Message]) -> None:
    schema = json.loads((DEFAULT_DIR / f"{cls.SCHEMA}.json").read_text())
    validator = jsonschema.Draft202012Validator(schema)
    for msg in examples(model_strategy(cls), 10):
        validator.validate(_as_json(msgpack.unpackb(encode(msg))[3]))


def test_a_wrong_shape_or_dtype_fails_schema_validation_too() -> None:
    from bunny.messages import ArmJointCommand

    schema = json.loads((DEFAULT_DIR / "bunny.ArmJointCommand.json").read_text())
    body = msgpack.unpackb(encode(examples(model_strategy(ArmJointCommand), 1)[0]))[3]
    body["q_rad"]["shape"] = [5]  # an arm has 6 or 7 joints
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(_as_json(body), schema)
    body["q_rad"]["shape"], body["q_rad"]["dtype"] = [7], "<f4"
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(_as_json(body), schema)


def test_every_key_of_the_table_is_documented_and_control_keys_are_hidden_from_data() -> None:
    readme = (DEFAULT_DIR / "README.md").read_text()
    documented = set(re.findall(r"^\| `([^`]+)` \|", readme, re.M))
    table = {t.key: t.kind for t in keys.TOPICS} | {r.key: "rpc" for r in keys.RPCS}
    # every row, and no row the table lacks but the liveliness tokens (not messages)
    assert documented - set(table) == {keys.ALIVE_TEMPLATE}
    assert set(table) <= documented
    data = zenoh.KeyExpr(keys.DATA)
    for key, kind in table.items():
        hidden = kind in ("rpc", "stats")
        assert ("/@" in key) == hidden, key
        concrete = zenoh.KeyExpr(key.replace("{side}", "left").replace("{name}", "front")
                                 .replace("{service}", "arm-control").replace("{instance}", "lab1"))
        assert data.intersects(concrete) != hidden, key  # the recorder's bunny/** never sees control keys


def test_a_topic_fills_its_template_and_keeps_its_type_and_qos() -> None:
    left = keys.ARM_COMMAND(side="left")
    assert left.key == "bunny/arm/left/command" and str(left) == left.key
    assert left.type is keys.ARM_COMMAND.type and left.qos == keys.ARM_COMMAND.qos
    assert keys.ARM_COMMAND.pattern == "bunny/arm/*/command"
    assert keys.ALL_STATS.key == "bunny/@stats/*/*"
    with pytest.raises(KeyError):
        keys.ARM_COMMAND(name="front")  # a chunk the template lacks is an error, not a wrong key
