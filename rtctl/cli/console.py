"""`rtctl console --role operator|safety`: an interactive prompt on the Zenoh bus.

The operator console sends typed commands of the command language
("AA3", "arm", "go", "stop", "show path") on seed/console/command; the
safety console sends "stop" and "reset" on seed/safety/*.  Both show the
supervisor's state changes and the events of the service (refusals, stops,
the outcome of each command) as they happen, above the prompt, and keep a
history (readline; ``~/.rtctl_console_<role>_history``).

Each console holds a liveliness token ``seed/alive/<role>/console-<pid>``:
the service watches the safety console's token, and losing it while the
arm moves is a stop.  Sequence numbers start from the wall clock in
microseconds, so a restarted console never replays an old number.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

SAFETY_WORDS = ("stop", "reset")
HELP_OPERATOR = (
    "commands: a target like AA3 (column, row, depth), arm, disarm, go / confirm, cancel, stop,\n"
    "          up / down / left / right (jog), next / back, show path / hide path;  help, quit"
)
HELP_SAFETY = "commands: stop (or just 's'), reset [reason];  help, quit"


class ConsoleError(ValueError):
    """A line that is not a command this console's role may send (nothing is sent)."""


@dataclass
class Outgoing:
    """One message ready for the bus."""

    key: str
    payload: bytes
    seq: int
    text: str


class CommandComposer:
    """Turns typed lines into bus messages for one role; no I/O.

    Parameters
    ----------
    role : "operator" or "safety"
    keys : rtctl.protocol.bus.Keys
    language : rtctl.protocol.language.CommandLanguage
    sender : str
        this console's name in the messages (and the gateway's replay memory).
    first_seq : int, optional
        default: wall clock in microseconds.
    """

    def __init__(self, role: str, keys, language, sender: str, first_seq: int | None = None):
        if role not in ("operator", "safety"):
            raise ValueError(f"role must be operator or safety, got {role!r}")
        self.role = role
        self.keys = keys
        self.language = language
        self.sender = sender
        self.seq = time.time_ns() // 1000 if first_seq is None else first_seq

    def compose(self, line: str) -> Outgoing:
        """The message for ``line``.

        Raises
        ------
        ConsoleError
            with the language's reason (operator), or when the role may not send it.
        """
        from rtctl.protocol.language import CommandError
        from rtctl.protocol.messages import CommandMessage, SafetyMessage, encode

        text = " ".join(line.strip().split())
        if not text:
            raise ConsoleError("empty line")
        words = text.lower().split()
        if self.role == "safety":
            if words[0] in ("s", "stop") or "stop" in words:
                key, word = self.keys.safety_stop, "stop"
            elif words[0] == "reset":
                key, word = self.keys.safety_reset, "reset"
            else:
                raise ConsoleError(f"{text!r}: the safety console sends only stop and reset")
            reason = " ".join(text.split()[1:])[:200]
            self.seq += 1
            msg = SafetyMessage(seq=self.seq, reason=reason, sender=self.sender)
            return Outgoing(key, encode(msg), self.seq, word)
        if words == ["reset"]:
            raise ConsoleError("reset is the safety officer's command (rtctl console --role safety)")
        try:
            command = self.language.parse(text)
        except CommandError as err:
            raise ConsoleError(str(err)) from None
        self.seq += 1
        msg = CommandMessage(seq=self.seq, text=command.canonical, sender=self.sender)
        return Outgoing(self.keys.console_command, encode(msg), self.seq, command.canonical)


def describe_state(payload: bytes) -> str:
    """One line for a seed/safety/state payload."""
    from rtctl.protocol.messages import MessageError, SafetyStateMessage, decode

    try:
        m = decode(SafetyStateMessage, payload)
    except MessageError as err:
        return f"[state] undecodable state message: {err}"
    return f"[state] {m.state.upper()}" + (f"  ({m.reason})" if m.reason else "")


def describe_event(payload: bytes, sender: str) -> str | None:
    """One line for a seed/events payload; None for events not worth a line (other consoles' admissions)."""
    from rtctl.protocol.messages import EventMessage, MessageError, decode

    try:
        e = decode(EventMessage, payload)
    except MessageError as err:
        return f"[event] undecodable event: {err}"
    mine = e.details.get("sender") == sender
    if e.kind == "info" and e.code == "admitted":
        return None  # the decision follows
    if e.kind in ("refusal", "info") and not mine and e.code != "selection":
        return None
    tag = {"refusal": "REFUSED", "stop": "STOP", "fault": "FAULT", "transition": "ok", "info": "ok"}[e.kind]
    return f"[{tag}] {e.message}" + (f"  <{e.code}>" if e.kind in ("refusal", "fault") else "")


class ScreenWriter:
    """Prints lines from Zenoh threads above the prompt without mangling what is being typed."""

    def __init__(self, prompt: str, stream=None):
        self.prompt = prompt
        self.stream = stream or sys.stdout
        self._lock = threading.Lock()
        self.tty = self.stream.isatty() and sys.stdin.isatty()

    def line(self, text: str) -> None:
        with self._lock:
            if self.tty:
                try:
                    import readline

                    typed = readline.get_line_buffer()
                except ImportError:  # pragma: no cover
                    typed = ""
                self.stream.write(f"\r\x1b[K{text}\n{self.prompt}{typed}")
            else:
                self.stream.write(text + "\n")
            self.stream.flush()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--role", choices=("operator", "safety"), required=True)
    parser.add_argument("--config", help="override file over the shipped config")
    parser.add_argument("--credentials", help="credentials file (default: [bus.access] credentials_file)")
    parser.add_argument("--sender", help="name in messages and liveliness token (default: console-<pid>)")
    parser.add_argument("--connect", action="append", help="endpoint of the service (default: [bus])")
    parser.add_argument("--wait-s", type=float, default=5.0, help="how long to wait for the service at start")


def _history(role: str):
    try:
        import readline
    except ImportError:  # pragma: no cover
        return None
    path = Path(os.path.expanduser(f"~/.rtctl_console_{role}_history"))
    try:
        readline.read_history_file(path)
    except OSError:
        pass
    readline.set_history_length(1000)
    return path


def run(args: argparse.Namespace) -> int:
    from rtctl.cli.session import SETUP_ERRORS, load_node
    from rtctl.protocol.bus import Role
    from rtctl.protocol.language import CommandLanguage
    from rtctl.rt_threads import ZENOH_THREAD_PREFIXES, NamedThreadPromoter
    from safety.liveliness import declare_node_token

    try:
        node = load_node(args.config, args.credentials)
    except SETUP_ERRORS as exc:
        print(exc)
        return 2
    cfg = node.config
    role = Role(args.role)
    keys = node.keys
    sender = args.sender or f"console-{os.getpid()}"
    composer = CommandComposer(args.role, keys, CommandLanguage.from_config(cfg), sender)
    prompt = f"{args.role}> "
    screen = ScreenWriter(prompt)
    session = node.open(role, connect=args.connect)
    try:
        token = declare_node_token(session, keys, role, sender)
        subs = [
            session.declare_subscriber(
                keys.safety_state, lambda s: screen.line(describe_state(s.payload.to_bytes()))
            ),
            session.declare_subscriber(keys.events, lambda s: _event_line(screen, s, sender)),
        ]
        target_key = keys.console_command if role is Role.OPERATOR else keys.safety_stop
        probe = session.declare_publisher(target_key)
        ready = threading.Event()
        listener = probe.declare_matching_listener(lambda st: st.matching and ready.set())
        if probe.matching_status.matching or ready.wait(args.wait_s):
            print(f"connected as {args.role} ({sender}); type 'help'")
        else:
            print(f"no service is listening on {target_key} yet (is `rtctl run` up?); commands will be lost")
        listener.undeclare()
        if role is Role.SAFETY:  # the stop's sender: its Zenoh threads ahead of CPU-bound work here
            NamedThreadPromoter(ZENOH_THREAD_PREFIXES, cfg.bus.realtime_priority, "zenoh").scan()
        _show_current_state(session, keys, screen)
        history = _history(args.role) if sys.stdin.isatty() else None
        try:
            _loop(session, composer, screen, prompt, HELP_OPERATOR if role is Role.OPERATOR else HELP_SAFETY)
        finally:
            if history is not None:
                import readline

                try:
                    readline.write_history_file(history)
                except OSError:
                    pass
        for s in subs:
            s.undeclare()
        token.undeclare()
    finally:
        session.close()
    return 0


def _event_line(screen: ScreenWriter, sample, sender: str) -> None:
    line = describe_event(sample.payload.to_bytes(), sender)
    if line is not None:
        screen.line(line)


def _show_current_state(session, keys, screen: ScreenWriter) -> None:
    """Ask for the current state (answered if the service declares a queryable on it)."""
    try:
        for reply in session.get(keys.safety_state, timeout=1.0):
            if reply.ok is not None:
                screen.line(describe_state(reply.ok.payload.to_bytes()))
    except Exception:  # no queryable: the next change will show
        pass


def _loop(session, composer: CommandComposer, screen: ScreenWriter, prompt: str, help_text: str) -> None:
    interactive = sys.stdin.isatty()
    while True:
        try:
            line = input(prompt) if interactive else sys.stdin.readline()
        except (EOFError, KeyboardInterrupt):
            print()
            return
        if not interactive and line == "":
            return  # end of piped input
        word = line.strip().lower()
        if word in ("quit", "exit"):
            return
        if word in ("help", "?"):
            screen.line(help_text)
            continue
        if not word:
            continue
        try:
            out = composer.compose(line)
        except ConsoleError as err:
            screen.line(f"[not sent] {err}")
            continue
        session.put(out.key, out.payload)
        screen.line(f"[sent] {out.text} (seq {out.seq})")
