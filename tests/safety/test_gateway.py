"""The gateway: refusals (audited, nothing changes), stops latched, the dispatcher's state rules."""

from __future__ import annotations

import json
import random

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rtctl.protocol.bus import AccessSettings, Keys, Role
from rtctl.protocol.language import CommandLanguage
from safety.access import roles_by_key
from safety.gateway import CommandDispatcher, CommandIntake, Refusal, Request
from safety.machine import SafetyState
from safety.reactions import CommandStopReaction, StopLatch

KEYS = Keys()
LANG = CommandLanguage()
NOW_S = 50.0


class Gate:
    """Intake + dispatcher + supervisor with a shared record list, like the service wires them."""

    def __init__(self, rig, require_confirmation=True, target_check=None):
        self.rig = rig
        self.latch = StopLatch()
        record = lambda kind, code, message, details: rig.records.append((kind, code, message, details))  # noqa: E731
        rig.supervisor.reactions = (CommandStopReaction(self.latch),)
        self.intake = CommandIntake(
            KEYS,
            LANG,
            self.latch,
            record,
            roles_by_key=roles_by_key(KEYS, AccessSettings()),
            burst=1e9,  # the rate limit has its own test; these sessions run on a frozen clock
            clock=lambda: NOW_S,
        )
        self.dispatcher = CommandDispatcher(
            rig.supervisor,
            LANG,
            require_confirmation=require_confirmation,
            jog_step_mm=1.0,
            max_jog_offset_mm=3.0,
            target_check=target_check,
            record=record,
        )
        self.seq = 0

    def console(self, text, seq=None, sender="console-1"):
        self.seq = self.seq + 1 if seq is None else seq
        return self.intake.admit(
            KEYS.console_command, json.dumps({"seq": self.seq, "text": text, "sender": sender})
        )

    def safety(self, what, seq, sender="safety-console"):
        key = KEYS.safety_stop if what == "stop" else KEYS.safety_reset
        return self.intake.admit(key, json.dumps({"seq": seq, "reason": "test", "sender": sender}))

    def run_cycle(self, inputs):
        self.rig.supervisor.cycle(inputs, NOW_S)
        return self.dispatcher.drain(self.intake.inbox, inputs)


@pytest.fixture
def gate(make_rig):
    return Gate(make_rig())


def _nothing_changed(gate, state=SafetyState.IDLE):
    assert gate.rig.supervisor.state is state
    assert gate.intake.inbox.empty()
    assert not gate.latch
    assert gate.rig.halts == []


MALFORMED = [
    (b"\xff\xfe not utf-8", "payload_not_json"),
    (b"{not json", "payload_not_json"),
    (b"[1, 2]", "payload_not_object"),
    (b'{"seq": "one", "text": "go"}', "payload_invalid"),
    (b'{"seq": -1, "text": "go"}', "payload_invalid"),
    (b'{"seq": 1}', "payload_invalid"),
    (b'{"seq": 1, "text": ""}', "payload_invalid"),
    (b'{"seq": 1, "text": "go", "admin": true}', "payload_invalid"),
    (json.dumps({"seq": 1, "text": "x" * 100_000}).encode(), "payload_too_large"),
    (json.dumps({"seq": 1, "text": "x" * 1000}).encode(), "payload_invalid"),
    (b'{"seq": NaN, "text": "go"}', "payload_invalid"),
]


@pytest.mark.parametrize("payload,code", MALFORMED)
def test_malformed_payload_refused_and_audited(gate, payload, code):
    out = gate.intake.admit(KEYS.console_command, payload)
    assert isinstance(out, Refusal) and out.code == code
    assert gate.rig.records[-1][:2] == ("refusal", code)
    assert gate.rig.records[-1][3]["key"] == KEYS.console_command
    _nothing_changed(gate)


def test_voice_payload_with_nan_confidence_refused(gate):
    payload = '{"seq": 1, "text": "go", "command": "go", "confidence": NaN, "audio_end_time_s": 1.0}'
    out = gate.intake.admit(KEYS.voice_command, payload)
    assert isinstance(out, Refusal) and out.code == "payload_invalid"
    _nothing_changed(gate)


@pytest.mark.parametrize(
    "text,code",
    [
        ("dance", "unknown_command"),
        ("ZZ3", "unknown_column"),
        ("AA99", "depth_out_of_range"),
        ("reset", "wrong_role"),
    ],
)
def test_unknown_command_refused_and_audited(gate, text, code):
    out = gate.console(text)
    assert isinstance(out, Refusal) and out.code == code
    assert gate.rig.records[-1][:2] == ("refusal", code)
    assert gate.rig.records[-1][3]["text"] == text
    _nothing_changed(gate)


def test_wrong_role_on_key_refused(gate):
    out = gate.intake.admit(KEYS.safety_reset, json.dumps({"seq": 1}), role=Role.OPERATOR)
    assert isinstance(out, Refusal) and out.code == "wrong_role"
    assert gate.rig.records[-1][:2] == ("refusal", "wrong_role")
    out = gate.intake.admit(KEYS.console_command, json.dumps({"seq": 1, "text": "arm"}), role=Role.SAFETY)
    assert isinstance(out, Refusal) and out.code == "wrong_role"
    _nothing_changed(gate)


def test_unknown_key_refused(gate):
    out = gate.intake.admit("seed/robot/state", b"{}")
    assert isinstance(out, Refusal) and out.code == "unknown_key"
    _nothing_changed(gate)


def test_duplicate_and_replay_ignored_and_audited(gate, ready):
    assert isinstance(gate.console("arm", seq=10), Request)
    gate.run_cycle(ready())
    assert gate.rig.supervisor.state is SafetyState.ARMED
    gate.run_cycle(ready())
    for seq, code in ((10, "duplicate"), (3, "replay")):
        out = gate.console("disarm", seq=seq)
        assert isinstance(out, Refusal) and out.code == code
        assert gate.rig.records[-1][:2] == ("refusal", code)
    _nothing_changed(gate, SafetyState.ARMED)
    # another sender has its own sequence
    assert isinstance(gate.console("disarm", seq=1, sender="console-2"), Request)


def test_reset_replay_refused(gate, drive_to, ready):
    drive_to(gate.rig, SafetyState.STOPPED)
    assert isinstance(gate.safety("reset", 5), Request)
    gate.run_cycle(ready())
    assert gate.rig.supervisor.state is SafetyState.IDLE
    gate.rig.supervisor.stop(__import__("safety.machine").machine.StopReason("t", "t", "t"))
    out = gate.safety("reset", 5)
    assert isinstance(out, Refusal) and out.code == "duplicate"
    gate.run_cycle(ready())
    assert gate.rig.supervisor.state is SafetyState.STOPPED


@pytest.mark.parametrize("source", ["safety", "console", "voice"])
def test_stop_latched_and_stops_next_cycle(gate, drive_to, ready, source):
    drive_to(gate.rig, SafetyState.MOVING)
    if source == "safety":
        out = gate.safety("stop", 1)
    elif source == "console":
        out = gate.console("stop")
    else:
        out = gate.intake.admit(
            KEYS.voice_command,
            json.dumps(
                {
                    "seq": 1,
                    "text": "no please stop",
                    "command": "AA3",
                    "confidence": 0.3,
                    "audio_end_time_s": 1.0,
                }
            ),
        )
    assert isinstance(out, Request)
    assert gate.latch and gate.intake.inbox.empty()  # latched, not queued
    assert gate.rig.records[-1][:2] == ("command", "stop")
    gate.run_cycle(ready())
    assert gate.rig.supervisor.state is SafetyState.STOPPED
    assert [h.code for h in gate.rig.halts] == ["stop_command"]


def test_replayed_stop_is_still_honoured(gate, drive_to, ready):
    drive_to(gate.rig, SafetyState.ARMED)
    gate.safety("stop", 7)
    gate.run_cycle(ready())
    assert gate.rig.supervisor.state is SafetyState.STOPPED
    out = gate.safety("stop", 7)
    assert isinstance(out, Request) and gate.latch
    assert gate.rig.records[-1][3]["seq_problem"] == "duplicate"


def test_targets_change_only_the_selection(gate, ready):
    for state_cmds in (["AA3"], ["arm", "BC7", "next", "right", "hide path"]):
        for text in state_cmds:
            gate.console(text)
        gate.run_cycle(ready())
    sel = gate.dispatcher.selection
    assert (sel.target, sel.jog_offset_mm, sel.path_visible) == ("BC8", (1.0, 0.0, 0.0), False)
    assert gate.rig.supervisor.state is SafetyState.ARMED
    assert gate.rig.halts == []


def test_motion_starts_only_on_go_in_armed(gate, ready):
    gate.console("AA3")
    gate.console("go")
    decisions = gate.run_cycle(ready())
    assert [d.code for d in decisions] == ["selection", "go_in_idle"]
    gate.console("arm")
    gate.console("go")
    decisions = gate.run_cycle(ready())
    assert decisions[-1].accepted and decisions[-1].start_motion.target == "AA3"
    assert gate.rig.supervisor.state is SafetyState.MOVING


def test_only_stop_while_moving(gate, drive_to, ready):
    drive_to(gate.rig, SafetyState.MOVING)
    for text in ["AA3", "disarm", "go", "arm", "up", "cancel", "show path", "next"]:
        gate.console(text)
    decisions = gate.run_cycle(ready())
    assert {d.code for d in decisions} == {"only_stop_while_moving"}
    assert gate.rig.supervisor.state is SafetyState.MOVING
    assert gate.dispatcher.selection.version == 0


def test_go_refused_when_target_unreachable(make_rig, ready):
    gate = Gate(make_rig(), target_check=lambda sel: "z = 0.01 m is below the workspace floor 0.05 m")
    for text in ("arm", "AA3", "go"):
        gate.console(text)
    d = gate.run_cycle(ready())[-1]
    assert (d.accepted, d.code) == (False, "target_unreachable")
    assert gate.rig.records[-1][3]["target_problem"].startswith("z = 0.01 m")
    assert gate.rig.supervisor.state is SafetyState.ARMED


def test_without_confirmation_a_target_in_armed_moves(make_rig, ready):
    gate = Gate(make_rig(), require_confirmation=False)
    gate.console("AA3")  # in idle: display only
    gate.run_cycle(ready())
    assert gate.rig.supervisor.state is SafetyState.IDLE
    gate.console("arm")
    gate.console("AB2")
    d = gate.run_cycle(ready())[-1]
    assert d.start_motion.target == "AB2" and gate.rig.supervisor.state is SafetyState.MOVING


def test_selection_errors_refused(gate, ready):
    for text in ("next", "AA9", "next", "up", "up", "up", "up"):
        gate.console(text)
    codes = [d.code for d in gate.run_cycle(ready())]
    assert codes == [
        "no_target",
        "selection",
        "no_next_target",
        "selection",
        "selection",
        "selection",
        "jog_limit",
    ]
    assert gate.dispatcher.selection.jog_offset_mm == (0.0, 3.0, 0.0)


def test_operator_reset_never_reaches_supervisor_as_safety(gate, drive_to, ready):
    drive_to(gate.rig, SafetyState.STOPPED)
    req = Request(
        Role.OPERATOR,
        "console",
        "c",
        1,
        "reset",
        None,
        __import__("safety.machine").machine.SafetyEvent.RESET,
        NOW_S,
    )
    d = gate.dispatcher.dispatch(req, ready())
    assert (d.accepted, d.code) == (False, "not_safety_officer")
    assert gate.rig.supervisor.state is SafetyState.STOPPED


def test_flood_is_bounded(make_rig, ready):
    gate = Gate(make_rig())
    gate.intake.max_queued = 5
    outs = [gate.console("AA1") for _ in range(8)]
    assert [type(o).__name__ for o in outs].count("Request") == 5
    assert outs[-1].code == "flooded"
    assert len(gate.dispatcher.drain(gate.intake.inbox, ready(), max_per_cycle=3)) == 3


# ------------------------------------------------------------------ property-based
json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=300),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=10), children, max_size=5)
    ),
    max_leaves=12,
)


def _fuzz_payload(kind, data):
    if kind == "bytes":
        return data.draw(st.binary(max_size=400))
    if kind == "json":
        return json.dumps(data.draw(json_values), allow_nan=True)
    fields = {
        "seq": data.draw(st.integers(-5, 2**70) | st.floats() | st.text(max_size=5)),
        "text": data.draw(st.text(max_size=250) | st.integers()),
        "command": data.draw(st.text(max_size=70)),
        "confidence": data.draw(st.floats(allow_nan=True)),
        "audio_end_time_s": data.draw(st.floats(allow_nan=True, allow_infinity=True)),
        "reason": data.draw(st.text(max_size=250)),
        "sender": data.draw(st.text(max_size=80)),
    }
    keep = data.draw(st.sets(st.sampled_from(sorted(fields))))
    return json.dumps({k: fields[k] for k in keep}, allow_nan=True)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzzed_payloads_never_crash_and_never_move(make_rig, drive_to, ready, data):
    gate = Gate(make_rig())
    start = data.draw(st.sampled_from([SafetyState.IDLE, SafetyState.ARMED]))
    drive_to(gate.rig, start)
    key = data.draw(
        st.sampled_from(
            [KEYS.voice_command, KEYS.console_command, KEYS.safety_reset, KEYS.safety_stop, "seed/other"]
        )
    )
    payload = _fuzz_payload(data.draw(st.sampled_from(["bytes", "json", "fields"])), data)
    n_records = len(gate.rig.records)
    out = gate.intake.admit(key, payload)
    assert len(gate.rig.records) == n_records + 1  # every message leaves exactly one record at intake
    if isinstance(out, Refusal):
        assert gate.rig.records[-1][:2] == ("refusal", out.code)
        _nothing_changed(gate, start)
    for d in gate.run_cycle(ready()):
        assert d.start_motion is None or (start is SafetyState.ARMED and out.command.canonical == "go")


OPERATOR_TEXTS = [
    "arm",
    "disarm",
    "go",
    "confirm",
    "cancel",
    "up",
    "down",
    "left",
    "right",
    "next",
    "back",
    "show path",
    "hide path",
    "AA3",
    "BC7",
    "MM9",
    "ZZ1",
    "stop",
    "reset",
    "banana",
]


@pytest.mark.parametrize("require_confirmation", [True, False])
def test_random_sessions_move_only_on_armed_go(make_rig, ready, require_confirmation):
    starts = [_random_session(make_rig, ready, seed, require_confirmation) for seed in range(12)]
    assert sum(starts) >= 12, f"the sessions barely moved ({starts}): the property was not exercised"


def _random_session(make_rig, ready, seed, require_confirmation):
    """Seeded random command sessions from every role: the arm starts moving only from armed on go
    (or, without confirmation, on a goal change in armed), and every stop halts it."""
    rng = random.Random(seed)
    gate = Gate(make_rig(), require_confirmation=require_confirmation)
    inputs = ready()
    moving_starts, safety_seq = 0, 10
    for _ in range(300):
        r = rng.random()
        if r < 0.08:
            safety_seq += rng.choice([1, 1, 1, 0, -3])
            gate.safety(rng.choice(["stop", "reset", "reset"]), safety_seq)
        elif r < 0.12:
            gate.intake.admit(KEYS.safety_reset, json.dumps({"seq": rng.randrange(100)}), role=Role.OPERATOR)
        else:
            text = rng.choice(OPERATOR_TEXTS + ["arm", "AA3", "go", "go"])
            if rng.random() < 0.15:  # a duplicate or replay of an earlier seq
                out = gate.intake.admit(
                    KEYS.console_command,
                    json.dumps({"seq": gate.seq - rng.randrange(0, 3), "text": text, "sender": "console-1"}),
                )
                assert isinstance(out, Refusal) or out.command.canonical == "stop"
            else:
                gate.console(text)
        inputs.motion_finished = rng.random() < 0.5
        inputs.arm_connected = rng.random() < 0.97
        before = gate.rig.supervisor.state
        halts_before = len(gate.rig.halts)
        stop = gate.rig.supervisor.cycle(inputs, NOW_S)
        if stop is not None:
            assert (
                gate.rig.supervisor.state is SafetyState.STOPPED and len(gate.rig.halts) == halts_before + 1
            )
            continue
        for req_state, d in zip(
            [before], gate.dispatcher.drain(gate.intake.inbox, inputs, max_per_cycle=1), strict=False
        ):
            if d.start_motion is not None:
                moving_starts += 1
                assert req_state is SafetyState.ARMED
                assert gate.rig.supervisor.state is SafetyState.MOVING
            elif gate.rig.supervisor.state is SafetyState.MOVING:
                assert req_state is SafetyState.MOVING  # nothing else ever enters moving
        if rng.random() < 0.3 and gate.rig.supervisor.state is SafetyState.MOVING:
            gate.rig.supervisor.request(__import__("safety.machine").machine.SafetyEvent.ARRIVED, inputs)
    transitions = [r for r in gate.rig.records if r[0] == "transition" and r[3]["to"] == "moving"]
    assert len(transitions) == moving_starts
    return moving_starts
    assert all(t[3]["from"] == "armed" and t[3]["event"] == "go" for t in transitions)


def test_rate_limit_drops_a_flood_but_never_a_stop(make_rig, drive_to):
    now = [0.0]
    records = []
    latch = StopLatch()
    intake = CommandIntake(
        KEYS,
        LANG,
        latch,
        lambda *r: records.append(r),
        max_rate_per_key_hz=10.0,
        burst=5,
        clock=lambda: now[0],
    )
    msg = lambda seq, text: json.dumps({"seq": seq, "text": text})  # noqa: E731
    outs = [intake.admit(KEYS.console_command, msg(k, "AA3")) for k in range(1, 9)]
    assert [isinstance(o, Request) for o in outs] == [True] * 5 + [False] * 3
    assert {o.code for o in outs[5:]} == {"rate_limited"}
    assert isinstance(intake.admit(KEYS.console_command, msg(9, "stop")), Request) and latch  # never dropped
    assert intake.rate_limited == 3
    assert not [r for r in records if r[1] == "rate_limited"]  # aggregated, not one record per drop
    now[0] = 1.0  # refilled: 10 tokens per second, and the drops of the last second are reported once
    assert isinstance(intake.admit(KEYS.console_command, msg(10, "AB3")), Request)
    limited = [r for r in records if r[1] == "rate_limited"]
    assert len(limited) == 1 and limited[0][3]["dropped"] == 3
    for k in range(11, 30):  # 19 at the same instant: the 4 tokens left pass, 15 are dropped
        intake.admit(KEYS.console_command, msg(k, "AC1"))
    now[0] = 2.5
    intake.admit(KEYS.console_command, msg(30, "AC2"))
    limited = [r for r in records if r[1] == "rate_limited"]
    assert [r[3]["dropped"] for r in limited] == [3, 15]
    assert sum(r[3]["dropped"] for r in limited) == intake.rate_limited
    # other keys have their own bucket
    assert isinstance(intake.admit(KEYS.safety_reset, json.dumps({"seq": 1})), Request)
