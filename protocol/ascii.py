"""ASCII line protocol between the gateway (client) and a robot controller."""

from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Real
from typing import ClassVar, Union

from protocol.errors import ProtocolError

GRAMMAR = r"""
Transport: TCP, request/response. The client sends one line; the controller
answers every line with exactly one line, echoing the client's seq.

line      = content [CR] LF          ; whole line incl. CR LF <= MAX_LINE (4096) octets
content   = 1*(%x20-7E)              ; printable ASCII only
SP        = %x20                     ; exactly one between tokens, none leading/trailing

uint      = "0" / %x31-39 *DIGIT     ; no sign, no leading zeros, value <= 2^63-1
seq       = uint                     ; chosen by the client, echoed in the reply
time-ns   = uint                     ; controller clock, nanoseconds
id        = 1*64(ALPHA / DIGIT / "_" / "." / "-")   ; robot ids, link names
number    = [sign] (1*DIGIT ["." *DIGIT] / "." 1*DIGIT) [("e" / "E") [sign] 1*DIGIT]
sign      = "+" / "-"                ; numbers must be finite: no nan/inf, no overflow
percent   = number                   ; 0 <= percent <= 100

; requests, client -> controller
request   = jpos-req / ovr / hold / resume / dist / ping
jpos-req  = "JPOS?"  SP seq
ovr       = "OVR"    SP seq SP id SP percent
hold      = "HOLD"   SP seq SP id
resume    = "RESUME" SP seq SP id
dist      = "DIST"   SP seq SP id SP distance SP id SP speed
distance  = number                   ; metres, >= 0 (min distance to the link)
speed     = number                   ; metres/second, >= 0 (speed of that link)
ping      = "PING"   SP seq

; replies, controller -> client
reply     = jpos / ack / err
jpos      = "JPOS" SP seq SP time-ns SP n-robots *(SP block)  ; exactly n-robots blocks
n-robots  = uint
block     = id ":" state ":" percent ":" values [":" values]  ; positions [velocities]
values    = number *15("," number)   ; 1..16 joints; velocities count = positions count
state     = "RUN" / "HOLD" / "STOPPING" / "DONE" / "IDLE" / "FAULT"
ack       = "ACK" SP seq SP ack-verb [SP detail]
ack-verb  = "OVR" / "HOLD" / "RESUME" / "DIST" / "PING"      ; JPOS? is answered by JPOS
detail    = 1*(%x21-7E)              ; one token, e.g. the applied percent
err       = "ERR" SP (seq / "-") SP code SP message        ; "-" when seq was unreadable
code      = "BADLINE" / "TOOLONG" / "UNKNOWN_ROBOT" / "RANGE" / "BUSY" / "INTERNAL"
message   = %x21-7E [*(%x20-7E) %x21-7E]   ; rest of line, no leading/trailing space

Robot ids are unique within one JPOS reply.
"""

MAX_LINE = 4096
MAX_SEQ = 2**63 - 1
MAX_ID = 64
MAX_JOINTS = 16

RUN = "RUN"
HOLD = "HOLD"
STOPPING = "STOPPING"
DONE = "DONE"
IDLE = "IDLE"
FAULT = "FAULT"
STATES = frozenset({RUN, HOLD, STOPPING, DONE, IDLE, FAULT})

BADLINE = "BADLINE"
TOOLONG = "TOOLONG"
UNKNOWN_ROBOT = "UNKNOWN_ROBOT"
RANGE = "RANGE"
BUSY = "BUSY"
INTERNAL = "INTERNAL"
CODES = frozenset({BADLINE, TOOLONG, UNKNOWN_ROBOT, RANGE, BUSY, INTERNAL})


_ID_CHARS = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_.-"
_NUM_CHARS = "0123456789.eE+-"
_LIST_CHARS = _NUM_CHARS + ","
_INF = math.inf
_isfinite = math.isfinite


class AsciiError(ProtocolError):
    """An invalid line or message.

    ``code`` is an ERR code: TOOLONG for over-long lines, RANGE for a
    well-formed value outside its allowed range (including non-finite
    overflow), BADLINE otherwise. ``seq`` is the line's seq when it could be
    salvaged, else None. The message is short printable ASCII, so
    ``ErrorReply(e.seq, e.code, str(e))`` is always encodable.
    """

    def __init__(self, message: str, code: str = BADLINE, seq: int | None = None):
        super().__init__(message)
        self.code = code
        self.seq = seq


# --- messages -----------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class JointRequest:
    """``JPOS? <seq>``: ask for the joint state of all robots."""

    VERB: ClassVar[str] = "JPOS?"
    seq: int


@dataclass(frozen=True, slots=True)
class OverrideCommand:
    """``OVR <seq> <robot> <percent>``: set a robot's speed override."""

    VERB: ClassVar[str] = "OVR"
    seq: int
    robot: str
    percent: float


@dataclass(frozen=True, slots=True)
class HoldCommand:
    """``HOLD <seq> <robot>``: stop a robot on its path."""

    VERB: ClassVar[str] = "HOLD"
    seq: int
    robot: str


@dataclass(frozen=True, slots=True)
class ResumeCommand:
    """``RESUME <seq> <robot>``: continue a held robot."""

    VERB: ClassVar[str] = "RESUME"
    seq: int
    robot: str


@dataclass(frozen=True, slots=True)
class DistanceNotice:
    """``DIST ...``: minimum distance (m) to a robot, its nearest link and that link's speed (m/s)."""

    VERB: ClassVar[str] = "DIST"
    seq: int
    robot: str
    distance: float
    link: str
    speed: float


@dataclass(frozen=True, slots=True)
class Ping:
    """``PING <seq>``: liveness check."""

    VERB: ClassVar[str] = "PING"
    seq: int


@dataclass(frozen=True, slots=True)
class RobotJoints:
    """One robot's block in a JPOS reply; velocities, if given, match positions in count."""

    robot: str
    state: str
    override_percent: float
    positions: tuple[float, ...]
    velocities: tuple[float, ...] | None = None


@dataclass(frozen=True, slots=True)
class JointReply:
    """``JPOS <seq> <time_ns> <n> <block>...``: joint state of all robots."""

    VERB: ClassVar[str] = "JPOS"
    seq: int
    time_ns: int
    robots: tuple[RobotJoints, ...]


@dataclass(frozen=True, slots=True)
class Ack:
    """``ACK <seq> <verb>[ <detail>]``: a command was accepted."""

    VERB: ClassVar[str] = "ACK"
    seq: int
    verb: str
    detail: str | None = None


@dataclass(frozen=True, slots=True)
class ErrorReply:
    """``ERR <seq|-> <code> <message>``: a line was refused; seq is None when unreadable."""

    VERB: ClassVar[str] = "ERR"
    seq: int | None
    code: str
    message: str


Request = Union[JointRequest, OverrideCommand, HoldCommand, ResumeCommand, DistanceNotice, Ping]
Reply = Union[JointReply, Ack, ErrorReply]

# Each message's verb is its class's VERB; these sets are derived from them.
REQUEST_TYPES: tuple[type, ...] = (JointRequest, OverrideCommand, HoldCommand, ResumeCommand, DistanceNotice, Ping)
REQUEST_VERBS = frozenset(cls.VERB for cls in REQUEST_TYPES)
ACK_VERBS = REQUEST_VERBS - {JointRequest.VERB}  # JPOS? is answered by JPOS


# --- shared helpers -----------------------------------------------------------


def _q(tok: object) -> str:
    # Quote a token for an error message: ASCII-escaped and truncated, so the
    # message itself always fits into an ERR line.
    s = tok if isinstance(tok, str) else str(tok)
    if len(s) > 40:
        return ascii(s[:40]) + "..."
    return ascii(s)


def _is_id(tok: object) -> bool:
    # strip() with a char set leaves something iff a char outside the set occurs.
    return isinstance(tok, str) and 0 < len(tok) <= MAX_ID and not tok.strip(_ID_CHARS)


def _check_frame(raw: object) -> str:
    """Return the content of one line: length, charset and terminator checked."""
    if isinstance(raw, str):
        size = len(raw)
        ends_lf = raw.endswith("\n")
    elif isinstance(raw, (bytes, bytearray, memoryview)):
        raw = bytes(raw)
        size = len(raw)
        ends_lf = raw.endswith(b"\n")
    else:
        raise AsciiError(f"expected a line as bytes or str, got {type(raw).__name__}")
    # Count the newline even when the caller already stripped it.
    if size + (0 if ends_lf else 1) > MAX_LINE:
        raise AsciiError(f"line longer than {MAX_LINE} bytes including the newline", TOOLONG)
    if isinstance(raw, bytes):
        try:
            s = raw.decode("ascii")
        except UnicodeDecodeError as e:
            raise AsciiError(f"byte 0x{raw[e.start]:02x} at offset {e.start} is not ASCII") from None
    else:
        s = raw
    if ends_lf:
        s = s[:-1]
    if s.endswith("\r"):
        s = s[:-1]
    if not (s.isascii() and s.isprintable()):
        for i, ch in enumerate(s):
            if not " " <= ch <= "~":
                raise AsciiError(f"character {ascii(ch)} at offset {i} is not printable ASCII")
    if not s:
        raise AsciiError("empty line")
    return s


def _tokens(s: str) -> list[str]:
    toks = s.split(" ")
    if "" in toks:
        if s[0] == " ":
            where = "leading space"
        elif s[-1] == " ":
            where = "trailing space"
        else:
            where = f"double space at offset {s.find('  ')}"
        raise AsciiError(f"tokens must be separated by single spaces: {where}")
    return toks


def _arity(toks: list[str], names: tuple[str, ...]) -> None:
    want = len(names) + 1
    if len(toks) != want:
        verb = toks[0]
        usage = " ".join((verb,) + names)
        if len(toks) < want:
            raise AsciiError(f"{verb}: missing {names[len(toks) - 1]} (expected '{usage}')")
        raise AsciiError(
            f"{verb}: unexpected extra token {_q(toks[want])} after {names[-1]} (expected '{usage}')"
        )


def _uint(tok: str, what: str) -> int:
    # isdigit() is ASCII-only here because the line was checked to be ASCII.
    if tok.isdigit() and (tok[0] != "0" or len(tok) == 1):
        if len(tok) <= 19:
            v = int(tok)
            if v <= MAX_SEQ:
                return v
        raise AsciiError(f"{what}: {_q(tok)} exceeds 2**63-1", RANGE)
    raise AsciiError(
        f"{what}: expected an unsigned decimal integer (no sign, no leading zeros), got {_q(tok)}"
    )


def _num(tok: str, what: str, lo: float = -_INF, hi: float = _INF) -> float:
    # The char-set check keeps float() from accepting "nan", "inf", "1_0", spaces.
    if not tok.strip(_NUM_CHARS):
        try:
            v = float(tok)
        except ValueError:
            pass
        else:
            if not _isfinite(v):
                raise AsciiError(f"{what}: {_q(tok)} is not a finite number", RANGE)
            if lo <= v <= hi:
                return v
            raise AsciiError(f"{what}: {_q(tok)} is outside [{_fmt_bound(lo)}, {_fmt_bound(hi)}]", RANGE)
    raise AsciiError(f"{what}: expected a finite decimal number, got {_q(tok)}")


def _fmt_bound(b: float) -> str:
    if b == _INF:
        return "inf"
    if b == -_INF:
        return "-inf"
    return f"{b:g}"


def _id(tok: str, what: str) -> str:
    if _is_id(tok):
        return tok
    raise AsciiError(f"{what}: expected 1..{MAX_ID} chars of [A-Za-z0-9_.-], got {_q(tok)}")


def _values(tok: str, what: str) -> tuple[float, ...]:
    # Fast path for the 4 ms cycle: one char-set check, split, float().
    if not tok.strip(_LIST_CHARS):
        try:
            vals = tuple(map(float, tok.split(",")))
        except ValueError:
            pass
        else:
            if len(vals) <= MAX_JOINTS and all(map(_isfinite, vals)):
                return vals
    # Slow path only to say precisely what is wrong.
    parts = tok.split(",")
    for j, p in enumerate(parts, 1):
        if not p:
            raise AsciiError(f"{what}: value {j} is empty (expected comma-separated numbers)")
        _num(p, f"{what} value {j}")
    raise AsciiError(f"{what}: {len(parts)} values, at most {MAX_JOINTS} joints allowed")


def try_seq(line: bytes | str) -> int | None:
    """Return the seq (second token) of a possibly invalid line, or None if unreadable."""
    return _salvage_seq(line, complete=True)


def _salvage_seq(line: object, complete: bool) -> int | None:
    try:
        if isinstance(line, (bytearray, memoryview)):
            line = bytes(line)
        if isinstance(line, bytes):
            line = line[: MAX_LINE + 1].decode("ascii", "replace")
        if not isinstance(line, str):
            return None
        if complete:
            line = line.rstrip("\n").rstrip("\r")
        parts = line.split(" ", 2)
        # A truncated head only counts if the seq token is known to be complete.
        if len(parts) < (2 if complete else 3):
            return None
        tok = parts[1]
        if tok.isascii() and tok.isdigit() and (tok[0] != "0" or len(tok) == 1) and len(tok) <= 19:
            v = int(tok)
            if v <= MAX_SEQ:
                return v
        return None
    except Exception:  # salvage is best effort and must never raise
        return None


# --- parsing ------------------------------------------------------------------


def _p_jpos_req(t: list[str]) -> Request:
    _arity(t, ("<seq>",))
    return JointRequest(_uint(t[1], "JPOS? <seq>"))


def _p_ovr(t: list[str]) -> Request:
    _arity(t, ("<seq>", "<robot>", "<percent>"))
    return OverrideCommand(
        _uint(t[1], "OVR <seq>"), _id(t[2], "OVR <robot>"), _num(t[3], "OVR <percent>", 0.0, 100.0)
    )


def _p_hold(t: list[str]) -> Request:
    _arity(t, ("<seq>", "<robot>"))
    return HoldCommand(_uint(t[1], "HOLD <seq>"), _id(t[2], "HOLD <robot>"))


def _p_resume(t: list[str]) -> Request:
    _arity(t, ("<seq>", "<robot>"))
    return ResumeCommand(_uint(t[1], "RESUME <seq>"), _id(t[2], "RESUME <robot>"))


def _p_dist(t: list[str]) -> Request:
    _arity(t, ("<seq>", "<robot>", "<distance_m>", "<link>", "<link_speed_mps>"))
    return DistanceNotice(
        _uint(t[1], "DIST <seq>"),
        _id(t[2], "DIST <robot>"),
        _num(t[3], "DIST <distance_m>", 0.0),
        _id(t[4], "DIST <link>"),
        _num(t[5], "DIST <link_speed_mps>", 0.0),
    )


def _p_ping(t: list[str]) -> Request:
    _arity(t, ("<seq>",))
    return Ping(_uint(t[1], "PING <seq>"))


_REQUEST_PARSERS = {
    JointRequest.VERB: _p_jpos_req,
    OverrideCommand.VERB: _p_ovr,
    HoldCommand.VERB: _p_hold,
    ResumeCommand.VERB: _p_resume,
    DistanceNotice.VERB: _p_dist,
    Ping.VERB: _p_ping,
}
_EXPECTED_REQUESTS = ", ".join(cls.VERB for cls in REQUEST_TYPES[:-1]) + " or " + REQUEST_TYPES[-1].VERB
_EXPECTED_ACKS = ", ".join(sorted(ACK_VERBS))


def parse_request(line: bytes | str) -> Request:
    """Parse one request line (newline optional); raise AsciiError on anything invalid."""
    try:
        toks = _tokens(_check_frame(line))
        parser = _REQUEST_PARSERS.get(toks[0])
        if parser is None:
            raise AsciiError(f"unknown request verb {_q(toks[0])} (expected {_EXPECTED_REQUESTS})")
        return parser(toks)
    except AsciiError as e:
        e.seq = _salvage_seq(line, complete=True)
        raise


def _p_block(blk: str, i: int) -> RobotJoints:
    where = f"JPOS block {i}"
    parts = blk.split(":")
    if not 4 <= len(parts) <= 5:
        raise AsciiError(
            f"{where}: expected '<robot>:<state>:<override>:<positions>[:<velocities>]', "
            f"got {len(parts)} ':'-fields in {_q(blk)}"
        )
    robot = _id(parts[0], f"{where} <robot>")
    state = parts[1]
    if state not in STATES:
        raise AsciiError(f"{where} <state>: expected one of {', '.join(sorted(STATES))}, got {_q(state)}")
    override = _num(parts[2], f"{where} <override_percent>", 0.0, 100.0)
    positions = _values(parts[3], f"{where} <positions>")
    velocities = None
    if len(parts) == 5:
        velocities = _values(parts[4], f"{where} <velocities>")
        if len(velocities) != len(positions):
            raise AsciiError(f"{where}: {len(velocities)} velocities for {len(positions)} positions")
    return RobotJoints(robot, state, override, positions, velocities)


def _p_jpos(t: list[str]) -> Reply:
    if len(t) < 4:
        _arity(t, ("<seq>", "<controller_time_ns>", "<n_robots>"))
    seq = _uint(t[1], "JPOS <seq>")
    time_ns = _uint(t[2], "JPOS <controller_time_ns>")
    n = _uint(t[3], "JPOS <n_robots>")
    blocks = t[4:]
    if len(blocks) != n:
        raise AsciiError(f"JPOS: <n_robots> is {n} but {len(blocks)} blocks follow")
    robots = tuple([_p_block(b, i) for i, b in enumerate(blocks, 1)])
    seen = {r.robot for r in robots}
    if len(seen) != len(robots):
        dup = next(r.robot for r in robots if sum(x.robot == r.robot for x in robots) > 1)
        raise AsciiError(f"JPOS: robot {_q(dup)} appears more than once")
    return JointReply(seq, time_ns, robots)


def _p_ack(t: list[str]) -> Reply:
    if len(t) < 3:
        _arity(t, ("<seq>", "<verb>"))
    if len(t) > 4:
        raise AsciiError(
            f"ACK: unexpected extra token {_q(t[4])} after <detail> (expected 'ACK <seq> <verb> [<detail>]')"
        )
    seq = _uint(t[1], "ACK <seq>")
    verb = t[2]
    if verb not in ACK_VERBS:
        raise AsciiError(f"ACK <verb>: expected one of {_EXPECTED_ACKS}, got {_q(verb)}")
    return Ack(seq, verb, t[3] if len(t) == 4 else None)


def _p_err(s: str) -> Reply:
    # The message is the rest of the line, so only the head is tokenized.
    t = s.split(" ", 3)
    if len(t) < 4:
        _tokens(s)
        _arity(t, ("<seq|->", "<code>", "<message>"))
    if "" in t[:3]:
        # s starts with "ERR", so an empty head token means a double space.
        raise AsciiError(f"tokens must be separated by single spaces: double space at offset {s.find('  ')}")
    seq = None if t[1] == "-" else _uint(t[1], "ERR <seq>")
    code = t[2]
    if code not in CODES:
        raise AsciiError(f"ERR <code>: expected one of {', '.join(sorted(CODES))}, got {_q(code)}")
    msg = t[3]
    if not msg:
        raise AsciiError("ERR <message>: must not be empty (line ends in a space)")
    if msg[0] == " " or msg[-1] == " ":
        raise AsciiError("ERR <message>: must not start or end with a space")
    return ErrorReply(seq, code, msg)


_ERR_HEAD = ErrorReply.VERB + " "


def parse_reply(line: bytes | str) -> Reply:
    """Parse one reply line (newline optional); raise AsciiError on anything invalid."""
    try:
        s = _check_frame(line)
        if s[:4] == _ERR_HEAD or s == ErrorReply.VERB:
            return _p_err(s)
        t = _tokens(s)
        verb = t[0]
        if verb == JointReply.VERB:
            return _p_jpos(t)
        if verb == Ack.VERB:
            return _p_ack(t)
        raise AsciiError(f"unknown reply verb {_q(verb)} (expected {JointReply.VERB}, {Ack.VERB} or {ErrorReply.VERB})")
    except AsciiError as e:
        e.seq = _salvage_seq(line, complete=True)
        raise


# --- encoding -----------------------------------------------------------------


def _e_uint(v: object, what: str) -> str:
    if isinstance(v, int) and not isinstance(v, bool):
        if 0 <= v <= MAX_SEQ:
            return str(int(v))
        raise AsciiError(f"{what}: {v} outside [0, 2**63-1]", RANGE)
    raise AsciiError(f"{what}: expected int, got {type(v).__name__}")


def _e_num(v: object, what: str, lo: float = -_INF, hi: float = _INF) -> str:
    if type(v) is not float:
        if isinstance(v, bool) or not isinstance(v, Real):
            raise AsciiError(f"{what}: expected a real number, got {type(v).__name__}")
        try:
            v = float(v)
        except (OverflowError, ValueError, TypeError):
            raise AsciiError(f"{what}: not representable as a float", RANGE) from None
    if not _isfinite(v):
        raise AsciiError(f"{what}: {v!r} is not finite", RANGE)
    if not lo <= v <= hi:
        raise AsciiError(f"{what}: {v!r} is outside [{_fmt_bound(lo)}, {_fmt_bound(hi)}]", RANGE)
    # repr() is the shortest string that float() maps back to the same value.
    return repr(v)


def _e_id(v: object, what: str) -> str:
    if _is_id(v):
        return v  # type: ignore[return-value]
    raise AsciiError(f"{what}: expected 1..{MAX_ID} chars of [A-Za-z0-9_.-], got {_q(v)}")


def _e_values(v: object, what: str) -> str:
    if not isinstance(v, (tuple, list)):
        raise AsciiError(f"{what}: expected a tuple of floats, got {type(v).__name__}")
    if not 1 <= len(v) <= MAX_JOINTS:
        raise AsciiError(f"{what}: {len(v)} values, expected 1..{MAX_JOINTS}")
    return ",".join([_e_num(x, f"{what} value {j}") for j, x in enumerate(v, 1)])


def _finish(text: str) -> bytes:
    data = (text + "\n").encode("ascii")
    if len(data) > MAX_LINE:
        raise AsciiError(f"encoded line is {len(data)} bytes, more than {MAX_LINE}", TOOLONG)
    return data


def encode_request(msg: Request) -> bytes:
    """Encode a request as one ASCII line ending in "\\n"; raise AsciiError if invalid."""
    if not isinstance(msg, REQUEST_TYPES):
        raise AsciiError(f"not a request message: {type(msg).__name__}")
    v = msg.VERB
    args = [_e_uint(msg.seq, f"{v} seq")]
    if isinstance(msg, OverrideCommand):
        args += [_e_id(msg.robot, f"{v} robot"), _e_num(msg.percent, f"{v} percent", 0.0, 100.0)]
    elif isinstance(msg, (HoldCommand, ResumeCommand)):
        args.append(_e_id(msg.robot, f"{v} robot"))
    elif isinstance(msg, DistanceNotice):
        args += [_e_id(msg.robot, f"{v} robot"), _e_num(msg.distance, f"{v} distance", 0.0), _e_id(msg.link, f"{v} link"),
                 _e_num(msg.speed, f"{v} speed", 0.0)]
    return _finish(" ".join([v, *args]))


def _e_block(r: object, i: int) -> str:
    where = f"JPOS block {i}"
    if not isinstance(r, RobotJoints):
        raise AsciiError(f"{where}: expected RobotJoints, got {type(r).__name__}")
    if not (isinstance(r.state, str) and r.state in STATES):
        raise AsciiError(f"{where} state: expected one of {', '.join(sorted(STATES))}, got {_q(r.state)}")
    out = (
        f"{_e_id(r.robot, where + ' robot')}:{r.state}:"
        f"{_e_num(r.override_percent, where + ' override_percent', 0.0, 100.0)}:"
        f"{_e_values(r.positions, where + ' positions')}"
    )
    if r.velocities is not None:
        vel = _e_values(r.velocities, where + " velocities")
        if len(r.velocities) != len(r.positions):
            raise AsciiError(f"{where}: {len(r.velocities)} velocities for {len(r.positions)} positions")
        out += ":" + vel
    return out


def _e_text(v: object, what: str, spaces: bool) -> str:
    if not isinstance(v, str) or not v:
        raise AsciiError(f"{what}: expected a non-empty str")
    if not (v.isascii() and v.isprintable()) or (not spaces and " " in v):
        kind = "printable ASCII" if spaces else "printable ASCII without spaces"
        raise AsciiError(f"{what}: must be {kind}, got {_q(v)}")
    if v[0] == " " or v[-1] == " ":
        raise AsciiError(f"{what}: must not start or end with a space")
    return v


def encode_reply(msg: Reply) -> bytes:
    """Encode a reply as one ASCII line ending in "\\n"; raise AsciiError if invalid."""
    if isinstance(msg, JointReply):
        robots = msg.robots
        if not isinstance(robots, (tuple, list)):
            raise AsciiError(f"JPOS robots: expected a tuple of RobotJoints, got {type(robots).__name__}")
        blocks = [_e_block(r, i) for i, r in enumerate(robots, 1)]
        ids = [r.robot for r in robots]
        if len(set(ids)) != len(ids):
            dup = next(x for x in ids if ids.count(x) > 1)
            raise AsciiError(f"JPOS: robot {_q(dup)} appears more than once")
        head = f"{msg.VERB} {_e_uint(msg.seq, 'JPOS seq')} {_e_uint(msg.time_ns, 'JPOS time_ns')} {len(blocks)}"
        text = " ".join([head, *blocks])
    elif isinstance(msg, Ack):
        if not (isinstance(msg.verb, str) and msg.verb in ACK_VERBS):
            raise AsciiError(f"ACK verb: expected one of {_EXPECTED_ACKS}, got {_q(msg.verb)}")
        text = f"{msg.VERB} {_e_uint(msg.seq, 'ACK seq')} {msg.verb}"
        if msg.detail is not None:
            text += " " + _e_text(msg.detail, "ACK detail", spaces=False)
    elif isinstance(msg, ErrorReply):
        seq = "-" if msg.seq is None else _e_uint(msg.seq, "ERR seq")
        if not (isinstance(msg.code, str) and msg.code in CODES):
            raise AsciiError(f"ERR code: expected one of {', '.join(sorted(CODES))}, got {_q(msg.code)}")
        text = f"{msg.VERB} {seq} {msg.code} {_e_text(msg.message, 'ERR message', spaces=True)}"
    else:
        raise AsciiError(f"not a reply message: {type(msg).__name__}")
    return _finish(text)


# --- stream framing -----------------------------------------------------------


class LineBuffer:
    """Split a TCP byte stream into lines, holding at most MAX_LINE - 1 bytes."""

    __slots__ = ("_buf", "_discarding")

    def __init__(self) -> None:
        self._buf = bytearray()
        self._discarding = False

    @property
    def buffered(self) -> int:
        """Bytes of an incomplete line currently held."""
        return len(self._buf)

    def feed(self, data: bytes) -> list[bytes | AsciiError]:
        """Return the lines completed by ``data`` (without "\\n" / "\\r\\n"), in order.

        An over-long line yields one AsciiError (code TOOLONG, seq salvaged
        from its head when possible) as soon as it is detected; the rest of
        it up to the next newline is dropped.
        """
        if not isinstance(data, bytes):
            data = bytes(data)
        out: list[bytes | AsciiError] = []
        buf = self._buf
        start = 0
        end = len(data)
        while start < end:
            nl = data.find(b"\n", start)
            if self._discarding:
                if nl < 0:
                    break
                self._discarding = False
                start = nl + 1
                continue
            if nl < 0:
                # Even a newline in the next byte could not make a pending
                # MAX_LINE bytes valid, so report now instead of buffering.
                if len(buf) + end - start >= MAX_LINE:
                    out.append(self._too_long(data, start))
                    self._discarding = True
                else:
                    buf += data[start:]
                break
            if len(buf) + nl - start + 1 > MAX_LINE:
                out.append(self._too_long(data, start))
            else:
                if buf:
                    buf += data[start:nl]
                    line = bytes(buf)
                    buf.clear()
                else:
                    line = data[start:nl]
                if line.endswith(b"\r"):
                    line = line[:-1]
                out.append(line)
            start = nl + 1
        return out

    def _too_long(self, data: bytes, start: int) -> AsciiError:
        head = bytes(self._buf[:64]) + data[start : start + 64]
        self._buf.clear()
        return AsciiError(
            f"line longer than {MAX_LINE} bytes including the newline",
            TOOLONG,
            _salvage_seq(head[:64], complete=False),
        )


__all__ = [
    "GRAMMAR",
    "MAX_LINE",
    "MAX_SEQ",
    "MAX_ID",
    "MAX_JOINTS",
    "RUN",
    "HOLD",
    "STOPPING",
    "DONE",
    "IDLE",
    "FAULT",
    "STATES",
    "BADLINE",
    "TOOLONG",
    "UNKNOWN_ROBOT",
    "RANGE",
    "BUSY",
    "INTERNAL",
    "CODES",
    "REQUEST_TYPES",
    "REQUEST_VERBS",
    "ACK_VERBS",
    "AsciiError",
    "JointRequest",
    "OverrideCommand",
    "HoldCommand",
    "ResumeCommand",
    "DistanceNotice",
    "Ping",
    "RobotJoints",
    "JointReply",
    "Ack",
    "ErrorReply",
    "Request",
    "Reply",
    "encode_request",
    "encode_reply",
    "parse_request",
    "parse_reply",
    "try_seq",
    "LineBuffer",
]
