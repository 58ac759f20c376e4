"""Message schemas: strict decoding, validation on send, key helpers, exported JSON Schemas."""

import json
import math

import jsonschema
import msgspec
import pytest
from hypothesis import given
from hypothesis import strategies as st

from schemas import (
    MESSAGE_TYPES,
    TOPICS,
    Keys,
    PlantState,
    SchemaError,
    WheelForces,
    decode,
    encode,
    key_for,
    relative,
    type_for,
    validate,
)
from schemas import export as schema_export

GOOD_CMD = b'{"stamp_ns": 5000000, "seq": 3, "f1": 1.5, "f2": -2.0, "f3": 0.25, "mode": "track"}'


def test_round_trip_every_topic_type():
    for rel, tp in TOPICS.items():
        assert type_for(rel) is tp
    msg = PlantState(stamp_ns=10, X=(1.0, 2.0, 0.5), Xdot=(0.1, 0.0, -0.2))
    assert decode(PlantState, encode(msg)) == msg


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\x00\xffgarbage", "malformed"),
        (b'{"stamp_ns": 1, "f1": NaN, "f2": 0, "f3": 0}', "malformed"),
        (b'{"stamp_ns": 1, "f1": Infinity, "f2": 0, "f3": 0}', "malformed"),
        (b'{"stamp_ns": 1, "f1": 1e999, "f2": 0, "f3": 0}', "out of range"),
        (b'{"stamp_ns": 1, "f1": null, "f2": 0, "f3": 0}', "got `null`"),
        (b'{"stamp_ns": 1, "f1": "1.0", "f2": 0, "f3": 0}', "got `str`"),
        (b'{"stamp_ns": 1, "f2": 0, "f3": 0}', "missing required field `f1`"),
        (b'{"stamp_ns": 1, "f1": 0, "f2": 0, "f3": 0, "f4": 0}', "unknown field `f4`"),
        (b'{"stamp_ns": -1, "f1": 0, "f2": 0, "f3": 0}', ">= 0"),
        (b'{"stamp_ns": 1, "f1": 0, "f2": 0, "f3": 0, "mode": "fly"}', "Invalid enum value"),
    ],
)
def test_wheel_forces_rejects_bad_payloads(payload, reason):
    with pytest.raises(SchemaError, match=reason):
        decode(WheelForces, payload)


def test_vector_length_and_type_checked():
    good = {"stamp_ns": 1, "X": [0, 0, 0], "Xdot": [0, 0, 0]}
    decode(PlantState, json.dumps(good).encode())
    with pytest.raises(SchemaError, match="length 3"):
        decode(PlantState, json.dumps({**good, "X": [0, 0]}).encode())
    with pytest.raises(SchemaError, match="length 3"):
        decode(PlantState, json.dumps({**good, "Xdot": [0, 0, 0, 0]}).encode())
    with pytest.raises(SchemaError, match="Expected `array`"):
        decode(PlantState, json.dumps({**good, "X": 3.0}).encode())


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_encode_refuses_non_finite(bad):
    # msgspec alone would send NaN as null; the sender must refuse it.
    with pytest.raises(SchemaError, match="f2"):
        encode(WheelForces(stamp_ns=1, f1=0.0, f2=bad, f3=0.0))
    with pytest.raises(SchemaError):
        validate(PlantState(stamp_ns=1, X=(0.0, bad, 0.0), Xdot=(0.0, 0.0, 0.0)))


@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=3, max_size=3))
def test_any_float_triple_encodes_iff_finite(values):
    msg = WheelForces(stamp_ns=0, f1=values[0], f2=values[1], f3=values[2])
    finite = all(math.isfinite(v) and abs(v) <= 1e6 for v in values)
    if finite:
        assert decode(WheelForces, encode(msg)) == msg
    else:
        with pytest.raises(SchemaError):
            encode(msg)


def test_keys():
    k = Keys("r1")
    assert k["cmd/wheels"] == "cushion/r1/cmd/wheels" == key_for("r1", "cmd/wheels")
    assert relative("r1", k["state/plant"]) == "state/plant"
    assert k.all == "cushion/r1/**"
    assert k.alive("twin") == "cushion/r1/alive/twin"
    assert type_for("diag/twin").__name__ == "ServiceStatus"
    for bad in ("R1", "", "a/b", "x" * 40):
        with pytest.raises(ValueError, match="robot id"):
            Keys(bad)
    with pytest.raises(ValueError):
        type_for("cmd/unknown")


def test_exported_json_schemas_are_fresh():
    stale = schema_export.stale()
    assert not stale, f"stale JSON Schemas: {stale}; run `cushion schemas export`"


def test_stale_detection_can_fail(tmp_path):
    schema_export.export(tmp_path)
    assert schema_export.stale(tmp_path) == []
    (tmp_path / "WheelForces.json").write_text("{}")
    assert schema_export.stale(tmp_path) == ["WheelForces"]


@pytest.mark.parametrize("name", sorted(MESSAGE_TYPES))
def test_json_schema_accepts_valid_and_rejects_invalid(name):
    tp = MESSAGE_TYPES[name]
    schema = json.loads((schema_export.JSON_DIR / f"{name}.json").read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    sample = _sample(tp)
    jsonschema.validate(json.loads(encode(sample)), schema)
    bad = json.loads(encode(sample))
    bad["stamp_ns"] = -5
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, schema)


def _sample(tp):
    """A valid instance of any message type, built from its required fields."""
    values = {"stamp_ns": 7}
    for f in msgspec.structs.fields(tp):
        if f.required and f.name not in values:
            values[f.name] = {
                "x": 1.0, "y": 2.0, "theta": 0.1, "d_left": 1.0, "d_front": 2.0, "d_right": 3.0, "width": 4,
                "height": 3, "data": b"\xff\xd8", "Xd": (0.0, 0.0, 0.0), "Xd_dot": (0.5, 0.0, 0.0),
                "Xd_ddot": (0.0, 0.0, 0.0), "m": 60.0, "kp": (-1.0, -1.0, -1.0), "kd": (-1.0, -1.0, -1.0),
                "a": 0.5, "f1": 1.0, "f2": 2.0, "f3": 3.0, "X": (0.0, 0.0, 0.0), "Xdot": (0.0, 0.0, 0.0),
                "theta_dot": 0.1, "margin": 0.4, "peak": 0.2, "engaged": True, "service": "twin",
                "reason": "not_found", "std": (0.01,) * 6,
                "plant": "twin", "epoch": 1, "step": "stand_down", "request_ns": 5, "ok": True,
                "window_s": 0.05, "accel": (0.0, 0.0, 0.0), "wheel_force": (0.0, 0.0, 0.0),
                "unexplained": (0.0, 0.0, 0.0), "unexplained_max": 0.0, "m_model": 60.0, "m_fit": 60.0,
                "m_est": 60.0, "m_std": 1.0,
            }[f.name]
    return tp(**values)


U64_FIELDS = [("WheelForces", "stamp_ns"), ("WheelForces", "seq"), ("PlantState", "stamp_ns"),
              ("Reference", "stamp_ns"), ("Reference", "next_ns"), ("SafetyStatus", "worst_stamp_ns")]


@pytest.mark.parametrize(("name", "field"), U64_FIELDS)
def test_stamps_and_seq_are_u64(name, field):
    # JSON integers have no size and msgspec decodes any of them: 2^64 - 1 is the largest stamp.
    from schemas.messages import U64_MAX

    tp = MESSAGE_TYPES[name]
    schema = json.loads((schema_export.JSON_DIR / f"{name}.json").read_text())
    base = json.loads(encode(_sample(tp)))
    ok = decode(tp, json.dumps({**base, field: U64_MAX}).encode())
    assert getattr(ok, field) == U64_MAX == 2**64 - 1
    jsonschema.validate({**base, field: U64_MAX}, schema)
    for bad in (2**64, 2**64 + 1, 10**30):
        with pytest.raises(SchemaError, match=f"`{field}` must be <= 2"):
            decode(tp, json.dumps({**base, field: bad}).encode())
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate({**base, field: bad}, schema)
    with pytest.raises(ValueError, match="u64"):  # refused at the sender too
        tp(**{**msgspec.structs.asdict(_sample(tp)), field: 2**64})
