"""A Zenoh node played on one host of the lab (run with `ip netns exec HOST python bus_node.py SPEC`).

SPEC is JSON: {"config": FILE, "role": ROLE, "user"/"password": optional login override,
"no_login": bool, "subscribe": KEYEXPR or null, "token": NODE or null, "puts": [[KEY, PAYLOAD], ...],
"wait_key": KEY (a put waits until a subscriber matches it) or null, "enforce": the service's
ACL, "watch_alive": print liveliness tokens, "raw_token": declare this token key, "get": query KEY}.
Prints JSON lines: {"ready": ...}, {"got": KEY, "payload": ...}, {"put": KEY}, {"error": ...}; runs
until its stdin closes (the test's end) or, with puts only, until they are sent.
"""

from __future__ import annotations

import json
import sys
import threading


def main() -> None:
    spec = json.loads(sys.argv[1])
    from rtctl.config import load_config
    from rtctl.protocol.bus import Keys, Role, UserCredential, open_session
    from safety.access import load_credentials, service_access_control
    from safety.liveliness import declare_node_token

    cfg = load_config(spec["config"])
    role = Role(spec["role"])
    creds = load_credentials(cfg.bus.access.credentials_file)
    user = None
    if spec.get("user"):
        user = UserCredential(user=spec["user"], password=spec["password"])
    if spec.get("no_login"):
        cfg.bus.access.enabled = False  # presents no user/password at all
    out_lock = threading.Lock()

    def say(**kw) -> None:
        with out_lock:
            sys.stdout.write(json.dumps(kw) + "\n")
            sys.stdout.flush()

    enforce = bool(spec.get("enforce"))
    acl = service_access_control(cfg.bus, creds) if enforce and cfg.bus.access.enabled else None
    try:
        session = open_session(
            cfg.bus, role, creds, enforce=enforce, user=user, access_control=acl
        )
    except Exception as exc:  # a refused login may fail the open itself
        say(error=f"open: {exc}")
        return
    keys = Keys(cfg.bus.key_prefix)
    objs = []
    if spec.get("subscribe"):
        objs.append(
            session.declare_subscriber(
                spec["subscribe"],
                lambda s: say(got=str(s.key_expr), payload=s.payload.to_bytes().decode("utf-8", "replace")),
            )
        )
    if spec.get("watch_alive"):  # every liveliness token this session sees appear
        objs.append(
            session.liveliness().declare_subscriber(
                keys.alive_all, lambda s: say(alive=str(s.key_expr), kind=str(s.kind)), history=True
            )
        )
    if spec.get("raw_token"):  # any key, as a forger would
        objs.append(session.liveliness().declare_token(spec["raw_token"]))
    if spec.get("token"):
        objs.append(declare_node_token(session, keys, role, spec["token"]))
    matched = True
    if spec.get("wait_key"):
        pub = session.declare_publisher(spec["wait_key"])
        ready = threading.Event()
        listener = pub.declare_matching_listener(lambda st: st.matching and ready.set())
        matched = pub.matching_status.matching or ready.wait(spec.get("wait_s", 10.0))
        listener.undeclare()
    say(
        ready=True,
        matched=bool(matched),
        routers=[str(z) for z in session.info.routers_zid()],
        peers=[str(z) for z in session.info.peers_zid()],
    )
    for key, payload in spec.get("puts", []):
        session.put(key, payload)
        say(put=key)
    if spec.get("get"):
        replies = [r for r in session.get(spec["get"], timeout=10.0) if r.ok is not None]
        say(replies=len(replies), bytes=sum(len(r.ok.payload.to_bytes()) for r in replies))
    if spec.get("stay", True):
        sys.stdin.read()  # until the test closes our stdin
    for o in objs:
        o.undeclare()
    session.close()


if __name__ == "__main__":
    main()
