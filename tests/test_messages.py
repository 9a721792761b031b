"""Tests for common.wire.messages: every message type round-trips; every kind of bad payload is rejected.

Contract: ARCHITECTURE.md "Messages" (msgpack maps, header v/seq/t/stamp_ns, extra fields allowed)
and the bad-input list (not msgpack, wrong version, missing field, wrong length, NaN/inf).
"""

import dataclasses
import math
import warnings

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.wire import messages as msg
from common.wire.messages import MessageError, decode, encode

PROPERTY = settings(max_examples=60, deadline=None)

#: One valid instance of every contract message type (non-default values everywhere).
EXAMPLES = {
    "Tick": msg.Tick(seq=12, t=0.12, stamp_ns=1_700_000_000_000_000_000, dt=0.01, lockstep=True),
    "Clarke": msg.Clarke(seq=3, t=0.03, stamp_ns=5, rho=(1.5e-3, -2.5e-3)),
    "Setpoint": msg.Setpoint(seq=4, t=0.04, stamp_ns=6, rho=(1e-3, 2e-3), rho_dot=(3e-4, -4e-4),
                             rho_ddot=(-5e-5, 6e-5), source=msg.SetpointSource.EXTERNAL),
    "Joints": msg.Joints(seq=5, t=0.05, stamp_ns=7, q=(1e-3, -2e-3, 3e-3, -4e-3, 2e-3),
                         layout={"psi": (0.0, 1.0, 2.0, 3.0, 4.0), "d": (0.01,) * 5},
                         q_dot=(0.0, 1e-4, -1e-4, 2e-4, -2e-4)),
    "Plan": msg.Plan(seq=2, t=1.5, stamp_ns=8, t0=1.5, T=4.25, mode=msg.PlanMode.EXACT, goal_seq=2,
                     segments=(msg.PlanSegment(start=(0.0, 0.0), goal=(0.01, -0.005), T_own=4.25),
                               msg.PlanSegment(start=(1e-3, 1e-3), goal=(-2e-3, 4e-3), T_own=2.0))),
    "Source": msg.Source(seq=1, t=0.0, stamp_ns=9, source=msg.SetpointSource.EXTERNAL),
    "Status": msg.Status(seq=10, t=2.0, stamp_ns=10, service="controller", segment=2, state=msg.State.RUNNING,
                         rate_hz=99.5, missed=3, last_error="bad", detail={"holding": "", "n": 4}),
    "Error": msg.Error(seq=1, t=0.5, stamp_ns=11, key="clarke/demo/seg/0/goal", reason="phi too big",
                       input_seq=7),
}

#: A Setpoint with the setpoints of the two ticks after it (rows [t, rho, rho_dot, rho_ddot]).
PREVIEWED = msg.Setpoint(seq=4, t=0.04, stamp_ns=6, rho=(1e-3, 2e-3), rho_dot=(3e-4, -4e-4), rho_ddot=(-5e-5, 6e-5),
                         preview=((0.05, 1.1e-3, 2.1e-3, 3.1e-4, -4.1e-4, -5.1e-5, 6.1e-5),
                                  (0.06, 1.2e-3, 2.2e-3, 3.2e-4, -4.2e-4, -5.2e-5, 6.2e-5)))

#: The vector fields of each type, with their fixed length (None: any length >= 3).
VECTORS = {"Clarke": {"rho": 2}, "Setpoint": {"rho": 2, "rho_dot": 2, "rho_ddot": 2}, "Joints": {"q": None}}


def wire(name: str) -> dict:
    return EXAMPLES[name].to_wire()


def pack(m) -> bytes:
    return msgpack.packb(m, use_bin_type=True)


# ---------------------------------------------------------------- round trips

def test_examples_cover_every_message_type():
    assert set(EXAMPLES) == set(msg.MESSAGE_TYPES)


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_round_trip_every_type(name):
    m = EXAMPLES[name]
    back = decode(msg.MESSAGE_TYPES[name], encode(m))
    assert back == m, f"{name}: {m} -> {back}"
    w = msgpack.unpackb(encode(m))
    assert w["v"] == msg.SCHEMA_VERSION
    for header in ("seq", "t", "stamp_ns"):
        assert header in w


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_wire_is_plain_msgpack_of_lists_and_maps(name):
    """Vectors travel as msgpack arrays of floats, never as numpy objects or ext types."""
    def plain(x):
        if isinstance(x, dict):
            return all(isinstance(k, str) and plain(v) for k, v in x.items())
        if isinstance(x, list):
            return all(plain(v) for v in x)
        return x is None or isinstance(x, (bool, int, float, str))
    assert plain(msgpack.unpackb(encode(EXAMPLES[name])))


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_extra_fields_are_allowed(name):
    w = {**wire(name), "from_the_future": [1, 2, {"x": "y"}]}
    assert decode(msg.MESSAGE_TYPES[name], pack(w)) == EXAMPLES[name]


def test_optional_fields_default():
    j = decode(msg.Joints, pack({"v": 1, "seq": 0, "t": 0.0, "q": [0.0, 0.0, 0.0]}))
    assert j.layout is None and j.q_dot is None and j.stamp_ns == 0
    tick = decode(msg.Tick, pack({"v": 1, "seq": 0, "t": 0.0, "dt": 0.01}))
    assert tick.lockstep is False
    # a bare source switch from a user's script
    assert decode(msg.Source, pack({"v": 1, "source": "external"})).source == msg.SetpointSource.EXTERNAL


def test_numpy_values_encode_as_plain_floats():
    m = msg.Joints(seq=1, t=np.float64(0.5), q=tuple(np.array([1e-3, -1e-3, 0.0])))
    assert decode(msg.Joints, encode(m)).q == (1e-3, -1e-3, 0.0)
    m = msg.Joints(seq=1, t=0.5, q=np.array([1e-3, -1e-3, 0.0]))
    assert decode(msg.Joints, encode(m)).q == (1e-3, -1e-3, 0.0)


@PROPERTY
@given(seq=st.integers(0, msg.MAX_SEQ), t=st.floats(-1e9, 1e9), stamp=st.integers(0, 2**63 - 1),
       rho=st.tuples(st.floats(-1, 1), st.floats(-1, 1)),
       q=st.lists(st.floats(-1, 1), min_size=3, max_size=64))
def test_round_trip_property(seq, t, stamp, rho, q):
    c = msg.Clarke(seq=seq, t=t, stamp_ns=stamp, rho=rho)
    assert decode(msg.Clarke, encode(c)) == c
    j = msg.Joints(seq=seq, t=t, stamp_ns=stamp, q=tuple(q))
    assert decode(msg.Joints, encode(j)) == j


@PROPERTY
@given(st.binary(max_size=256))
def test_arbitrary_bytes_never_crash(data):
    """Any byte string either decodes or raises MessageError (never another exception)."""
    for cls in msg.MESSAGE_TYPES.values():
        try:
            decode(cls, data)
        except MessageError:
            pass


# ---------------------------------------------------------------- rejections

@pytest.mark.parametrize("name", sorted(EXAMPLES))
@pytest.mark.parametrize("payload", [b"", b"\xc1", b"not msgpack at all \xff\xfe", b"\x92\x01",
                                     pack({"v": 1}) + b"trailing"], ids=["empty", "reserved-byte",
                                     "text", "truncated", "trailing"])
def test_not_msgpack_is_rejected(name, payload):
    with pytest.raises(MessageError):
        decode(msg.MESSAGE_TYPES[name], payload)


@pytest.mark.parametrize("name", sorted(EXAMPLES))
@pytest.mark.parametrize("top", [[1, 2, 3], 1.5, "x", None, True])
def test_not_a_map_is_rejected(name, top):
    with pytest.raises(MessageError, match="map"):
        decode(msg.MESSAGE_TYPES[name], pack(top))


def test_non_string_map_keys_are_rejected():
    with pytest.raises(MessageError):
        decode(msg.Clarke, pack({1: 2, "v": 1}))


@pytest.mark.parametrize("name", sorted(EXAMPLES))
@pytest.mark.parametrize("version", [0, 2, -1, "1", None, 1.5, 1.0, True])
def test_wrong_version_is_rejected(name, version):
    with pytest.raises(MessageError, match="version"):
        decode(msg.MESSAGE_TYPES[name], pack({**wire(name), "v": version}))


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_missing_version_is_rejected(name):
    w = wire(name)
    del w["v"]
    with pytest.raises(MessageError, match="'v'"):
        decode(msg.MESSAGE_TYPES[name], pack(w))


REQUIRED = [(name, field) for name in sorted(EXAMPLES) for field in msg.MESSAGE_TYPES[name].required()]


@pytest.mark.parametrize("name,field", REQUIRED, ids=[f"{n}.{f}" for n, f in REQUIRED])
def test_missing_field_is_rejected(name, field):
    w = wire(name)
    del w[field]
    with pytest.raises(MessageError, match=field):
        decode(msg.MESSAGE_TYPES[name], pack(w))


def test_required_fields_are_the_contract_fields():
    req = {name: set(cls.required()) for name, cls in msg.MESSAGE_TYPES.items()}
    header = {"seq", "t"}
    assert req["Tick"] >= header | {"dt"}
    assert req["Clarke"] >= header | {"rho"}
    assert req["Setpoint"] >= header | {"rho", "rho_dot", "rho_ddot", "source"}
    assert req["Joints"] >= header | {"q"}
    assert req["Plan"] >= header | {"t0", "T", "mode", "segments"}
    assert req["Source"] == {"source"}
    assert req["Status"] >= header | {"service", "segment", "state", "rate_hz", "missed", "last_error"}
    assert req["Error"] >= header | {"key", "reason"}


VECTOR_CASES = [(n, f, length) for n, fs in VECTORS.items() for f, length in fs.items()]


@pytest.mark.parametrize("name,field,length", VECTOR_CASES, ids=[f"{n}.{f}" for n, f, _ in VECTOR_CASES])
def test_wrong_vector_length_is_rejected(name, field, length):
    bad_lengths = [0, 1, 3] if length == 2 else [0, 1, 2, msg.MAX_JOINTS + 1]
    for n_bad in bad_lengths:
        w = {**wire(name), field: [0.0] * n_bad}
        with pytest.raises(MessageError, match=field):
            decode(msg.MESSAGE_TYPES[name], pack(w))


@pytest.mark.parametrize("name,field,length", VECTOR_CASES, ids=[f"{n}.{f}" for n, f, _ in VECTOR_CASES])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_vector_entry_is_rejected(name, field, length, bad):
    w = wire(name)
    vec = list(w[field])
    vec[1] = bad
    with pytest.raises(MessageError, match=rf"{field}\[1\].*finite"):
        decode(msg.MESSAGE_TYPES[name], pack({**w, field: vec}))


@pytest.mark.parametrize("name", sorted(EXAMPLES))
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_time_is_rejected(name, bad):
    """Also on Source, whose ``t`` is optional: given, it must be finite."""
    with pytest.raises(MessageError, match="t: must be finite"):
        decode(msg.MESSAGE_TYPES[name], pack({**wire(name), "t": bad}))


@pytest.mark.parametrize("field,value", [
    ("seq", -1), ("seq", 1.0), ("seq", "3"), ("seq", True), ("seq", None),
    ("t", "0.1"), ("t", [0.1]), ("t", None), ("t", False),
    ("stamp_ns", 1.5), ("stamp_ns", "now"),
])
def test_wrong_header_types_are_rejected(field, value):
    with pytest.raises(MessageError, match=field):
        decode(msg.Clarke, pack({**wire("Clarke"), field: value}))


@pytest.mark.parametrize("name,field,value", [
    ("Clarke", "rho", "0,0"), ("Clarke", "rho", {"re": 0, "im": 0}), ("Clarke", "rho", [0.0, "1"]),
    ("Clarke", "rho", [0.0, None]), ("Clarke", "rho", [0.0, True]),
    ("Setpoint", "source", "elsewhere"), ("Setpoint", "source", 1),
    ("Joints", "q", 5), ("Joints", "layout", [0, 1]), ("Joints", "layout", {"psi": [0.0, 1.0, 2.0, 3.0, 4.0]}),
    ("Joints", "layout", {"psi": [0.0] * 4, "d": [0.01] * 5}), ("Joints", "q_dot", [0.0] * 4),
    ("Tick", "dt", 0.0), ("Tick", "dt", -0.01), ("Tick", "dt", math.nan), ("Tick", "lockstep", "yes"),
    ("Plan", "mode", "fastest"), ("Plan", "T", -1.0), ("Plan", "segments", []), ("Plan", "segments", [1]),
    ("Plan", "segments", [{"start": [0.0, 0.0], "goal": [0.0, 0.0]}]),
    ("Plan", "segments", [{"start": [0.0, 0.0], "goal": [0.0], "T_own": 1.0}]),
    ("Plan", "goal_seq", -2),
    ("Source", "source", "joystick"),
    ("Status", "segment", -1), ("Status", "segment", "2"), ("Status", "missed", -1), ("Status", "detail", [1]),
    ("Status", "rate_hz", math.inf), ("Status", "state", 3), ("Status", "state", "asleep"),
    ("Error", "key", 5), ("Error", "reason", None), ("Error", "input_seq", -5),
])
def test_wrong_field_values_are_rejected(name, field, value):
    with pytest.raises(MessageError) as e:
        decode(msg.MESSAGE_TYPES[name], pack({**wire(name), field: value}))
    assert str(e.value), "the reason must not be empty"


@pytest.mark.parametrize("name", ["Clarke", "Joints", "Setpoint", "Tick", "Plan"])
def test_seq_beyond_2_53_is_rejected_with_the_bound(name):
    with pytest.raises(MessageError, match=f"seq: {2**64 - 1} exceeds the bound {msg.MAX_SEQ}"):
        decode(msg.MESSAGE_TYPES[name], pack({**wire(name), "seq": 2**64 - 1}))


@pytest.mark.parametrize("value", [1e300, -1e300, 1e7])
def test_huge_values_are_rejected_before_any_arithmetic(value):
    """One Error each, and no RuntimeWarning: the bound is compared, never squared."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(MessageError, match=r"rho\[1\]: .* exceeds the bound 1e\+06"):
            decode(msg.Clarke, pack({**wire("Clarke"), "rho": [0.0, value]}))
        with pytest.raises(MessageError, match="exceeds the bound"):
            decode(msg.Joints, pack({**wire("Joints"), "q": [value] * 5}))


def test_reason_names_field_index_value_and_bound():
    w = {**wire("Joints"), "q": [0.0, 0.0, math.nan, 0.0]}
    with pytest.raises(MessageError) as e:
        decode(msg.Joints, pack(w))
    assert "q[2]" in str(e.value) and "nan" in str(e.value)
    with pytest.raises(MessageError) as e:
        decode(msg.Clarke, pack({**wire("Clarke"), "rho": [0.0, 0.0, 0.0]}))
    assert "rho" in str(e.value) and "2" in str(e.value) and "3" in str(e.value)


@pytest.mark.parametrize("name,field,enum", [("Setpoint", "source", msg.SetpointSource), ("Source", "source", msg.SetpointSource),
                                             ("Plan", "mode", msg.PlanMode), ("Status", "state", msg.State)])
def test_enum_fields_decode_to_their_members_and_travel_as_plain_strings(name, field, enum):
    for member in enum:
        m = decode(msg.MESSAGE_TYPES[name], pack({**wire(name), field: member.value}))
        assert getattr(m, field) is member
        assert type(m.to_wire()[field]) is str and m.to_wire()[field] == member.value
    with pytest.raises(MessageError) as e:
        decode(msg.MESSAGE_TYPES[name], pack({**wire(name), field: "nonsense"}))
    assert str(e.value) == f"{field}: 'nonsense' is not one of {[m.value for m in enum]}"


def test_payload_size_bound():
    big = b"\x00" * (msg.MAX_PAYLOAD_BYTES + 1)
    with pytest.raises(MessageError, match="exceeds"):
        decode(msg.Joints, big)


def test_too_few_joints_is_rejected():
    with pytest.raises(MessageError, match="at least 3"):
        decode(msg.Joints, pack({**wire("Joints"), "q": [0.0, 0.0], "layout": None, "q_dot": None}))


def test_message_error_is_a_value_error():
    assert issubclass(MessageError, ValueError)


# ---------------------------------------------------------------- the decode fast path
_VALUE = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-2**64, 2**64), st.booleans(),
                   st.none(), st.text(max_size=3), st.just([]))
_VEC = st.one_of(st.lists(st.floats(-2e6, 2e6), min_size=0, max_size=8),
                 st.lists(_VALUE, min_size=0, max_size=6), _VALUE)
_FIELDS = {"v": st.one_of(st.just(1), _VALUE), "seq": st.one_of(st.integers(-3, 2**54), _VALUE),
           "t": st.one_of(st.floats(-2e10, 2e10), _VALUE), "stamp_ns": st.one_of(st.integers(0, 2**63), _VALUE),
           "dt": st.one_of(st.floats(-1.0, 2e6), _VALUE), "lockstep": st.one_of(st.booleans(), _VALUE),
           "rho": _VEC, "rho_dot": _VEC, "rho_ddot": _VEC, "q": _VEC, "q_dot": _VEC, "stop": _VALUE,
           "source": st.one_of(st.sampled_from(["trajectory", "external"]), _VALUE),
           "preview": st.one_of(st.lists(st.lists(st.floats(0.0, 2e6), min_size=6, max_size=8), max_size=3),
                                st.lists(st.just([0.05, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]), max_size=2),
                                st.lists(_VEC, max_size=2), _VALUE)}


@PROPERTY
@given(name=st.sampled_from(["Tick", "Clarke", "Setpoint", "Joints"]), data=st.data())
def test_fast_path_decodes_what_the_checked_path_decodes(name, data):
    """A map the fast path accepts decodes to what Message.from_wire makes of it; any map it
    declines is left to from_wire (valid or not). Maps start from a valid message and get fields
    replaced or dropped."""
    cls = msg.MESSAGE_TYPES[name]
    m = EXAMPLES[name].to_wire()
    if name == "Joints":
        m.pop("layout"), m.pop("q_dot")
    for field in data.draw(st.lists(st.sampled_from(sorted(_FIELDS)), max_size=3)):
        if data.draw(st.booleans()):
            m[field] = data.draw(_FIELDS[field])
        else:
            m.pop(field, None)
    fast = cls._fast(m)
    try:
        checked = cls.from_wire(m)
    except MessageError:
        assert fast is None
        return
    if fast is not None:
        names = [f.name for f in dataclasses.fields(cls)]
        assert fast == checked
        assert [type(getattr(fast, n)) for n in names] == [type(getattr(checked, n)) for n in names]


@pytest.mark.parametrize("name", ["Tick", "Clarke", "Setpoint", "Joints"])
def test_fast_path_takes_the_messages_services_send(name):
    """What the chain's own publishers send each tick is decoded by the fast path."""
    m = EXAMPLES[name].to_wire()
    if name == "Joints":
        m.pop("layout"), m.pop("q_dot")
    fast = msg.MESSAGE_TYPES[name]._fast(msgpack.unpackb(msgpack.packb(m)))
    assert fast is not None and fast == msg.MESSAGE_TYPES[name].from_wire(m)


def test_spelt_out_wire_maps_are_the_generic_one():
    """Setpoint (four per tick) and Tick spell their maps out; they are Message.to_wire's, in the
    same order, also for numpy floats (an empty preview left off)."""
    for name in ("Setpoint", "Tick"):
        m = EXAMPLES[name]
        generic = msg.Message.to_wire(m)
        if name == "Setpoint":
            assert generic.pop("preview") == []  # an empty preview is left off the wire
        assert list(m.to_wire().items()) == list(generic.items())
    assert list(PREVIEWED.to_wire().items()) == list(msg.Message.to_wire(PREVIEWED).items())
    np_sp = msg.Setpoint(seq=1, t=0.01, rho=tuple(np.array([1e-3, 2e-3])))
    np_tick = msg.Tick(seq=1, t=np.float64(0.01), dt=np.float64(0.01), lockstep=True)
    for m in (np_sp, np_tick):
        generic = msg.Message.to_wire(m)
        generic.pop("preview", None)
        assert encode(m) == msgpack.packb(generic, use_bin_type=True)


# ---------------------------------------------------------------- a Setpoint's preview
def test_preview_round_trips_and_expands_to_one_setpoint_per_tick():
    m = decode(msg.Setpoint, encode(PREVIEWED))
    assert m == PREVIEWED
    assert msg.Setpoint._fast(msgpack.unpackb(encode(PREVIEWED))) == PREVIEWED
    ticks = m.ticks()
    assert [s.seq for s in ticks] == [4, 5, 6] and [s.t for s in ticks] == [0.04, 0.05, 0.06]
    assert ticks[0] == dataclasses.replace(PREVIEWED, preview=())
    assert ticks[2].rho == (1.2e-3, 2.2e-3) and ticks[2].rho_dot == (3.2e-4, -4.2e-4)
    assert ticks[2].rho_ddot == (-5.2e-5, 6.2e-5) and ticks[2].source is PREVIEWED.source
    assert "preview" not in EXAMPLES["Setpoint"].to_wire()  # a message without one is as before
    assert EXAMPLES["Setpoint"].ticks() == [EXAMPLES["Setpoint"]]
    assert msg.Setpoint.of_ticks(ticks) == PREVIEWED and msg.Setpoint.of_ticks(ticks[:1]) == ticks[0]
    nil = pack({**wire("Setpoint"), "preview": None})  # nil, as an absent optional field
    assert decode(msg.Setpoint, nil) == msg.Setpoint._fast(msgpack.unpackb(nil)) == EXAMPLES["Setpoint"]


_ROW = [0.05, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]


@pytest.mark.parametrize("preview,reason", [
    ({"0": _ROW}, "preview: expected a list of rows"),
    ([_ROW[:6]], r"preview\[0\]: expected a row of 7 numbers"),
    ([[0.05, 0.0, math.nan, 0.0, 0.0, 0.0, 0.0]], r"preview\[0\]\[1:\]\[1\]: must be finite"),
    ([[0.04] + _ROW[1:]], r"preview\[0\]\[0\]: t = 0.04 must be after the previous time 0.04"),
    ([_ROW, _ROW], r"preview\[1\]\[0\]: t = 0.05 must be after the previous time 0.05"),
    ([["0.05"] + _ROW[1:]], r"preview\[0\]\[0\]: expected a number"),
    ([[0.04 + 0.01 * i] + _ROW[1:] for i in range(1, msg.MAX_PREVIEW + 2)], "rows exceed the bound 100"),
])
def test_bad_previews_are_rejected_with_the_row(preview, reason):
    payload = pack({**wire("Setpoint"), "preview": preview})
    assert msg.Setpoint._fast(msgpack.unpackb(payload)) is None
    with pytest.raises(MessageError, match=reason):
        decode(msg.Setpoint, payload)


def test_a_preview_past_the_largest_seq_is_rejected():
    with pytest.raises(MessageError, match="rows after seq"):
        decode(msg.Setpoint, pack({**wire("Setpoint"), "seq": msg.MAX_SEQ, "preview": [_ROW]}))
