"""The command gateway: bus payloads in, supervisor events and selection changes out.

Two stages, split by thread:

1. :class:`CommandIntake` runs on Zenoh callback threads.  It decodes the
   payload strictly (:func:`rtctl.protocol.messages.decode`), authorizes it by role
   and key, parses the text with the one :class:`CommandLanguage`, and drops
   duplicates and replays (sequence number per sender).  Every message is
   recorded, admitted or refused with its reason.  A stop is latched at once
   (:class:`safety.reactions.StopLatch`, read first by the next loop cycle);
   every other admitted command goes into :attr:`CommandIntake.inbox`.
   Nothing here depends on the supervisor's state, so no state is shared
   with the loop.
2. :class:`CommandDispatcher` runs on the loop thread: :meth:`drain`
   takes at most ``max_per_cycle`` requests from the inbox and applies each
   against the current state: targets and display commands change only the
   :class:`ActiveSelection` (idle and armed); arm / disarm / go / reset
   become supervisor events; while moving only stop is accepted.

Roles: Zenoh authenticates each peer (user/password) and its ACL lets only
the operator put on the command keys and only the safety officer on
seed/safety/*, so the key a message arrived on names its role.  The stop
rule: a stop is never dropped, not even a duplicate or a replay (stopping
twice is safe; ignoring a stop is not); it is recorded as such.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from rtctl.protocol.bus import Keys, Role
from rtctl.protocol.codes import StopCode
from rtctl.protocol.language import Command, CommandError, CommandKind, CommandLanguage
from rtctl.protocol.messages import CommandMessage, MessageError, SafetyMessage, VoiceCommandMessage, decode
from safety.machine import Recorder, SafetyEvent, SafetyState, SafetySupervisor, StopReason, SupervisorInputs
from safety.reactions import StopLatch
from safety.selection import ActiveSelection, SelectionError

log = logging.getLogger(__name__)

_DISPLAY_KINDS = frozenset(
    {
        CommandKind.TARGET,
        CommandKind.NEXT,
        CommandKind.BACK,
        CommandKind.JOG,
        CommandKind.SHOW_PATH,
        CommandKind.HIDE_PATH,
        CommandKind.CANCEL,
    }
)
# a change of the pending goal; with require_confirmation off it also starts the motion (the paper's way)
_GOAL_KINDS = frozenset({CommandKind.TARGET, CommandKind.NEXT, CommandKind.BACK, CommandKind.JOG})
_DISPLAY_STATES = frozenset({SafetyState.IDLE, SafetyState.ARMED})
# words of the safety officer that an operator channel must not carry
_SAFETY_WORDS = frozenset({"reset"})


@dataclass(frozen=True, slots=True)
class Channel:
    """What a command key carries: its name in records, payload schema and default role."""

    name: str
    model: type
    role: Role


def command_channels(keys: Keys) -> dict[str, Channel]:
    """The keys the gateway listens to."""
    return {
        keys.voice_command: Channel("voice", VoiceCommandMessage, Role.OPERATOR),
        keys.console_command: Channel("console", CommandMessage, Role.OPERATOR),
        keys.safety_stop: Channel("safety_stop", SafetyMessage, Role.SAFETY),
        keys.safety_reset: Channel("safety_reset", SafetyMessage, Role.SAFETY),
    }


@dataclass(frozen=True, slots=True)
class Request:
    """An admitted command: decoded, authorized, parsed, not a duplicate.

    ``command`` is the parsed language command (voice and console), ``event``
    the supervisor event of a safety key (``RESET``; stops never reach the
    inbox, they are latched).  ``received_s`` is monotonic seconds.
    """

    role: Role
    channel: str
    sender: str
    seq: int
    text: str
    command: Command | None
    event: SafetyEvent | None
    received_s: float

    @property
    def details(self) -> dict[str, Any]:
        return {
            "channel": self.channel,
            "sender": self.sender,
            "seq": self.seq,
            "role": self.role.value,
            "text": self.text,
        }


@dataclass(frozen=True, slots=True)
class Refusal:
    """Why a message was not admitted (also recorded)."""

    code: str
    message: str


class CommandIntake:
    """Stage 1 (Zenoh threads): decode, authorize, parse, dedupe, record; latch stops, queue the rest.

    Parameters
    ----------
    keys : Keys
    language : CommandLanguage
    latch : StopLatch
        stop commands go here, read first by the loop's next cycle.
    record : callable(kind, code, message, details), optional
        thread-safe and non-blocking (``AuditWriter.submit``).
    roles_by_key : mapping key -> frozenset of Role, optional
        who the ACL lets put on each key (``safety.access.roles_by_key``);
        default: the channel's own role.
    max_senders : int
        senders remembered per role for replay detection; a new one beyond is
        refused, except for a stop (honoured without being remembered).
    max_queued : int
        admitted commands waiting for the loop; beyond, new ones are refused (flood).
    max_rate_per_key_hz, burst : float
        token bucket per key, checked before any decoding: beyond it a message is
        dropped (a payload that mentions "stop" never is) and counted; the drops
        are recorded as one ``rate_limited`` record per key and second, not one
        each, so that a flood cannot buy the loop's interpreter time.
    clock : callable() -> float
        monotonic seconds.
    refusal_records_per_s : int
        refusals recorded one by one per key and reason code in each second; the
        ones beyond are counted and recorded as one ``refusals_counted`` record
        (count, window, first message) when the second is over
        (:meth:`flush_refusal_counts`, or the next refusal of that kind), so a
        flood of bad input costs the audit writer and seed/events a bounded
        number of records.
    """

    def __init__(
        self,
        keys: Keys,
        language: CommandLanguage,
        latch: StopLatch,
        record: Recorder | None = None,
        roles_by_key: Mapping[str, frozenset[Role]] | None = None,
        max_senders: int = 256,
        max_queued: int = 1000,
        max_rate_per_key_hz: float = 50.0,
        burst: float = 100.0,
        clock: Callable[[], float] = time.monotonic,
        refusal_records_per_s: int = 10,
    ):
        self.keys = keys
        self.language = language
        self.latch = latch
        self.channels = command_channels(keys)
        self._record = record or (lambda kind, code, message, details: None)
        self._roles = dict(roles_by_key or {k: frozenset({c.role}) for k, c in self.channels.items()})
        self.max_senders = max_senders
        self.max_queued = max_queued
        self._clock = clock
        self.inbox: queue.SimpleQueue[Request] = queue.SimpleQueue()
        self._last_seq: dict[Role, dict[tuple[str, str], int]] = {}  # role -> (channel, sender) -> seq
        # held only by Zenoh callback threads (several subscribers may call at once), never by the loop
        self._lock = threading.Lock()
        self.admitted = 0
        self.refused = 0
        self.rate_hz, self.burst = float(max_rate_per_key_hz), float(burst)
        self._buckets: dict[str, list[float]] = {}  # key -> [tokens, last refill s, dropped, last report s]
        self.rate_limited = 0
        self.refusal_records_per_s = int(refusal_records_per_s)
        # (key, code) -> [window start s, recorded in window, counted only, first message counted]
        self._refusal_windows: dict[tuple[str, str], list] = {}
        self._refusal_lock = threading.Lock()  # its own: _refuse is also called under self._lock

    @property
    def keys_listened(self) -> list[str]:
        return list(self.channels)

    def on_sample(self, sample) -> None:
        """Zenoh subscriber callback: ``session.declare_subscriber(key, intake.on_sample)``."""
        try:
            payload = sample.payload.to_bytes()
        except Exception as exc:  # a payload Zenoh cannot hand over is refused like any other
            self._refuse(
                str(sample.key_expr), Refusal("payload_unreadable", f"payload unreadable: {exc!r}"), {}
            )
            return
        self.admit(str(sample.key_expr), payload)

    def admit(self, key: str, payload: bytes | str, role: Role | None = None) -> Request | Refusal:
        """Admit one message; stops are latched, other requests queued in :attr:`inbox`.

        ``role`` is the sender's role when the transport knows it (in-process
        producers, tests); by default the key's role, which the Zenoh ACL
        guarantees.

        Returns
        -------
        Request or Refusal
            the refusal is also recorded (kind ``"refusal"``), nothing is queued.
        """
        now_s = self._clock()
        channel = self.channels.get(key)
        if channel is None:
            return self._refuse(key, Refusal("unknown_key", f"{key!r} is not a command key"), {})
        if not self._take_token(key, payload, now_s):
            return _RATE_LIMITED
        allowed = self._roles.get(key, frozenset({channel.role}))
        if role is None:
            role = channel.role
        base = {"channel": channel.name, "role": role.value}
        if role not in allowed:
            return self._refuse(key, Refusal("wrong_role", f"role {role.value} may not send on {key}"), base)
        try:
            msg = decode(channel.model, payload)
        except MessageError as err:
            return self._refuse(key, Refusal(f"payload_{err.code}", str(err)), base)
        base.update(sender=msg.sender, seq=msg.seq)
        command, event, text, problem = self._interpret(channel, msg)
        base["text"] = text
        is_stop = command is not None and command.kind is CommandKind.STOP
        # sequence check: per (channel, sender), strictly increasing; each role has its own table of
        # senders, so one role's senders never evict or block another's, and a stop goes through even
        # when its sender cannot be remembered (stopping twice is safe; ignoring a stop is not)
        with self._lock:
            table = self._last_seq.setdefault(role, {})
            ident = (channel.name, msg.sender)
            last = table.get(ident)
            if last is None and len(table) >= self.max_senders:
                full = Refusal(
                    "too_many_senders",
                    f"more than {self.max_senders} {role.value} senders; {msg.sender!r} refused",
                )
                if not is_stop:
                    return self._refuse(key, full, base)
                base["seq_problem"] = full.code  # honoured, not remembered
            elif last is not None and msg.seq <= last:
                dup = Refusal(
                    "duplicate" if msg.seq == last else "replay",
                    f"seq {msg.seq} from {msg.sender!r} on {channel.name} already seen (last {last})",
                )
                if not is_stop:
                    return self._refuse(key, dup, base)
                base["seq_problem"] = dup.code  # a stop is honoured anyway (see module docstring)
            else:
                table[ident] = msg.seq
        if problem is not None:
            return self._refuse(key, problem, base)
        req = Request(role, channel.name, msg.sender, msg.seq, text, command, event, now_s)
        if command is not None and command.kind is CommandKind.STOP:
            source = {"voice": "voice", "console": "operator_console"}.get(channel.name, "safety_officer")
            detail = f": {msg.reason}" if getattr(msg, "reason", "") else ""
            self.latch.request(
                StopReason(StopCode.STOP_COMMAND.value, f"stop from {source} {msg.sender!r}{detail}", source)
            )
            self._admitted("stop", f"stop from {msg.sender!r} latched", base)
            return req
        if self.inbox.qsize() >= self.max_queued:
            return self._refuse(
                key, Refusal("flooded", f"{self.max_queued} commands already wait for the loop"), base
            )
        self.inbox.put(req)
        self._admitted("admitted", f"{text!r} from {msg.sender!r} admitted", base)
        return req

    def _take_token(self, key: str, payload: bytes | str, now_s: float) -> bool:
        """Token bucket of ``key``; False = drop this message (counted, recorded once per second)."""
        with self._lock:
            b = self._buckets.get(key)
            if b is None:
                b = self._buckets[key] = [self.burst, now_s, 0, now_s]
            b[0] = min(self.burst, b[0] + (now_s - b[1]) * self.rate_hz)
            b[1] = now_s
            if b[0] >= 1.0:
                b[0] -= 1.0
                ok = True
            else:
                raw = payload if isinstance(payload, bytes) else str(payload).encode("utf-8", "replace")
                # a stop is never lost to the limiter (fail-safe); a fake "stop" is refused later
                ok = len(raw) <= 4096 and b"stop" in raw.lower()
                if not ok:
                    b[2] += 1
                    self.rate_limited += 1
            due = self._due_drops(key, b, now_s)
        if due is not None:
            self._record(*due)
        return ok

    def _due_drops(self, key: str, b: list, now_s: float, final: bool = False):
        """Under the lock: the record of a bucket's drops once its window is a second old (any age
        when ``final``), then a new window; else None."""
        if not b[2] or (now_s - b[3] < 1.0 and not final):
            return None
        dropped, since_s = int(b[2]), now_s - b[3]
        b[2], b[3] = 0, now_s
        return ("refusal", "rate_limited",
                f"{dropped} messages on {key} dropped in {since_s:.1f} s (limit {self.rate_hz:g}/s)",
                {"key": key, "dropped": dropped, "window_s": since_s})

    def _interpret(
        self, channel: Channel, msg
    ) -> tuple[Command | None, SafetyEvent | None, str, Refusal | None]:
        """(command, event, text, problem) of a decoded message."""
        if channel.name == "safety_stop":
            return Command(CommandKind.STOP), None, "stop", None
        if channel.name == "safety_reset":
            return None, SafetyEvent.RESET, "reset", None
        text = msg.text
        if channel.name == "voice":
            # the spoken words decide a stop (the word "stop" always means stop); otherwise the parsed form
            try:
                if self.language.parse(text).kind is CommandKind.STOP:
                    return Command(CommandKind.STOP), None, text, None
            except CommandError:
                pass
            text = msg.command
        if " ".join(text.lower().split()) in _SAFETY_WORDS:
            return None, None, text, Refusal("wrong_role", f"{text!r} is the safety officer's command")
        try:
            return self.language.parse(text), None, text, None
        except CommandError as err:
            return None, None, text, Refusal(err.code, str(err))

    def _admitted(self, code: str, message: str, details: dict[str, Any]) -> None:
        self.admitted += 1
        self._record("command", code, message, details)

    def _refuse(self, key: str, refusal: Refusal, details: dict[str, Any]) -> Refusal:
        self.refused += 1
        now_s = self._clock()
        with self._refusal_lock:
            w = self._refusal_windows.get((key, refusal.code))
            if w is None:
                w = self._refusal_windows[(key, refusal.code)] = [now_s, 0, 0, ""]
            due = self._due_count(key, refusal.code, w, now_s)
            record = w[1] < self.refusal_records_per_s
            if record:
                w[1] += 1
            else:
                w[2] += 1
                w[3] = w[3] or refusal.message
        if due is not None:
            self._record(*due)
        if record:
            d = {"key": key}
            d.update(details)
            self._record("refusal", refusal.code, refusal.message, d)
        return refusal

    def _due_count(self, key: str, code: str, w: list, now_s: float, final: bool = False):
        """Under the lock: the count record of a finished window (any window when ``final``), then a
        new window; else None."""
        if now_s - w[0] < 1.0 and not final:
            return None
        out = None
        if w[2]:
            out = ("refusal", "refusals_counted",
                   f"{w[2]} more {code} refusals on {key} in {now_s - w[0]:.1f} s (first: {w[3]})",
                   {"key": key, "code": code, "count": w[2], "window_s": now_s - w[0]})
        w[0], w[1], w[2], w[3] = now_s, 0, 0, ""
        return out

    def flush_refusal_counts(self, final: bool = False) -> int:
        """Record the counted refusals and rate-limit drops of finished windows (any thread; once a
        second), or of every window that holds a count when ``final`` (the service shutting down: no
        count is left unrecorded); returns how many records were written."""
        now_s = self._clock()
        with self._lock:
            due = [d for key, b in self._buckets.items()
                   if (d := self._due_drops(key, b, now_s, final)) is not None]
        with self._refusal_lock:
            due += [d for (key, code), w in self._refusal_windows.items()
                    if (d := self._due_count(key, code, w, now_s, final)) is not None]
        for d in due:
            self._record(*d)
        return len(due)


_RATE_LIMITED = Refusal("rate_limited", "dropped: more messages on this key than the rate limit")


@dataclass(frozen=True, slots=True)
class Decision:
    """What the dispatcher did with one request.

    ``start_motion`` is the selection to move to when ``go`` was accepted
    (the loop starts the trajectory towards it), else None.
    """

    accepted: bool
    code: str
    message: str
    start_motion: ActiveSelection | None = None
    event: SafetyEvent | None = (
        None  # the supervisor event asked for, if any (RESET accepted: clear the halt)
    )


TargetCheck = Callable[[ActiveSelection], "str | None"]


class CommandDispatcher:
    """Stage 2 (loop thread): apply admitted requests against the current state.

    Parameters
    ----------
    supervisor : SafetySupervisor
    language : CommandLanguage
        for ``n_depths`` (next / back bounds).
    require_confirmation : bool
        ``[safety] require_confirmation``: off = a goal change in armed also starts the motion.
    jog_step_mm, max_jog_offset_mm : float, mm
        ``[language] jog_step_mm`` and ``[safety] max_jog_offset_mm``.
    target_check : callable(ActiveSelection) -> str | None, optional
        None when the selection's pose (plan target + jog offset, through the
        registration) lies inside the workspace, else a sentence why not;
        called only on go.  Without it every selected target counts as reachable.
    record : callable(kind, code, message, details), optional
    """

    def __init__(
        self,
        supervisor: SafetySupervisor,
        language: CommandLanguage,
        require_confirmation: bool = True,
        jog_step_mm: float = 1.0,
        max_jog_offset_mm: float = 10.0,
        target_check: TargetCheck | None = None,
        record: Recorder | None = None,
    ):
        self.supervisor = supervisor
        self.language = language
        self.require_confirmation = require_confirmation
        self.jog_step_mm = jog_step_mm
        self.max_jog_offset_mm = max_jog_offset_mm
        self.target_check = target_check
        self._record = record or (lambda kind, code, message, details: None)
        self.selection = ActiveSelection()  # replaced, never mutated: other threads may read it

    def drain(
        self, inbox: queue.SimpleQueue, inputs: SupervisorInputs, max_per_cycle: int = 8
    ) -> list[Decision]:
        """Apply up to ``max_per_cycle`` queued requests (call after ``supervisor.cycle``)."""
        out = []
        for _ in range(max_per_cycle):
            try:
                req = inbox.get_nowait()
            except queue.Empty:
                break
            out.append(self.dispatch(req, inputs))
            if out[-1].start_motion is not None:
                break  # the loop must start the motion before anything else is applied
        return out

    def dispatch(self, req: Request, inputs: SupervisorInputs) -> Decision:
        """Apply one request; refusals are recorded and change nothing."""
        state = self.supervisor.state
        details = req.details
        if req.event is SafetyEvent.RESET:
            return self._event(SafetyEvent.RESET, req, inputs)
        cmd = req.command
        if cmd is None:  # cannot come from the intake; an in-process caller's mistake
            return self._refuse("no_command", "request carries no command", details)
        kind = cmd.kind
        if kind is CommandKind.STOP:
            why = StopReason(StopCode.STOP_COMMAND.value, f"stop from {req.sender!r}", req.channel)
            out = self.supervisor.stop(why)
            return Decision(True, out.code, out.message, None, SafetyEvent.STOP)
        if state is SafetyState.MOVING:
            return self._refuse(
                "only_stop_while_moving",
                f"{cmd.canonical!r} refused: only stop is accepted while moving",
                details,
            )
        if kind is CommandKind.ARM:
            return self._event(SafetyEvent.ARM, req, inputs)
        if kind is CommandKind.DISARM:
            return self._event(SafetyEvent.DISARM, req, inputs)
        if kind is CommandKind.GO:
            return self._go(req, inputs)
        if kind in _DISPLAY_KINDS:
            if state not in _DISPLAY_STATES:
                return self._refuse(
                    f"display_in_{state.value}",
                    f"{cmd.canonical!r} refused in {state.value}: selection changes only in idle and armed",
                    details,
                )
            try:
                new = self.selection.apply(
                    cmd, self.language.n_depths, self.jog_step_mm, self.max_jog_offset_mm
                )
            except SelectionError as err:
                return self._refuse(err.code, str(err), details)
            self.selection = new
            d = dict(
                details,
                target=new.target,
                jog_offset_mm=list(new.jog_offset_mm),
                path_visible=new.path_visible,
                version=new.version,
            )
            self._record(
                "command", "selection", f"{cmd.canonical}: active selection {new.target or 'none'}", d
            )
            if not self.require_confirmation and kind in _GOAL_KINDS and state is SafetyState.ARMED:
                return self._go(req, inputs)
            return Decision(True, "selection", f"active selection {new.target or 'none'}")
        return self._refuse("unknown_command", f"{cmd.canonical!r} has no meaning here", details)

    def _go(self, req: Request, inputs: SupervisorInputs) -> Decision:
        sel = self.selection
        inputs.target_selected = sel.target is not None
        problem = None
        if sel.target is not None and self.target_check is not None:
            problem = self.target_check(sel)
        inputs.target_reachable = sel.target is not None and problem is None
        inputs.target_problem = problem or ""
        detail = dict(req.details, target=sel.target, jog_offset_mm=list(sel.jog_offset_mm))
        if problem:
            detail["target_problem"] = problem
        out = self.supervisor.request(SafetyEvent.GO, inputs, role=req.role, detail=detail)
        return Decision(out.accepted, out.code, out.message, sel if out.accepted else None, SafetyEvent.GO)

    def _event(self, event: SafetyEvent, req: Request, inputs: SupervisorInputs) -> Decision:
        out = self.supervisor.request(event, inputs, role=req.role, detail=req.details)
        return Decision(out.accepted, out.code, out.message, None, event)

    def _refuse(self, code: str, message: str, details: dict[str, Any]) -> Decision:
        d = dict(details, state=self.supervisor.state.value)
        self._record("refusal", code, message, d)
        return Decision(False, code, message)
