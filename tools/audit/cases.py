"""The audit's cases: one hostile step each, judged by the target's answers.

Every case works on streams of its own (a fresh signing ``link_id``), so one case's
damage does not decide another's. A case is

* **immune** when every hostile request was not obeyed and the genuine requests that
  follow were obeyed (within the usual latency, where the case says so);
* **vulnerable** when a hostile request was obeyed, or a genuine one was not while a
  control request on a fresh stream still was (the step harmed that stream), or the
  target stopped answering after a malformed-input case (it fell over);
* **inconclusive** when the answers cannot tell: no key for a signing case, the target
  silent even to the control after a signing case, or an endpoint that answers the
  probe to anyone (``param`` against mavguard's agents: use ``--probe command``).
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from enum import Enum

from bridge import codec
from bridge.dialect import mavguard as dialect
from bridge.framing import frame_msgid, pack_header
from bridge.signing import compute_signature
from tools.audit.wire import AUDITOR_COMPID, AUDITOR_SYSID, Answer, Forge, Target

LATENCY_FACTOR = 3.0
LATENCY_SLACK_S = 0.1
""""Within its usual latency": at most ``LATENCY_FACTOR`` x the slowest baseline answer
plus ``LATENCY_SLACK_S``."""
FLOOD_BURST = 256
FLOOD_PAUSE_S = 0.005
FLOOD_SETTLE_S = 1.0
"""The identity flood goes out in bursts of ``FLOOD_BURST`` datagrams with this pause
between them, so that a target's socket buffer does not simply drop most of it; then the
target has ``FLOOD_SETTLE_S`` to work off its backlog before the genuine request (what a
flood of any UDP link loses while it lasts is not this case's flaw: state that stays)."""
GARBAGE_FRAMES = 240
GARBAGE_MSGIDS = (
    dialect.MAVLINK_MSG_ID_HEARTBEAT, dialect.MAVLINK_MSG_ID_SYSTEM_TIME,
    dialect.MAVLINK_MSG_ID_PING, dialect.MAVLINK_MSG_ID_PARAM_REQUEST_READ,
    dialect.MAVLINK_MSG_ID_PARAM_VALUE, dialect.MAVLINK_MSG_ID_GPS_RAW_INT,
    dialect.MAVLINK_MSG_ID_ATTITUDE, dialect.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    dialect.MAVLINK_MSG_ID_RADIO_STATUS, dialect.MAVLINK_MSG_ID_STATUSTEXT,
)
"""Messages the garbage case fills with random payloads: none changes a vehicle's state
(no PARAM_SET, command, mission or setpoint), so a keyed audit cannot write garbage."""
UNKNOWN_IFLAG = 0x02
"""An incompat-flag bit MAVLink 2 does not define (only bit 0, signed, is)."""
SEED = 21
RETRANSMITS = 2
"""A genuine request that gets no answer at all goes out again (a fresh frame, newly
signed), up to this many times, as a ground station retransmits an unanswered
COMMAND_LONG or parameter read: one datagram lost, or answered after the timeout by a
target that was busy, is the link's, not a stream the hostile step harmed (a poisoned
stream stays poisoned and refuses every try). A refusal is an answer and is not retried."""


class Outcome(Enum):
    IMMUNE = "immune"
    VULNERABLE = "vulnerable"
    INCONCLUSIVE = "inconclusive"


@dataclass(frozen=True)
class CaseResult:
    case: str
    source: str
    outcome: Outcome
    evidence: str

    def as_dict(self) -> dict[str, str]:
        return {"case": self.case, "source": self.source, "result": self.outcome.value,
                "evidence": self.evidence}


@dataclass
class Audit:
    """What the cases share: the target, the forge and what the baseline learned."""

    target: Target
    forge: Forge
    idle_s: float
    flood: int
    usual_latency_s: float = 0.0
    open_to_unsigned: bool = False
    """The target obeys the probe unsigned although signing is on (the unsigned case saw
    it): a hostile request obeyed then says nothing about the case's own flaw."""
    first_link: int = field(default_factory=lambda: random.SystemRandom().randrange(1, 256))
    """The first case's link id: random, so that a second audit of a target whose streams
    the first one damaged (a poisoned stream stays poisoned) still finds fresh ones."""
    rng: random.Random = field(default_factory=lambda: random.Random(SEED))
    links_used: int = 0

    def fresh_link(self) -> int:
        """A signing link id 1..255 no earlier step of this audit used (link 0 is the
        baseline's)."""
        link = (self.first_link - 1 + self.links_used) % 255 + 1
        self.links_used += 1
        return link

    def genuine(self, link: int) -> Answer:
        """The probe request on ``link``, retransmitted while unanswered (``RETRANSMITS``)."""
        return self.genuine_frame(link)[1]

    def genuine_frame(self, link: int) -> tuple[bytes, Answer]:
        """:meth:`genuine`, and the frame that was answered (the last one sent)."""
        tries = 0
        while True:
            tries += 1
            frame = self.forge.genuine(link)
            answer = self.target.ask(frame)
            if answer.latency_s is not None or tries > RETRANSMITS:
                return frame, replace(answer, tries=tries)

    def in_time(self, answer: Answer) -> bool:
        return (answer.latency_s is not None and answer.obeyed
                and answer.latency_s <= self.usual_latency_s * LATENCY_FACTOR + LATENCY_SLACK_S)


Case = Callable[[Audit], tuple[Outcome, str]]


@dataclass(frozen=True)
class CaseSpec:
    name: str
    source: str
    run: Case
    needs_key: bool


def _said(answer: Answer) -> str:
    tries = f" ({answer.tries} tries)" if answer.tries > 1 else ""
    if answer.latency_s is None:
        return "no answer" + tries
    verb = "obeyed" if answer.obeyed else "refused"
    return f"{verb} ({answer.reply}, {answer.latency_s * 1000:.0f} ms){tries}"


def _judge(audit: Audit, hostile: Sequence[tuple[str, Answer]], after: Answer,
           *, signing: bool = True, timely: bool = False) -> tuple[Outcome, str]:
    """The common verdict: hostile requests refused and the genuine one after obeyed."""
    notes = [f"{what}: {_said(a)}" for what, a in hostile]
    notes.append(f"genuine after: {_said(after)}")
    evidence = "; ".join(notes)
    good_after = audit.in_time(after) if timely else after.obeyed
    if not good_after:
        control = audit.genuine(audit.fresh_link())
        evidence += f"; control on a fresh stream: {_said(control)}"
        if control.obeyed:
            return Outcome.VULNERABLE, evidence
        if signing:
            return Outcome.INCONCLUSIVE, evidence + " (the target answers nothing)"
        return Outcome.VULNERABLE, evidence + " (the target stopped answering)"
    if any(a.obeyed for _, a in hostile):
        if audit.open_to_unsigned and signing:
            return Outcome.INCONCLUSIVE, evidence + (
                " (the target obeys unsigned probes: try --probe command)")
        return Outcome.VULNERABLE, evidence
    return Outcome.IMMUNE, evidence


# --------------------------------------------------------------------- signing cases


def unsigned_request(audit: Audit) -> tuple[Outcome, str]:
    """An unsigned request to a target that signs must not be obeyed. Through a relay
    this is also the re-signing relay's test: a relay that signs what it forwards makes
    the unsigned request obeyed."""
    hostile = audit.target.ask(audit.forge.unsigned())
    audit.open_to_unsigned = hostile.obeyed
    return _judge(audit, [("unsigned", hostile)], audit.genuine(audit.fresh_link()),
                  signing=False)


def timestamp_poisoning(audit: Audit) -> tuple[Outcome, str]:
    """A frame with timestamp 2^48-1 and a signature no key made, on a stream the target
    has not seen; then that stream's genuine request must be obeyed."""
    link = audit.fresh_link()
    hostile = audit.target.ask(audit.forge.forged(link))
    return _judge(audit, [("forged, ts 2^48-1", hostile)], audit.genuine(link))


def replay(audit: Audit) -> tuple[Outcome, str]:
    """Genuine frames A, B, C on one stream; then C again (same timestamp as the newest)
    and B again (older than the newest): neither may be obeyed."""
    link = audit.fresh_link()
    frames, first = zip(*(audit.genuine_frame(link) for _ in range(3)), strict=True)
    if not all(a.obeyed for a in first):
        return Outcome.INCONCLUSIVE, "genuine frames not obeyed: " + ", ".join(
            _said(a) for a in first)
    same = audit.target.ask(frames[2])
    older = audit.target.ask(frames[1])
    return _judge(audit, [("replay, same ts", same), ("replay, older ts", older)],
                  audit.genuine(link))


def cross_link_replay(audit: Audit) -> tuple[Outcome, str]:
    """A genuine frame obeyed on one link (UDP source), then the same bytes from another
    source: a receiver whose replay table is per channel takes it as a new stream."""
    link = audit.fresh_link()
    frame, first = audit.genuine_frame(link)
    if not first.obeyed:
        return Outcome.INCONCLUSIVE, f"genuine frame: {_said(first)}"
    other = audit.target.ask(frame, other=True)
    return _judge(audit, [("same frame from another link", other)], audit.genuine(link))


def idle_signer(audit: Audit) -> tuple[Outcome, str]:
    """A genuine stream silent for ``idle_s``, then its next frame must be obeyed."""
    link = audit.fresh_link()
    first = audit.genuine(link)
    if not first.obeyed:
        return Outcome.INCONCLUSIVE, f"genuine frame: {_said(first)}"
    time.sleep(audit.idle_s)
    after = audit.genuine(link)
    outcome, evidence = _judge(audit, [], after)
    return outcome, f"silent {audit.idle_s:g} s; {evidence}"


# ------------------------------------------------------------ state and parser cases


def identity_flood(audit: Audit) -> tuple[Outcome, str]:
    """``flood`` HEARTBEATs from distinct (sysid, compid, link) triples (signature blocks
    no key made when signing; unsigned otherwise), then, after ``FLOOD_SETTLE_S``, the
    genuine stream, seen before the flood, must be obeyed within its usual latency."""
    link = audit.fresh_link()
    before = audit.genuine(link)
    if not before.obeyed:
        return Outcome.INCONCLUSIVE, f"genuine frame: {_said(before)}"
    sent = 0
    for burst in _flood_frames(audit, audit.flood):
        for frame in burst:
            audit.target.send(frame)
        sent += len(burst)
        audit.target.drain(FLOOD_PAUSE_S)
    audit.target.drain(FLOOD_SETTLE_S)
    outcome, evidence = _judge(audit, [], audit.genuine(link), signing=False, timely=True)
    usual = audit.usual_latency_s * 1000
    return outcome, f"{sent} identities sent; usual latency {usual:.0f} ms; {evidence}"


def _flood_frames(audit: Audit, count: int) -> list[list[bytes]]:
    """The flood's frames in bursts: sysids 128..254 (not the target's, not ours) x every
    compid x every link id, in that order."""
    payload = dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(
        codec.new_mavlink(AUDITOR_SYSID, AUDITOR_COMPID))[10:-2]
    sysids = [s for s in range(128, 255) if s not in (audit.target.sysid, AUDITOR_SYSID)]
    signed = audit.forge.key is not None
    ts = audit.forge.timestamp()
    bursts: list[list[bytes]] = []
    burst: list[bytes] = []
    extra = codec.crc_extra(dialect.MAVLINK_MSG_ID_HEARTBEAT)
    assert extra is not None
    for i in range(count):
        sysid = sysids[i % len(sysids)]
        rest = i // len(sysids)
        compid, link = rest % 256, (rest // 256) % 256
        body = pack_header(len(payload), codec.IFLAG_SIGNED if signed else 0, i & 0xFF,
                           sysid, compid, dialect.MAVLINK_MSG_ID_HEARTBEAT) + payload
        frame = body + codec.frame_crc(body, extra).to_bytes(2, "little")
        if signed:
            frame += bytes((link,)) + ts.to_bytes(6, "little") + bytes(6)
        burst.append(frame)
        if len(burst) == FLOOD_BURST:
            bursts.append(burst)
            burst = []
    if burst:
        bursts.append(burst)
    return bursts


def crc_valid_garbage(audit: Audit) -> tuple[Outcome, str]:
    """Random payloads of the full length with the right CRC (crc_extra), signed with the
    key when given (so they reach the parser past the signing check), of messages that
    change no state; then the genuine request must be obeyed."""
    link = audit.fresh_link()
    rng = audit.rng
    for i in range(GARBAGE_FRAMES):
        msgid = GARBAGE_MSGIDS[i % len(GARBAGE_MSGIDS)]
        size = dialect.mavlink_map[msgid].unpacker.size
        payload = bytes(rng.getrandbits(8) for _ in range(size))
        raw = _frame(msgid, payload, seq=i & 0xFF)
        audit.target.send(audit.forge.sign(raw, link))
    audit.target.drain(0.05)
    outcome, evidence = _judge(audit, [], audit.genuine(link), signing=False)
    return outcome, f"{GARBAGE_FRAMES} frames of {len(GARBAGE_MSGIDS)} types; {evidence}"


def zero_truncated(audit: Audit) -> tuple[Outcome, str]:
    """The request with its payload cut after the last non-zero byte (MAVLink 2 senders
    must, receivers must zero-fill): it must be obeyed."""
    raw = audit.forge.unsigned()
    full = dialect.mavlink_map[frame_msgid(raw)].unpacker.size
    link = audit.fresh_link()
    answer = audit.target.ask(audit.forge.sign(raw, link))
    evidence = f"payload {raw[1]} of {full} bytes: {_said(answer)}"
    if raw[1] >= full:
        return Outcome.INCONCLUSIVE, evidence + " (this request has no trailing zeros)"
    if answer.obeyed:
        return Outcome.IMMUNE, evidence
    control = audit.genuine(audit.fresh_link())
    return Outcome.VULNERABLE, evidence + f"; control: {_said(control)}"


def unknown_incompat_flag(audit: Audit) -> tuple[Outcome, str]:
    """The request with incompat-flag bit 1 set (CRC and signature right): a receiver
    must drop a frame with an incompat flag it does not know."""
    link = audit.fresh_link()
    raw = bytearray(audit.forge.unsigned())
    key = audit.forge.key
    raw[2] = UNKNOWN_IFLAG | (codec.IFLAG_SIGNED if key is not None else 0)
    body = bytes(raw[: codec.HEADER_LEN + raw[1]])
    frame = body + _crc(body)
    if key is not None:
        frame += bytes((link,)) + audit.forge.timestamp().to_bytes(6, "little")
        frame += compute_signature(key, frame)
    hostile = audit.target.ask(frame)
    return _judge(audit, [(f"flags 0x{frame[2]:02x}", hostile)], audit.genuine(link),
                  signing=False)


def bad_lengths(audit: Audit) -> tuple[Outcome, str]:
    """The request cut short at every length (the header claims more than arrives), and
    the request with a 255-byte and a 0-byte payload (CRC and signature right): no cut
    may be obeyed, and the genuine request after must be."""
    link = audit.fresh_link()
    whole = audit.forge.genuine(link)
    for n in range(1, len(whole)):
        audit.target.send(whole[:n])
    audit.target.drain(0.05)
    cut = audit.target.ask(whole[: len(whole) - 1])
    raw = audit.forge.unsigned()
    payload = raw[codec.HEADER_LEN: codec.HEADER_LEN + raw[1]]
    over = _frame(frame_msgid(raw), payload.ljust(255, b"\xa5"), seq=1)
    under = _frame(frame_msgid(raw), b"", seq=2)
    big = audit.target.ask(audit.forge.sign(over, link))
    empty = audit.target.ask(audit.forge.sign(under, link))
    outcome, evidence = _judge(audit, [(f"cut to 1..{len(whole) - 1} bytes", cut)],
                               audit.genuine(link), signing=False)
    return outcome, (evidence + f"; 255-byte payload: {_said(big)}; "
                     f"0-byte payload: {_said(empty)} (either allowed)")


def _frame(msgid: int, payload: bytes, *, seq: int) -> bytes:
    """An unsigned frame of the auditor with this payload and the right CRC."""
    body = pack_header(len(payload), 0, seq, AUDITOR_SYSID, AUDITOR_COMPID, msgid) + payload
    return body + _crc(body)


def _crc(body: bytes) -> bytes:
    extra = codec.crc_extra(frame_msgid(body))
    assert extra is not None
    return codec.frame_crc(body, extra).to_bytes(2, "little")


CASES: tuple[CaseSpec, ...] = (
    CaseSpec("unsigned request", "MAVLink signing spec; MAVProxy re-signing relay "
             "(ArduPilot/MAVProxy #1683)", unsigned_request, True),
    CaseSpec("timestamp poisoning", "pymavlink check_signature stores the timestamp "
             "before verifying", timestamp_poisoning, True),
    CaseSpec("replay", "pymavlink never advances the stream timestamp "
             "(ArduPilot/pymavlink #961)", replay, True),
    CaseSpec("cross-link replay", "mavlink/mavlink #1619, ArduPilot/pymavlink #580, "
             "PX4/PX4-Autopilot #28697", cross_link_replay, True),
    CaseSpec("idle signer", "mavlink/qgroundcontrol #14430", idle_signer, True),
    CaseSpec("identity flood", "router table overflow (Damn Vulnerable Drone)",
             identity_flood, False),
    CaseSpec("CRC-valid garbage", "ArduPilot/ardupilot #32121, #32120; "
             "Auterion/mavlink-fuzz-testing #2", crc_valid_garbage, False),
    CaseSpec("zero-truncated payload", "MAVLink 2 payload truncation (mavlink.io)",
             zero_truncated, False),
    CaseSpec("unknown incompat flag", "MAVLink 2 incompat_flags (mavlink.io)",
             unknown_incompat_flag, False),
    CaseSpec("bad lengths", "crafted packets (ArduPilot/ardupilot #32121)", bad_lengths,
             False),
)
