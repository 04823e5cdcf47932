"""Bad input against the running service, from outside (own Zenoh sessions, `rtctl run` a process):
the operator's senders never block the safety officer's stop, and every refusal is recorded."""

from __future__ import annotations

import pytest
from service_rig import ServiceRig

pytestmark = pytest.mark.integration
MAX_SENDERS = 8  # small, so that the tables fill in a few messages


@pytest.fixture
def rig(tmp_path):
    r = ServiceRig(tmp_path, safety={"max_senders": MAX_SENDERS})
    yield r
    r.close()


def test_a_full_sender_table_never_refuses_a_stop(rig):
    # an operator session fills its senders' table (the ones beyond are refused, as before)
    n = len(rig.events)
    for i in range(MAX_SENDERS + 4):
        rig.say("FG2", sender=f"op-{i}")
    refused = rig.wait_event(
        lambda e: e.code == "too_many_senders", since=n, what="an operator sender refused"
    )
    assert "operator senders" in refused.message
    # the safety officer's stop goes through: its own table
    n = len(rig.events)
    rig.stop("pedal", sender="safety-desk")
    stop = rig.wait_event(lambda e: e.kind == "stop", since=n, what="the safety officer's stop")
    assert stop.code == "stop_command" and "safety-desk" in stop.message, stop
    assert rig.wait_state("stopped").code == "stop_command"
    # a full safety table too: a stop from a sender it cannot remember still stops (and is recorded)
    for i in range(MAX_SENDERS + 2):
        rig.safety(rig.keys.safety_reset, sender=f"sf-{i}")
    rig.wait_event(lambda e: e.code == "too_many_senders" and "safety senders" in e.message, since=n,
                   what="a safety sender refused")
    assert rig.query_state().state == "idle", rig.describe()  # the first resets were accepted
    n = len(rig.events)
    rig.stop("second pedal", sender="safety-new")
    latched = rig.wait_event(
        lambda e: e.code == "stop", since=n, what="the unremembered sender's stop latched"
    )
    assert latched.details.get("seq_problem") == "too_many_senders", latched
    rig.wait_event(lambda e: e.kind == "stop" and "safety-new" in e.message, since=n, what="its stop record")
    assert rig.query_state().state == "stopped"
    # and an operator's spoken/typed "stop" from a new name is honoured as well
    n = len(rig.events)
    rig.safety(rig.keys.safety_reset, sender="sf-0")  # a remembered safety sender (a new one is refused)
    rig.wait_event(lambda e: e.code == "reset" and e.kind == "transition", since=n, what="the reset")
    n = len(rig.events)
    rig.say("stop", sender="op-new")
    rig.wait_event(lambda e: e.kind == "stop" and "op-new" in e.message, since=n, what="the operator's stop")


@pytest.mark.parametrize("digits", [4301, 5000])
def test_a_payload_with_a_huge_integer_is_refused_and_recorded(rig, digits):
    n = len(rig.events)
    rig.op.put(rig.keys.console_command, b'{"seq": ' + b"7" * digits + b', "text": "AA3"}')
    ev = rig.wait_event(lambda e: e.kind == "refusal", since=n, what="the refusal of the huge integer")
    # beyond the command schema's 2 KB: refused on its size, before any decoding
    assert ev.code in ("payload_too_large", "payload_number_too_long"), ev
    assert rig.alive()
    n = len(rig.events)
    rig.op.put(rig.keys.console_command, b'{"seq": ' + b"7" * 60 + b', "text": "AA3"}')
    ev = rig.wait_event(lambda e: e.kind == "refusal", since=n, what="the refusal of a 60-digit seq")
    assert ev.code == "payload_number_too_long", ev
    for seq in ('"123"', "12.0", "true", '" 7 "'):
        n = len(rig.events)
        rig.op.put(rig.keys.console_command, b'{"seq": ' + seq.encode() + b', "text": "AA3"}')
        ev = rig.wait_event(lambda e: e.kind == "refusal", since=n, what=f"the refusal of seq {seq}")
        assert ev.code == "payload_invalid" and "seq" in ev.message, ev
