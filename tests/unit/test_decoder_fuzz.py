"""Property-based fuzzing of every message type through the decode paths the services use.

For every key of `schemas.keys.TOPICS` (and `diag/<service>`), hypothesis builds valid messages from
the types' own fields and bounds (read with `msgspec.inspect`, so a new field is fuzzed without
editing this file) and mutations of them: a field out of bounds, NaN/±inf, a wrong JSON type, a
missing required field, an unknown field, integers beyond u64, deep nesting, long strings, truncated
JSON and random bytes. Each payload goes through

- `schemas.codec.decode(type_for(rel), …)`;
- the subscription callback of `services.runtime.bus.Node.subscribe` (the path every node's
  handlers are behind), called without a bus through a stand-in session that captures it;
- the run supervisor's `BusWatch.on_sample` (decodes every key of a run).

Asserted: no exception escapes; a payload is either rejected and counted, or accepted, handed to
the callback once and round-trips (validate, encode, decode); valid messages are accepted and equal
to what was encoded; the mutations that break the schema are rejected. Deterministic
(`derandomize=True`) and bounded (`max_examples`, `deadline`).
"""

from __future__ import annotations

import json

import msgspec
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from msgspec import inspect as mi

from schemas import TOPICS, SchemaError, codec, type_for
from schemas.messages import U64_MAX
from services.run.supervise import BusWatch
from services.runtime.bus import Node, build_config

KEYS = (*TOPICS, "diag/controller")
FUZZ = settings(max_examples=60, deadline=2000, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

# -- strategies from the types ------------------------------------------------------------


def _unwrap(t):
    """(inner type info, is_u64): Metadata carries the u64 bound of Stamp/Seq in its JSON Schema."""
    u64 = False
    while isinstance(t, mi.Metadata):
        u64 = u64 or (t.extra_json_schema or {}).get("maximum") == U64_MAX
        t = t.type
    return t, u64


def _int_bounds(t: mi.IntType, u64: bool) -> tuple[int, int]:
    lo = t.ge if t.ge is not None else (t.gt + 1 if t.gt is not None else -(2**63))
    hi = t.le if t.le is not None else (t.lt - 1 if t.lt is not None else U64_MAX)
    return lo, min(hi, U64_MAX) if u64 else hi


def value_strategy(t) -> st.SearchStrategy:
    """Valid builtin (JSON-ready) values of a msgspec type info."""
    t, u64 = _unwrap(t)
    if isinstance(t, mi.FloatType):
        lo = t.ge if t.ge is not None else t.gt
        hi = t.le if t.le is not None else t.lt
        return st.floats(min_value=lo, max_value=hi, exclude_min=t.gt is not None, exclude_max=t.lt is not None,
                         allow_nan=False, allow_infinity=False)
    if isinstance(t, mi.IntType):
        lo, hi = _int_bounds(t, u64)
        return st.integers(lo, hi)
    if isinstance(t, mi.StrType):
        lo, hi = t.min_length or 0, min(t.max_length if t.max_length is not None else 64, 64)
        if t.pattern:  # no newline: see test_a_name_ending_in_a_newline_is_rejected
            return st.from_regex(t.pattern, fullmatch=True).filter(lambda s: lo <= len(s) <= hi and "\n" not in s)
        return st.text(min_size=lo, max_size=hi)
    if isinstance(t, mi.BoolType):
        return st.booleans()
    if isinstance(t, mi.NoneType):
        return st.none()
    if isinstance(t, mi.LiteralType):
        return st.sampled_from(t.values)
    if isinstance(t, mi.BytesType):
        return st.binary(max_size=48).map(lambda b: msgspec.to_builtins(b))  # base64 text, as JSON carries it
    if isinstance(t, mi.TupleType):
        return st.tuples(*(value_strategy(i) for i in t.item_types)).map(list)
    if isinstance(t, mi.VarTupleType):
        return st.lists(value_strategy(t.item_type), min_size=t.min_length or 0,
                        max_size=min(4, t.max_length if t.max_length is not None else 4))
    if isinstance(t, mi.DictType):
        return st.dictionaries(value_strategy(t.key_type), value_strategy(t.value_type), max_size=4)
    if isinstance(t, mi.UnionType):
        return st.one_of(*(value_strategy(x) for x in t.types))
    if isinstance(t, mi.StructType):  # a nested Struct (e.g. the certificate that travels with the gains)
        return valid_dicts(t.cls)
    raise NotImplementedError(f"no strategy for {t!r}: extend value_strategy")


_OMIT = object()


@st.composite
def valid_dicts(draw, tp) -> dict:
    """A valid message of `tp` as a builtin dict (optional fields sometimes left out)."""
    out = {}
    for f in mi.type_info(tp).fields:
        v = draw(value_strategy(f.type)) if f.required else draw(st.one_of(st.just(_OMIT), value_strategy(f.type)))
        if v is not _OMIT:
            out[f.encode_name] = v
    return out


def _leaves(tp, d: dict):
    """(path, type info, is_u64, JSON kinds the slot accepts) of every scalar in `d`: top-level
    fields and tuple items. For an optional field the type is the non-None member, the kinds the union's."""
    fields = {f.encode_name: f for f in mi.type_info(tp).fields}
    for name, v in d.items():
        t, u64 = _unwrap(fields[name].type)
        kinds = _accepted_kinds(t)
        if isinstance(t, mi.UnionType) and v is not None:
            t, u64 = _unwrap(next(x for x in t.types if not isinstance(_unwrap(x)[0], mi.NoneType)))
        if isinstance(t, mi.TupleType):
            for i, it in enumerate(t.item_types):
                it, iu = _unwrap(it)
                yield (name, i), it, iu, _accepted_kinds(it)
        else:
            yield (name,), t, u64, kinds


def _set(d: dict, path: tuple, value) -> dict:
    d = json.loads(json.dumps(d))  # a deep copy
    if len(path) == 1:
        d[path[0]] = value
    else:
        d[path[0]][path[1]] = value
    return d


def _dump(d) -> bytes:
    return json.dumps(d, allow_nan=True).encode()  # stdlib json writes NaN / Infinity literals


_KINDS = {"str": "x", "list": [], "object": {}, "bool": True, "null": None, "float": 1.5, "int": 7}


def _accepted_kinds(t) -> set[str]:
    """JSON kinds a type info can decode at all (values may still fail its bounds)."""
    if isinstance(t, mi.FloatType):
        return {"float", "int"}
    if isinstance(t, mi.IntType):
        return {"int"}
    if isinstance(t, mi.StrType | mi.LiteralType | mi.BytesType):
        return {"str"}
    if isinstance(t, mi.BoolType):
        return {"bool"}
    if isinstance(t, mi.NoneType):
        return {"null"}
    if isinstance(t, mi.TupleType | mi.VarTupleType):
        return {"list"}
    if isinstance(t, mi.DictType):
        return {"object"}
    if isinstance(t, mi.UnionType):
        return set().union(*(_accepted_kinds(_unwrap(x)[0]) for x in t.types))
    return set()


@st.composite
def mutated(draw, tp) -> tuple[str, bytes, bool]:
    """(mutation, payload, must_reject) from a valid message of `tp`."""
    d = draw(valid_dicts(tp))
    leaves = list(_leaves(tp, d))
    floats = [(p, t) for p, t, _, _ in leaves if isinstance(t, mi.FloatType)]
    ints = [(p, t, u) for p, t, u, _ in leaves if isinstance(t, mi.IntType)]
    strs = [(p, t) for p, t, _, _ in leaves if isinstance(t, mi.StrType | mi.LiteralType)]
    kinds = ["missing", "extra", "wrong_type", "deep", "truncated", "random", "duplicate_key"]
    kinds += ["out_of_bounds", "non_finite"] if floats else []
    kinds += ["huge_int"] if ints else []
    kinds += ["long_string"] if strs else []
    kind = draw(st.sampled_from(kinds))
    info = mi.type_info(tp)
    if kind == "missing":
        name = draw(st.sampled_from([f.encode_name for f in info.fields if f.required]))
        return kind, _dump({k: v for k, v in d.items() if k != name}), True
    if kind == "extra":
        known = {f.encode_name for f in info.fields}
        name = draw(st.text(min_size=1, max_size=12).filter(lambda s: s not in known))
        return kind, _dump({**d, name: draw(st.sampled_from(list(_KINDS.values())))}), True
    if kind == "wrong_type":
        path, _, _, ok = draw(st.sampled_from(leaves))
        bad = [k for k in _KINDS if k not in ok]
        return kind, _dump(_set(d, path, _KINDS[draw(st.sampled_from(bad))])), True
    if kind == "deep":
        depth = draw(st.integers(2, 20_000))
        nested = "[" * depth + "]" * depth
        if draw(st.booleans()):
            return kind, nested.encode(), True
        path = draw(st.sampled_from(leaves))[0]
        marker = "__DEEP__"
        return kind, _dump(_set(d, path, marker)).replace(f'"{marker}"'.encode(), nested.encode()), True
    if kind == "truncated":
        full = msgspec.json.encode(d)
        return kind, full[: draw(st.integers(0, len(full) - 1))], True
    if kind == "random":
        return kind, draw(st.binary(max_size=200)), False
    if kind == "duplicate_key":
        # A repeated key: msgspec keeps the last value; the payload must still decode or reject cleanly.
        name = draw(st.sampled_from(list(d)))
        body = msgspec.json.encode(d)
        return kind, body[:-1] + b"," + json.dumps(name).encode() + b":" + json.dumps(d[name]).encode() + b"}", False
    if kind == "out_of_bounds":
        path, t = draw(st.sampled_from(floats))
        sides = [v for v in (t.le, t.lt) if v is not None]
        below = [v for v in (t.ge, t.gt) if v is not None]
        opts = [s + max(1.0, abs(s)) for s in sides] + [b - max(1.0, abs(b)) for b in below]
        edge = [s for s in (t.lt, t.gt) if s is not None]  # an exclusive bound is itself out of bounds
        return kind, _dump(_set(d, path, draw(st.sampled_from(opts + edge)))), True
    if kind == "non_finite":
        path, _ = draw(st.sampled_from(floats))
        text = draw(st.sampled_from(["nan", "inf", "-inf", "1e999", "-1e999"]))
        if text.endswith("e999"):
            marker = "__BIG__"
            return kind, _dump(_set(d, path, marker)).replace(f'"{marker}"'.encode(), text.encode()), True
        return kind, _dump(_set(d, path, float(text))), True
    if kind == "huge_int":
        path, t, u64 = draw(st.sampled_from(ints))
        big = draw(st.one_of(st.integers(2**64, 10**40), st.integers(-(10**40), -(2**63) - 1), st.just(2**64)))
        # Bounded and u64 integers must reject; a plain Count (ge=0, no upper bound) takes big positives.
        return kind, _dump(_set(d, path, big)), big < 0 or u64 or t.le is not None
    if kind == "long_string":
        path, t = draw(st.sampled_from(strs))
        n = draw(st.integers((t.max_length or 0) + 1 if isinstance(t, mi.StrType) else 1, 100_000))
        return kind, _dump(_set(d, path, "Z" * n)), isinstance(t, mi.LiteralType) or t.max_length is not None
    raise AssertionError(kind)


# -- the decode paths without a bus -------------------------------------------------------------


class _Payload:
    def __init__(self, data: bytes):
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class _Sample:
    """What a zenoh subscriber hands its callback: kind, key_expr, payload."""

    kind = zenoh.SampleKind.PUT

    def __init__(self, key: str, data: bytes):
        self.key_expr, self.payload = key, _Payload(data)


class _Session:
    """Stands in for a zenoh session: captures the subscription callback Node.subscribe declares."""

    def __init__(self):
        self.callbacks: dict[str, object] = {}

    def declare_subscriber(self, key, callback):
        self.callbacks[str(key)] = callback
        return object()


class Harness:
    """A Node subscribed to every key (through its real `subscribe`), with what each callback got."""

    def __init__(self):
        self.node = Node("fuzz", config=build_config())
        self.node.session = _Session()
        self.got: dict[str, list] = {rel: [] for rel in KEYS}
        for rel in KEYS:
            self.node.subscribe(rel, self.got[rel].append)
        self.watch = BusWatch(robot="r1")

    def feed(self, rel: str, data: bytes):
        """Push `data` through both paths; return the decoded message, or None when it was rejected."""
        key = self.node.keys[rel]
        before = (self.node.received.get(rel, 0), self.node.rejected.get(rel, 0), len(self.got[rel]))
        wbefore = (self.watch.counts.get(rel, 0), self.watch.bad.get(rel, 0))
        # The watch also refuses a state stamped beyond the horizon of the newest one it kept
        # (services/common/stamps.py): each payload is judged on its own, so forget the kept states.
        self.watch.states.clear()
        self.node.session.callbacks[key](_Sample(key, data))  # must not raise
        self.watch.on_sample(_Sample(key, data))  # must not raise
        after = (self.node.received.get(rel, 0), self.node.rejected.get(rel, 0), len(self.got[rel]))
        wafter = (self.watch.counts.get(rel, 0), self.watch.bad.get(rel, 0))
        accepted = after[0] == before[0] + 1
        assert accepted != (after[1] == before[1] + 1), "a payload is counted once: received or rejected"
        assert after[2] == before[2] + accepted, "the callback sees exactly the accepted payloads"
        assert wafter[0] == wbefore[0] + 1 and wafter[1] == wbefore[1] + (not accepted), "the watch agrees"
        try:
            direct = codec.decode(type_for(rel), data)
        except SchemaError:
            direct = None
        assert (direct is not None) == accepted
        if not accepted:
            return None
        msg = self.got[rel][-1]
        assert msg == direct
        # An accepted message re-validates and round-trips.
        assert codec.validate(msg) == msg
        assert codec.decode(type(msg), codec.encode(msg)) == msg
        return msg


@pytest.fixture(scope="module")
def harness():
    return Harness()


@pytest.mark.parametrize("rel", KEYS)
@FUZZ
@given(data=st.data())
def test_valid_messages_are_accepted_and_round_trip(harness, rel, data):
    tp = type_for(rel)
    d = data.draw(valid_dicts(tp))
    expected = msgspec.convert(d, tp)
    msg = harness.feed(rel, msgspec.json.encode(d))
    assert msg == expected


@pytest.mark.parametrize("rel", KEYS)
@settings(FUZZ, max_examples=150)
@given(data=st.data())
def test_mutated_messages_never_escape_and_are_counted(harness, rel, data):
    kind, payload, must_reject = data.draw(mutated(type_for(rel)))
    msg = harness.feed(rel, payload)
    if must_reject:
        assert msg is None, f"{kind} accepted: {payload[:200]!r}"


@pytest.mark.parametrize("rel", KEYS)
def test_each_mutation_is_exercised_and_rejected(harness, rel):
    """Not left to chance: one hand-made payload per always-rejected mutation, for every key."""
    tp = type_for(rel)
    d = msgspec.to_builtins(msgspec.convert(_minimal(tp), tp))
    good = msgspec.json.encode(d)
    assert harness.feed(rel, good) is not None
    bad = [
        b"",
        good[:-1],
        b"[" * 50_000 + b"]" * 50_000,
        _dump({k: v for k, v in d.items() if k != "stamp_ns"}),
        _dump({**d, "zz_unknown": 1}),
        _dump({**d, "stamp_ns": 2**64}),
        _dump({**d, "stamp_ns": -1}),
        _dump({**d, "stamp_ns": 1.5}),
        _dump({**d, "stamp_ns": "1"}),
        _dump({**d, "seq": 10**30}),
        b"\xff\xfe\x00garbage",
    ]
    for payload in bad:
        assert harness.feed(rel, payload) is None, payload[:80]


def _minimal(tp) -> dict:
    """The smallest valid message of `tp`: every required field at a simple valid value."""
    out = {}
    for f in mi.type_info(tp).fields:
        if f.required:
            out[f.encode_name] = _simple(f.type)
    return out


def _simple(t):
    t, _ = _unwrap(t)
    if isinstance(t, mi.FloatType):
        lo = t.ge if t.ge is not None else (t.gt if t.gt is not None else 0.0)
        return float(max(lo, 0.0) if t.gt is None else lo + 1e-3)
    if isinstance(t, mi.IntType):
        return max(t.ge or 0, 1)
    if isinstance(t, mi.StrType):
        return "a" * max(1, t.min_length or 0)
    if isinstance(t, mi.BoolType):
        return True
    if isinstance(t, mi.LiteralType):
        return t.values[0]
    if isinstance(t, mi.BytesType):
        return ""
    if isinstance(t, mi.TupleType):
        return [_simple(i) for i in t.item_types]
    if isinstance(t, mi.VarTupleType):
        return []
    if isinstance(t, mi.DictType):
        return {}
    if isinstance(t, mi.UnionType):
        return _simple(t.types[0])
    raise NotImplementedError(repr(t))


@FUZZ
@given(suffix=st.text(max_size=30), payload=st.binary(max_size=64))
def test_unknown_keys_reach_the_watch_harmlessly(suffix, payload):
    """The run's watch subscribes to `cushion/<robot>/**`: any key, any bytes, never an exception."""
    watch = BusWatch(robot="r1")
    watch.on_sample(_Sample(f"cushion/r1/{suffix}", payload))
    assert sum(watch.counts.values()) == 1


def test_the_fuzzer_covers_every_field_kind():
    """The strategies know every type the catalogue uses (a new kind fails here, not silently)."""
    for rel in KEYS:
        for f in mi.type_info(type_for(rel)).fields:
            assert value_strategy(f.type) is not None


@pytest.mark.xfail(strict=True, reason="schemas.messages.Name ends its pattern with `$`, which also matches "
                   "before a trailing newline (msgspec searches with Python's re): 'user\\n' is a valid Name")
def test_a_name_ending_in_a_newline_is_rejected(harness):
    assert harness.feed("safety/estop", b'{"stamp_ns": 1, "engaged": true, "source": "user\\n"}') is None
