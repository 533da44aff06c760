"""Tests for the controller ASCII line protocol."""

import dataclasses
import math
import string

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from protocol import ascii as A
from protocol.ascii import (
    ACK_VERBS,
    BADLINE,
    CODES,
    MAX_LINE,
    MAX_SEQ,
    RANGE,
    STATES,
    TOOLONG,
    Ack,
    AsciiError,
    DistanceNotice,
    ErrorReply,
    HoldCommand,
    JointReply,
    JointRequest,
    LineBuffer,
    OverrideCommand,
    Ping,
    ResumeCommand,
    RobotJoints,
    encode_reply,
    encode_request,
    parse_reply,
    parse_request,
    try_seq,
)
from protocol.errors import ProtocolError

REQUEST_TYPES = (JointRequest, OverrideCommand, HoldCommand, ResumeCommand, DistanceNotice, Ping)
REPLY_TYPES = (JointReply, Ack, ErrorReply)

# --- strategies ---------------------------------------------------------------

seqs = st.integers(0, MAX_SEQ)
ids = st.text(alphabet=string.ascii_letters + string.digits + "_.-", min_size=1, max_size=64)
finite = st.floats(allow_nan=False, allow_infinity=False)
percents = st.floats(0.0, 100.0)
nonneg = st.floats(min_value=0.0, allow_nan=False, allow_infinity=False)
printable_no_space = "".join(chr(c) for c in range(0x21, 0x7F))
printable = " " + printable_no_space

requests = st.one_of(
    st.builds(JointRequest, seqs),
    st.builds(OverrideCommand, seqs, ids, percents),
    st.builds(HoldCommand, seqs, ids),
    st.builds(ResumeCommand, seqs, ids),
    st.builds(DistanceNotice, seqs, ids, nonneg, ids, nonneg),
    st.builds(Ping, seqs),
)


@st.composite
def robot_joints(draw, max_joints=6):
    n = draw(st.integers(1, max_joints))
    pos = tuple(draw(st.lists(finite, min_size=n, max_size=n)))
    vel = draw(st.none() | st.lists(finite, min_size=n, max_size=n).map(tuple))
    return RobotJoints(draw(ids), draw(st.sampled_from(sorted(STATES))), draw(percents), pos, vel)


joint_replies = st.builds(
    JointReply,
    seqs,
    seqs,
    st.lists(robot_joints(), max_size=3, unique_by=lambda r: r.robot).map(tuple),
)
err_messages = st.text(alphabet=printable, min_size=1, max_size=200).filter(
    lambda m: m[0] != " " and m[-1] != " "
)
replies = st.one_of(
    joint_replies,
    st.builds(Ack, seqs, st.sampled_from(sorted(ACK_VERBS)), st.none() | st.text(printable_no_space, min_size=1, max_size=30)),
    st.builds(ErrorReply, st.none() | seqs, st.sampled_from(sorted(CODES)), err_messages),
)


def encode_or_skip(msg):
    # Large random JPOS replies may legitimately exceed MAX_LINE.
    try:
        return encode_reply(msg)
    except AsciiError as e:
        assert e.code == TOOLONG
        assume(False)


# --- round trips --------------------------------------------------------------


@given(requests)
def test_request_round_trip(msg):
    line = encode_request(msg)
    assert line.endswith(b"\n") and line.count(b"\n") == 1 and len(line) <= MAX_LINE
    assert line.isascii()
    assert parse_request(line) == msg
    assert parse_request(line[:-1]) == msg  # without newline
    assert parse_request(line[:-1] + b"\r\n") == msg  # CRLF
    assert parse_request(line.decode()) == msg  # str input
    assert encode_request(parse_request(line)) == line  # canonical


@given(replies)
@settings(suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow])
def test_reply_round_trip(msg):
    line = encode_or_skip(msg)
    assert line.endswith(b"\n") and line.count(b"\n") == 1 and len(line) <= MAX_LINE
    assert parse_reply(line) == msg
    assert parse_reply(line[:-1]) == msg
    assert parse_reply(line[:-1] + b"\r\n") == msg
    assert parse_reply(line.decode()) == msg
    assert encode_reply(parse_reply(line)) == line


@given(finite)
def test_float_exact(x):
    got = parse_request(encode_request(OverrideCommand(1, "r", 50.0)))
    assert got.percent == 50.0
    blk = RobotJoints("r", "RUN", 0.0, (x,), (x,))
    r = parse_reply(encode_reply(JointReply(0, 0, (blk,))))
    q = r.robots[0].positions[0]
    assert q == x and math.copysign(1, q) == math.copysign(1, x)


def test_examples():
    assert encode_request(OverrideCommand(7, "r1", 12.5)) == b"OVR 7 r1 12.5\n"
    assert encode_request(DistanceNotice(8, "r1", 0.25, "wrist_3", 1.0)) == b"DIST 8 r1 0.25 wrist_3 1.0\n"
    assert encode_request(JointRequest(9)) == b"JPOS? 9\n"
    assert encode_reply(Ack(7, "OVR", "12.5")) == b"ACK 7 OVR 12.5\n"
    assert encode_reply(Ack(7, "PING")) == b"ACK 7 PING\n"
    assert encode_reply(ErrorReply(None, BADLINE, "bad thing here")) == b"ERR - BADLINE bad thing here\n"
    rep = JointReply(
        5, 123, (RobotJoints("r1", "RUN", 100.0, (0.0, 1.5)), RobotJoints("r2", "HOLD", 0.0, (1e-05,), (-0.0,)))
    )
    line = b"JPOS 5 123 2 r1:RUN:100.0:0.0,1.5 r2:HOLD:0.0:1e-05:-0.0\n"
    assert encode_reply(rep) == line
    assert parse_reply(line) == rep
    assert parse_reply("JPOS 1 0 0") == JointReply(1, 0, ())
    # Lenient decimal forms are accepted on input.
    assert parse_request("OVR 1 r .5").percent == 0.5
    assert parse_request("OVR 1 r +5.").percent == 5.0
    assert parse_request("OVR 1 r 1E1").percent == 10.0
    assert parse_reply("ERR 3 BUSY try  again later") == ErrorReply(3, "BUSY", "try  again later")


def test_each_verb_is_its_class_attribute():
    """The verb of a line is the VERB of its message class: parsing, encoding, ACK checks and the gateway use it."""
    samples = (JointRequest(1), OverrideCommand(1, "r", 5.0), HoldCommand(1, "r"), ResumeCommand(1, "r"),
               DistanceNotice(1, "r", 0.5, "l", 0.1), Ping(1))
    assert A.REQUEST_TYPES == REQUEST_TYPES == tuple(type(m) for m in samples)
    assert A.REQUEST_VERBS == {c.VERB for c in REQUEST_TYPES} == {"JPOS?", "OVR", "HOLD", "RESUME", "DIST", "PING"}
    assert ACK_VERBS == A.REQUEST_VERBS - {"JPOS?"}
    for m in samples:
        line = encode_request(m)
        assert line.split(b" ")[0].decode() == type(m).VERB and type(parse_request(line)) is type(m)
    for m in (JointReply(1, 2, ()), Ack(1, "PING"), ErrorReply(1, BADLINE, "no")):
        line = encode_reply(m)
        assert line.split(b" ")[0].decode() == type(m).VERB and type(parse_reply(line)) is type(m)
    assert [f.name for f in dataclasses.fields(Ack)] == ["seq", "verb", "detail"]  # VERB is no field


def test_max_joints():
    blk = RobotJoints("r", "RUN", 1.0, tuple(float(i) for i in range(16)), tuple(float(-i) for i in range(16)))
    assert parse_reply(encode_reply(JointReply(1, 2, (blk,)))).robots == (blk,)
    with pytest.raises(AsciiError, match="at most 16"):
        parse_reply("JPOS 1 2 1 r:RUN:1:" + ",".join(["0"] * 17))
    with pytest.raises(AsciiError, match="expected 1..16"):
        encode_reply(JointReply(1, 2, (RobotJoints("r", "RUN", 1.0, (0.0,) * 17),)))
    with pytest.raises(AsciiError, match="expected 1..16"):
        encode_reply(JointReply(1, 2, (RobotJoints("r", "RUN", 1.0, ()),)))


def test_error_is_protocol_error():
    assert issubclass(AsciiError, ProtocolError) and issubclass(AsciiError, ValueError)
    e = AsciiError("x")
    assert e.code == BADLINE and e.seq is None


# --- rejections ---------------------------------------------------------------

BAD_REQUESTS = [
    # (line, code, fragment of the message)
    ("", BADLINE, "empty line"),
    ("\n", BADLINE, "empty line"),
    ("FOO 1", BADLINE, "unknown request verb 'FOO'"),
    ("JPOS 1", BADLINE, "unknown request verb 'JPOS'"),
    ("ping 1", BADLINE, "unknown request verb 'ping'"),
    ("PING", BADLINE, "PING: missing <seq>"),
    ("PING 1 2", BADLINE, "unexpected extra token '2' after <seq>"),
    ("OVR 1 r1", BADLINE, "OVR: missing <percent>"),
    ("OVR 1", BADLINE, "OVR: missing <robot>"),
    ("OVR 1 r1 50 x", BADLINE, "unexpected extra token 'x' after <percent>"),
    ("HOLD 1", BADLINE, "HOLD: missing <robot>"),
    ("RESUME 1 r1 r2", BADLINE, "extra token 'r2'"),
    ("DIST 1 r1 0.5 link", BADLINE, "DIST: missing <link_speed_mps>"),
    ("PING -1", BADLINE, "PING <seq>: expected an unsigned decimal integer"),
    ("PING +1", BADLINE, "PING <seq>: expected an unsigned decimal integer"),
    ("PING 01", BADLINE, "leading zeros"),
    ("PING 1.0", BADLINE, "got '1.0'"),
    ("PING abc", BADLINE, "got 'abc'"),
    (f"PING {2**63}", RANGE, "exceeds 2**63-1"),
    ("PING " + "9" * 30, RANGE, "exceeds 2**63-1"),
    ("PING  1", BADLINE, "double space at offset 4"),
    (" PING 1", BADLINE, "leading space"),
    ("PING 1 ", BADLINE, "trailing space"),
    ("PING\t1", BADLINE, "'\\t' at offset 4 is not printable ASCII"),
    ("PING 1\n\n", BADLINE, "'\\n' at offset 6"),
    ("PING 1\rX", BADLINE, "'\\r' at offset 6"),
    ("OVR 1 r1 nan", BADLINE, "OVR <percent>: expected a finite decimal number, got 'nan'"),
    ("OVR 1 r1 NaN", BADLINE, "got 'NaN'"),
    ("OVR 1 r1 inf", BADLINE, "got 'inf'"),
    ("OVR 1 r1 -Infinity", BADLINE, "got '-Infinity'"),
    ("OVR 1 r1 1e999", RANGE, "'1e999' is not a finite number"),
    ("OVR 1 r1 1_0", BADLINE, "got '1_0'"),
    ("OVR 1 r1 0x10", BADLINE, "got '0x10'"),
    ("OVR 1 r1 1e", BADLINE, "got '1e'"),
    ("OVR 1 r1 100.0001", RANGE, "OVR <percent>: '100.0001' is outside [0, 100]"),
    ("OVR 1 r1 -1", RANGE, "is outside [0, 100]"),
    ("OVR 1 r/1 50", BADLINE, "OVR <robot>: expected 1..64 chars of [A-Za-z0-9_.-], got 'r/1'"),
    ("OVR 1 r:1 50", BADLINE, "OVR <robot>"),
    ("OVR 1 " + "r" * 65 + " 50", BADLINE, "OVR <robot>"),
    ("DIST 1 r1 -0.5 l 1", RANGE, "DIST <distance_m>: '-0.5' is outside [0, inf]"),
    ("DIST 1 r1 0.5 l -1", RANGE, "DIST <link_speed_mps>"),
    ("DIST 1 r1 0.5 l,2 1", BADLINE, "DIST <link>"),
    ("DIST 1 r1 0.5 l inf", BADLINE, "DIST <link_speed_mps>: expected a finite decimal number"),
]


@pytest.mark.parametrize("line,code,fragment", BAD_REQUESTS)
def test_bad_requests(line, code, fragment):
    with pytest.raises(AsciiError) as ei:
        parse_request(line)
    assert ei.value.code == code
    assert fragment in str(ei.value)


BAD_REPLIES = [
    ("JPOS? 1", BADLINE, "unknown reply verb 'JPOS?'"),
    ("PING 1", BADLINE, "unknown reply verb 'PING'"),
    ("JPOS 1 2", BADLINE, "JPOS: missing <n_robots>"),
    ("JPOS 1 2 1", BADLINE, "<n_robots> is 1 but 0 blocks follow"),
    ("JPOS 1 2 0 r:RUN:1:0", BADLINE, "<n_robots> is 0 but 1 blocks follow"),
    ("JPOS 1 -2 0", BADLINE, "JPOS <controller_time_ns>"),
    ("JPOS 1 2 1 r:RUN:1", BADLINE, "JPOS block 1: expected '<robot>:<state>"),
    ("JPOS 1 2 1 r:RUN:1:0:0:0", BADLINE, "got 6 ':'-fields"),
    ("JPOS 1 2 1 r:WALK:1:0", BADLINE, "JPOS block 1 <state>: expected one of"),
    ("JPOS 1 2 1 r:run:1:0", BADLINE, "got 'run'"),
    ("JPOS 1 2 1 r:RUN:101:0", RANGE, "JPOS block 1 <override_percent>: '101' is outside [0, 100]"),
    ("JPOS 1 2 1 r:RUN:nan:0", BADLINE, "<override_percent>: expected a finite decimal number"),
    ("JPOS 1 2 1 r:RUN:1:0,nan", BADLINE, "JPOS block 1 <positions> value 2: expected a finite decimal number, got 'nan'"),
    ("JPOS 1 2 1 r:RUN:1:0,1e400", RANGE, "<positions> value 2: '1e400' is not a finite number"),
    ("JPOS 1 2 1 r:RUN:1:0,inf", BADLINE, "got 'inf'"),
    ("JPOS 1 2 1 r:RUN:1:0,,1", BADLINE, "<positions>: value 2 is empty"),
    ("JPOS 1 2 1 r:RUN:1:", BADLINE, "<positions>: value 1 is empty"),
    ("JPOS 1 2 1 r:RUN:1:0,1:", BADLINE, "<velocities>: value 1 is empty"),
    ("JPOS 1 2 1 r:RUN:1:0,1:2", BADLINE, "JPOS block 1: 1 velocities for 2 positions"),
    ("JPOS 1 2 1 r:RUN:1:0:2,3", BADLINE, "2 velocities for 1 positions"),
    ("JPOS 1 2 2 r:RUN:1:0 s:RUN:1:x", BADLINE, "JPOS block 2 <positions> value 1"),
    ("JPOS 1 2 2 r:RUN:1:0 r:HOLD:1:0", BADLINE, "robot 'r' appears more than once"),
    ("JPOS 1 2 1 r!:RUN:1:0", BADLINE, "JPOS block 1 <robot>"),
    ("JPOS 1 2 1 :RUN:1:0", BADLINE, "JPOS block 1 <robot>"),
    ("ACK 1", BADLINE, "ACK: missing <verb>"),
    ("ACK 1 JPOS?", BADLINE, "ACK <verb>: expected one of"),
    ("ACK 1 FOO", BADLINE, "got 'FOO'"),
    ("ACK 1 OVR 50 x", BADLINE, "unexpected extra token 'x' after <detail>"),
    ("ACK x OVR", BADLINE, "ACK <seq>"),
    ("ERR", BADLINE, "ERR: missing <seq|->"),
    ("ERR 1", BADLINE, "ERR: missing <code>"),
    ("ERR 1 BADLINE", BADLINE, "ERR: missing <message>"),
    ("ERR 1 BADLINE ", BADLINE, "must not be empty"),
    ("ERR 1 BADLINE  x", BADLINE, "must not start or end with a space"),
    ("ERR 1 BADLINE x ", BADLINE, "must not start or end with a space"),
    ("ERR 1 NOPE x", BADLINE, "ERR <code>: expected one of"),
    ("ERR x BADLINE x", BADLINE, "ERR <seq>"),
    ("ERR  1 BADLINE x", BADLINE, "double space at offset 3"),
    ("ERR 1  BADLINE x", BADLINE, "double space at offset 5"),
    ("ERR 1 BADLINE caf\u00e9", BADLINE, "'\\xe9' at offset 17 is not printable ASCII"),
]


@pytest.mark.parametrize("line,code,fragment", BAD_REPLIES)
def test_bad_replies(line, code, fragment):
    with pytest.raises(AsciiError) as ei:
        parse_reply(line)
    assert ei.value.code == code
    assert fragment in str(ei.value)


def test_non_ascii_bytes():
    with pytest.raises(AsciiError, match="byte 0xc3 at offset 8 is not ASCII") as ei:
        parse_request("PING 1 r\u00e9".encode())
    assert ei.value.code == BADLINE
    with pytest.raises(AsciiError, match="byte 0xff at offset 0"):
        parse_reply(b"\xff\xfe")
    with pytest.raises(AsciiError, match="not printable"):
        parse_request(b"PING 1\x00")
    with pytest.raises(AsciiError, match="not printable"):
        parse_request(b"PING 1\x7f")


def test_wrong_input_type():
    for bad in (None, 5, ["PING 1"]):
        with pytest.raises(AsciiError, match="expected a line as bytes or str"):
            parse_request(bad)
        with pytest.raises(AsciiError, match="expected a line as bytes or str"):
            parse_reply(bad)
    assert parse_request(bytearray(b"PING 3\n")) == Ping(3)
    assert parse_request(memoryview(b"PING 3")) == Ping(3)


def test_line_length_limit():
    # MAX_LINE bytes including "\n" is the longest legal line.
    msg = "x" * (MAX_LINE - len("ERR 1 BADLINE \n"))
    line = f"ERR 1 BADLINE {msg}\n".encode()
    assert len(line) == MAX_LINE
    assert parse_reply(line).message == msg
    assert parse_reply(line[:-1]).message == msg
    assert encode_reply(ErrorReply(1, BADLINE, msg)) == line
    for bad in (f"ERR 1 BADLINE {msg}x\n".encode(), f"ERR 1 BADLINE {msg}x", f"ERR 1 BADLINE {msg}\r\n"):
        with pytest.raises(AsciiError, match=f"longer than {MAX_LINE}") as ei:
            parse_reply(bad)
        assert ei.value.code == TOOLONG
        assert ei.value.seq == 1
    with pytest.raises(AsciiError) as ei:
        encode_reply(ErrorReply(1, BADLINE, msg + "x"))
    assert ei.value.code == TOOLONG
    with pytest.raises(AsciiError) as ei:
        parse_request(b"PING 1 " + b"\xff" * 10_000_000)
    assert ei.value.code == TOOLONG


def test_seq_salvage():
    assert try_seq(b"OVR 17 r1 nan\n") == 17
    assert try_seq("HOLD 5") == 5
    assert try_seq("PING 5\r\n") == 5
    assert try_seq(b"GARBAGE 42 \xff") == 42
    assert try_seq(b"PING x") is None
    assert try_seq(b"PING") is None
    assert try_seq(b"PING 01") is None
    assert try_seq(f"PING {2**63}") is None
    assert try_seq(b"\xff\xfe") is None
    assert try_seq(None) is None
    with pytest.raises(AsciiError) as ei:
        parse_request(b"OVR 17 r1 nan\n")
    assert ei.value.seq == 17
    with pytest.raises(AsciiError) as ei:
        parse_request(b"OVR x r1 nan\n")
    assert ei.value.seq is None


# --- encoder validation -------------------------------------------------------

BAD_MESSAGES = [
    (OverrideCommand(1, "r1", math.nan), RANGE, "not finite"),
    (OverrideCommand(1, "r1", math.inf), RANGE, "not finite"),
    (OverrideCommand(1, "r1", 100.5), RANGE, "outside [0, 100]"),
    (OverrideCommand(1, "r1", -0.1), RANGE, "outside [0, 100]"),
    (OverrideCommand(1, "r1", "50"), BADLINE, "expected a real number, got str"),
    (OverrideCommand(1, "r1", True), BADLINE, "expected a real number, got bool"),
    (OverrideCommand(1, "r 1", 50.0), BADLINE, "OVR robot"),
    (OverrideCommand(1, "", 50.0), BADLINE, "OVR robot"),
    (OverrideCommand(1, "r" * 65, 50.0), BADLINE, "OVR robot"),
    (OverrideCommand(1, "r\u00e91", 50.0), BADLINE, "OVR robot"),
    (HoldCommand(-1, "r1"), RANGE, "HOLD seq"),
    (HoldCommand(2**63, "r1"), RANGE, "HOLD seq"),
    (ResumeCommand(1.0, "r1"), BADLINE, "RESUME seq: expected int, got float"),
    (Ping(True), BADLINE, "expected int, got bool"),
    (DistanceNotice(1, "r1", -1.0, "l", 1.0), RANGE, "DIST distance"),
    (DistanceNotice(1, "r1", 1.0, "l", math.nan), RANGE, "DIST speed"),
    (DistanceNotice(1, "r1", 1.0, "l:x", 1.0), BADLINE, "DIST link"),
    (DistanceNotice(1, "r1", 10**400, "l", 1.0), RANGE, "not representable"),
    ("PING 1", BADLINE, "not a request message: str"),
    (Ack(1, "OVR"), BADLINE, "not a request message: Ack"),
]


@pytest.mark.parametrize("msg,code,fragment", BAD_MESSAGES)
def test_encode_request_rejects(msg, code, fragment):
    with pytest.raises(AsciiError) as ei:
        encode_request(msg)
    assert ei.value.code == code
    assert fragment in str(ei.value)


def rj(**kw):
    base = dict(robot="r", state="RUN", override_percent=50.0, positions=(0.0,), velocities=None)
    base.update(kw)
    return RobotJoints(**base)


BAD_REPLY_MESSAGES = [
    (JointReply(1, 2, (rj(positions=(0.0, math.nan)),)), RANGE, "positions value 2"),
    (JointReply(1, 2, (rj(velocities=(math.inf,)),)), RANGE, "velocities value 1"),
    (JointReply(1, 2, (rj(velocities=(1.0, 2.0)),)), BADLINE, "2 velocities for 1 positions"),
    (JointReply(1, 2, (rj(override_percent=101.0),)), RANGE, "override_percent"),
    (JointReply(1, 2, (rj(state="WALK"),)), BADLINE, "state: expected one of"),
    (JointReply(1, 2, (rj(state=["RUN"]),)), BADLINE, "state: expected one of"),
    (JointReply(1, 2, (rj(robot="a b"),)), BADLINE, "JPOS block 1 robot"),
    (JointReply(1, 2, (rj(), rj())), BADLINE, "robot 'r' appears more than once"),
    (JointReply(1, 2, (rj(positions=0.0),)), BADLINE, "expected a tuple of floats"),
    (JointReply(1, 2, ("r",)), BADLINE, "expected RobotJoints"),
    (JointReply(1, -2, ()), RANGE, "JPOS time_ns"),
    (JointReply(1, 2, None), BADLINE, "JPOS robots"),
    (JointReply(1, 2, tuple(rj(robot=f"r{i}", positions=(0.12345678901234566,) * 16) for i in range(14))), TOOLONG, f"more than {MAX_LINE}"),
    (Ack(1, "JPOS?"), BADLINE, "ACK verb"),
    (Ack(1, ["OVR"]), BADLINE, "ACK verb"),
    (Ack(1, "OVR", "a b"), BADLINE, "ACK detail"),
    (Ack(1, "OVR", ""), BADLINE, "ACK detail"),
    (ErrorReply(1, "NOPE", "x"), BADLINE, "ERR code"),
    (ErrorReply(1, BADLINE, ""), BADLINE, "ERR message"),
    (ErrorReply(1, BADLINE, " x"), BADLINE, "must not start or end with a space"),
    (ErrorReply(1, BADLINE, "a\nb"), BADLINE, "printable ASCII"),
    (ErrorReply(-1, BADLINE, "x"), RANGE, "ERR seq"),
    (Ping(1), BADLINE, "not a reply message: Ping"),
]


@pytest.mark.parametrize("msg,code,fragment", BAD_REPLY_MESSAGES)
def test_encode_reply_rejects(msg, code, fragment):
    with pytest.raises(AsciiError) as ei:
        encode_reply(msg)
    assert ei.value.code == code
    assert fragment in str(ei.value)


def test_encode_accepts_int_numbers():
    assert encode_request(OverrideCommand(1, "r", 50)) == b"OVR 1 r 50.0\n"
    assert parse_request(encode_request(OverrideCommand(1, "r", 50))) == OverrideCommand(1, "r", 50.0)


# --- robustness: arbitrary input never raises anything but AsciiError ----------


def check_total(parse, encode, data):
    try:
        msg = parse(data)
    except AsciiError as e:
        assert e.code in CODES
        assert e.seq is None or 0 <= e.seq <= MAX_SEQ
        # The error is always reportable as an ERR line.
        assert parse_reply(encode_reply(ErrorReply(e.seq, e.code, str(e)))) == ErrorReply(e.seq, e.code, str(e))
        return
    assert isinstance(msg, REQUEST_TYPES if parse is parse_request else REPLY_TYPES)
    # A returned message is valid: it re-encodes (canonical floats may be longer).
    try:
        assert parse(encode(msg)) == msg
    except AsciiError as e:
        assert e.code == TOOLONG


def mutate(line: bytes, edits) -> bytes:
    b = bytearray(line)
    for op, pos, byte in edits:
        if not b:
            break
        pos %= len(b)
        if op == 0:
            b[pos] = byte
        elif op == 1:
            del b[pos]
        else:
            b.insert(pos, byte)
    return bytes(b)


edits = st.lists(st.tuples(st.integers(0, 2), st.integers(0, 2000), st.sampled_from(b" :,.-+eE0123456789-\r\n\x00\xff?abJPOSRUN")), max_size=4)
token_soup = st.lists(
    st.sampled_from(
        ["JPOS?", "JPOS", "OVR", "HOLD", "RESUME", "DIST", "PING", "ACK", "ERR", "-", "0", "1", "01", "9" * 20,
         "r1", "r1:RUN:50:0,1", "r1:RUN:50:0:1", "r2:IDLE:0:1e5", "nan", "inf", "1e999", "-0.0", "100", "x", "", " ",
         "BADLINE", "RUN", "1,2", ":", ","]
    ),
    max_size=8,
).map(" ".join)


@given(st.binary(max_size=1200) | st.text(max_size=300) | token_soup)
@settings(max_examples=500)
def test_parse_total_on_arbitrary_input(data):
    check_total(parse_request, encode_request, data)
    check_total(parse_reply, encode_reply, data)


@given(requests, edits)
@settings(max_examples=300)
def test_parse_request_total_on_mutations(msg, ed):
    data = mutate(encode_request(msg), ed)
    check_total(parse_request, encode_request, data)
    check_total(parse_reply, encode_reply, data)


@given(replies, edits)
@settings(max_examples=300, suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow])
def test_parse_reply_total_on_mutations(msg, ed):
    data = mutate(encode_or_skip(msg), ed)
    check_total(parse_reply, encode_reply, data)
    check_total(parse_request, encode_request, data)


# --- LineBuffer ---------------------------------------------------------------


def test_linebuffer_split_across_feeds():
    lb = LineBuffer()
    assert lb.feed(b"PI") == []
    assert lb.feed(b"NG 1") == []
    assert lb.buffered == 6
    assert lb.feed(b"\nPING") == [b"PING 1"]
    assert lb.feed(b" 2\r") == []
    assert lb.feed(b"\n") == [b"PING 2"]  # CRLF stripped
    assert lb.buffered == 0
    assert lb.feed(b"") == []


def test_linebuffer_many_lines_one_feed():
    lb = LineBuffer()
    data = b"".join(encode_request(Ping(i)) for i in range(100)) + b"PING 100"
    out = lb.feed(data)
    assert [parse_request(x) for x in out] == [Ping(i) for i in range(100)]
    assert lb.feed(b"\n\n") == [b"PING 100", b""]


def test_linebuffer_overlong_then_good():
    lb = LineBuffer()
    out = lb.feed(b"PING 42 " + b"x" * 5000 + b"\nPING 43\n")
    assert len(out) == 2
    assert isinstance(out[0], AsciiError) and out[0].code == TOOLONG and out[0].seq == 42
    assert out[1] == b"PING 43"


def test_linebuffer_boundary():
    lb = LineBuffer()
    ok = b"a" * (MAX_LINE - 1)
    assert lb.feed(ok + b"\n") == [ok]
    assert lb.feed(ok) == []
    assert lb.buffered == MAX_LINE - 1
    assert lb.feed(b"\n") == [ok]
    out = lb.feed(ok + b"a\nb\n")
    assert isinstance(out[0], AsciiError) and out[0].code == TOOLONG and out[0].seq is None
    assert out[1:] == [b"b"]
    # A MAX_LINE-byte physical line with CRLF is one byte too many.
    out = lb.feed(b"a" * (MAX_LINE - 1) + b"\r\n")
    assert len(out) == 1 and isinstance(out[0], AsciiError)


def test_linebuffer_memory_bounded():
    lb = LineBuffer()
    errors = []
    lb.feed(b"OVR 9 r1 ")
    for _ in range(2000):
        errors += lb.feed(b"7" * 4096)
        assert lb.buffered < MAX_LINE
    assert len(errors) == 1 and errors[0].code == TOOLONG and errors[0].seq == 9
    assert lb.buffered == 0
    assert lb.feed(b"777\nPING 1\n") == [b"PING 1"]


def test_linebuffer_overlong_across_feeds_reports_once():
    lb = LineBuffer()
    out = []
    for _ in range(MAX_LINE // 300 + 2):
        out += lb.feed(b"y" * 300)
    out += lb.feed(b"y\nok\n")
    assert [type(x) for x in out] == [AsciiError, bytes] and out[1] == b"ok"


@given(
    st.lists(st.binary(max_size=MAX_LINE + 500).map(lambda b: b.replace(b"\n", b"")), max_size=6),
    st.lists(st.integers(1, 2 * MAX_LINE), min_size=1, max_size=30),
)
def test_linebuffer_chunking_invariant(lines, cuts):
    stream = b"".join(line + b"\n" for line in lines)
    expected = []
    for line in lines:
        if len(line) + 1 > MAX_LINE:
            expected.append(TOOLONG)
        else:
            expected.append(line[:-1] if line.endswith(b"\r") else line)
    lb = LineBuffer()
    got = []
    pos = 0
    i = 0
    while pos < len(stream):
        n = cuts[i % len(cuts)]
        got += lb.feed(stream[pos : pos + n])
        assert lb.buffered < MAX_LINE
        pos += n
        i += 1
    assert [x.code if isinstance(x, AsciiError) else x for x in got] == expected
    assert lb.buffered == 0


def test_grammar_documented():
    for word in ("JPOS?", "OVR", "HOLD", "RESUME", "DIST", "PING", "ACK", "ERR", "MAX_LINE", *STATES, *CODES):
        assert word in A.GRAMMAR
