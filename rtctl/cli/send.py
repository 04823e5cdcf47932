"""`rtctl send ROLE COMMAND`: send one command on the bus as a role and report its outcome.

``rtctl send operator AA3``, ``rtctl send operator go``, ``rtctl send safety
stop --reason "pedal"``, ``rtctl send safety reset``.  Waits until the
service's subscriber is visible, sends, then waits for the service's event
about this command (on seed/events, matched by sender and seq).

Exit codes: 0 accepted, 1 refused, 2 bad command or config, 3 no service on
the bus, 4 sent but no outcome seen within ``--wait-s``.
"""

from __future__ import annotations

import argparse
import queue
import threading


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("role", choices=("operator", "safety"))
    parser.add_argument("command", nargs="+", help='e.g. AA3, "show path", stop, reset')
    parser.add_argument("--reason", default="", help="reason sent with a safety stop or reset")
    parser.add_argument("--config", help="override file over the shipped config")
    parser.add_argument("--credentials", help="credentials file (default: [bus.access] credentials_file)")
    parser.add_argument("--sender", help="sender name (default: send-<role>)")
    parser.add_argument("--connect", action="append", help="endpoint of the service (default: [bus])")
    parser.add_argument(
        "--wait-s", type=float, default=5.0, help="wait this long for the service and the outcome"
    )
    parser.add_argument("--no-wait", action="store_true", help="do not wait for the outcome")


def outcome_of(event, sender: str, seq: int) -> tuple[bool, str] | None:
    """(accepted, line) if ``event`` (EventMessage) decides this sender's command ``seq``, else None."""
    d = event.details
    if (
        d.get("sender") != sender
        or d.get("seq") != seq
        or (event.kind == "info" and event.code == "admitted")
    ):
        return None
    return (
        event.kind != "refusal",
        f"{'accepted' if event.kind != 'refusal' else 'REFUSED'}: {event.message}"
        + (f" <{event.code}>" if event.kind == "refusal" else ""),
    )


def run(args: argparse.Namespace) -> int:
    from rtctl.cli.console import CommandComposer, ConsoleError
    from rtctl.cli.session import SETUP_ERRORS, load_node
    from rtctl.protocol.bus import Role
    from rtctl.protocol.language import CommandLanguage
    from rtctl.protocol.messages import EventMessage, MessageError, decode

    try:
        node = load_node(args.config, args.credentials)
    except SETUP_ERRORS as exc:
        print(exc)
        return 2
    cfg = node.config
    keys = node.keys
    sender = args.sender or f"send-{args.role}"
    composer = CommandComposer(args.role, keys, CommandLanguage.from_config(cfg), sender)
    line = " ".join(args.command)
    if args.role == "safety" and args.reason:
        line = f"{line} {args.reason}"
    try:
        out = composer.compose(line)
    except ConsoleError as err:
        print(f"not sent: {err}")
        return 2
    session = node.open(Role(args.role), connect=args.connect)
    try:
        outcomes: queue.Queue = queue.Queue()

        def on_event(sample) -> None:
            try:
                ev = decode(EventMessage, sample.payload.to_bytes())
            except MessageError:
                return
            decided = outcome_of(ev, sender, out.seq)
            if decided is not None:
                outcomes.put(decided)

        sub = session.declare_subscriber(keys.events, on_event)
        pub = session.declare_publisher(out.key)
        ready = threading.Event()
        listener = pub.declare_matching_listener(lambda st: st.matching and ready.set())
        if not (pub.matching_status.matching or ready.wait(args.wait_s)):
            print(f"no service is listening on {out.key} (is `rtctl run` up, are the credentials right?)")
            return 3
        listener.undeclare()
        pub.put(out.payload)
        print(f"sent {out.text!r} as {args.role} ({sender}, seq {out.seq}) on {out.key}")
        if args.no_wait:
            return 0
        try:
            accepted, text = outcomes.get(timeout=args.wait_s)
        except queue.Empty:
            print(f"no outcome seen on {keys.events} within {args.wait_s} s")
            return 4
        print(text)
        sub.undeclare()
        return 0 if accepted else 1
    finally:
        session.close()
