"""Several machines: the hosts in network namespaces on one virtual switch, every node through `rtctl router`.

README "Several machines"; the per-host configs are config/examples/several-machines/.  Needs root
(network namespaces): skipped with the reason otherwise.
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import pytest
from sim_tolerances import SIM_TEST_OVERRIDE  # tests/ is on sys.path (rootdir conftest)
from waiting import wait_until

from rtctl.config_file import write_toml
from rtctl.netns_lab import NetnsLab, unavailable_reason
from safety.access import generate_credentials, load_credentials

REPO = Path(__file__).resolve().parents[2]


EXAMPLES = REPO / "config" / "examples" / "several-machines"
NODE = Path(__file__).with_name("bus_node.py")
TIMEOUT_S = 60.0  # process start-ups (imports, a Zenoh session) on the loaded 2-core machine
_REASON = unavailable_reason()
pytestmark = [pytest.mark.integration, pytest.mark.skipif(_REASON is not None, reason=str(_REASON))]
ENV = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")


def _merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in extra.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def host_config(tmp: Path, example: str, extra: dict) -> Path:
    """The committed example of a host, with the test's additions (credentials, audit path ...)."""
    with open(EXAMPLES / f"{example}.toml", "rb") as fh:
        data = _merge(tomllib.load(fh), extra)
    nested: dict = {}
    for k, v in data.items():  # write_toml takes dotted section names
        if isinstance(v, dict):
            stack = [(k, v)]
            while stack:
                name, table = stack.pop()
                nested[name] = {kk: vv for kk, vv in table.items() if not isinstance(vv, dict)}
                stack += [(f"{name}.{kk}", vv) for kk, vv in table.items() if isinstance(vv, dict)]
    return write_toml(tmp / f"{example}.toml", nested)


class Proc:
    """A process on a host of the lab; its output lines are collected by a thread."""

    def __init__(self, argv: list[str], name: str, stdin: bool = False):
        self.name = name
        self.lines: list[str] = []
        self._q: queue.Queue = queue.Queue()
        self.p = subprocess.Popen(
            argv,
            cwd=REPO,
            env=ENV,
            text=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
        )
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.p.stdout:
            self.lines.append(line)
            self._q.put(line)
        self._q.put(None)

    def wait_for(self, predicate, timeout_s: float = TIMEOUT_S) -> str:
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                line = self._q.get(timeout=left)
            except queue.Empty:
                break
            if line is None:
                break
            if predicate(line):
                return line
        raise AssertionError(f"{self.name}: expected line not seen; output:\n{''.join(self.lines)[-3000:]}")

    def json_lines(self) -> list[dict]:
        out = []
        for ln in self.lines:
            try:
                out.append(json.loads(ln))
            except json.JSONDecodeError:
                pass
        return out

    def send(self, line: str) -> None:
        self.p.stdin.write(line + "\n")
        self.p.stdin.flush()

    def terminate(self) -> None:
        if self.p.poll() is None:
            if self.p.stdin:
                try:
                    self.p.stdin.close()
                except OSError:
                    pass
            self.p.terminate()

    def stop(self, timeout_s: float = 10.0) -> None:
        self.terminate()
        try:
            self.p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.lines.append(f"[{self.name}: no exit {timeout_s} s after SIGTERM: killed]\n")
            self.p.kill()
            self.p.wait(10)


@pytest.fixture
def lab():
    procs: list[Proc] = []
    with NetnsLab() as lab:
        lab.procs = procs
        try:
            yield lab
        finally:
            for p in procs:  # all at once: their shutdowns overlap
                p.terminate()
            for p in reversed(procs):
                p.stop(5.0)
    assert lab.leftovers() == []


def start(lab, host: str, argv: list[str], name: str, stdin: bool = False) -> Proc:
    proc = Proc(lab.hosts[host].argv(*argv), name, stdin=stdin)
    lab.procs.append(proc)
    return proc


def rtctl(*args: str) -> list[str]:
    return [sys.executable, "-m", "rtctl.cli", *args]


def node(lab, host: str, name: str, **spec) -> Proc:
    return start(lab, host, [sys.executable, str(NODE), json.dumps(spec)], name, stdin=True)


def run_on(lab, host: str, argv: list[str], timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        lab.hosts[host].argv(*argv), cwd=REPO, env=ENV, capture_output=True, text=True, timeout=timeout_s
    )


def _router(lab, tmp: Path, creds: Path, **extra) -> Proc:
    cfg = host_config(tmp, "router", _merge({"bus": {"access": {"credentials_file": str(creds)}}}, extra))
    r = start(lab, "router", rtctl("-vv", "router", "--config", str(cfg)), "router")
    r.wait_for(lambda ln: "rtctl router: up" in ln)
    return r


def _cfg(tmp: Path, example: str, creds: Path, **extra) -> Path:
    return host_config(tmp, example, _merge({"bus": {"access": {"credentials_file": str(creds)}}}, extra))


def _ready(proc: Proc) -> dict:
    return json.loads(proc.wait_for(lambda ln: '"ready"' in ln or '"error"' in ln))


def _got(proc: Proc) -> list[tuple[str, str]]:
    return [(d["got"], d["payload"]) for d in proc.json_lines() if "got" in d]


# ------------------------------------------------------------------ roles through the router
def test_roles_hold_through_the_router(lab, tmp_path):
    """Operator puts on safety keys, forged state and tokens, wrong and missing logins: none arrives."""
    creds_path = generate_credentials(tmp_path / "credentials.toml")
    creds = load_credentials(creds_path)
    _router(lab, tmp_path, creds_path)
    arm = _cfg(tmp_path, "arm-pc", creds_path)
    op_cfg = _cfg(tmp_path, "operator-console", creds_path)
    sf_cfg = _cfg(tmp_path, "safety-console", creds_path)
    service = node(
        lab,
        "arm",
        "service",
        config=str(arm),
        role="service",
        enforce=True,
        subscribe="seed/**",
        watch_alive=True,
    )
    assert _ready(service)["routers"] == ["5eed0a11c0de0001"]
    # intruders on the microphone PC's and the headset's host: a wrong password, and no login at all
    wrong = node(
        lab,
        "mic",
        "wrong-password",
        config=str(op_cfg),
        role="operator",
        user="operator",
        password="not-the-password-at-all",
        subscribe="seed/**",
        puts=[["seed/console/command", '{"seq": 1, "text": "arm"}'], ["seed/safety/reset", "{}"]],
    )
    anonymous = node(
        lab,
        "headset",
        "no-login",
        config=str(op_cfg),
        role="operator",
        no_login=True,
        subscribe="seed/**",
        puts=[["seed/console/command", '{"seq": 2, "text": "go"}']],
    )
    # nothing on the lab's switch reaches the service directly: it listens on nothing
    direct = run_on(
        lab,
        "mic",
        [sys.executable, "-c", "import socket; socket.create_connection(('169.254.77.10', 7447), 3)"],
    )
    assert "ConnectionRefusedError" in direct.stderr
    for intruder in (wrong, anonymous):
        d = _ready(intruder)
        assert d.get("routers", []) == [] or "error" in d, f"{intruder.name} got a link: {d}"
    operator = node(
        lab,
        "operator",
        "operator",
        config=str(op_cfg),
        role="operator",
        wait_key="seed/console/command",
        raw_token="seed/alive/safety/fake-console",
        puts=[
            ["seed/safety/stop", "op-stop"],
            ["seed/safety/reset", "op-reset"],
            ["seed/robot/state", "op-forged-state"],
            ["seed/events", "op-forged-event"],
            ["seed/console/command", "op-sentinel"],
        ],
    )
    assert _ready(operator)["matched"]
    service.wait_for(lambda ln: "op-sentinel" in ln)
    safety = node(
        lab,
        "safety",
        "safety",
        config=str(sf_cfg),
        role="safety",
        wait_key="seed/safety/stop",
        token="officer",
        subscribe="seed/console/**",
        puts=[["seed/safety/stop", "officer-stop"]],
    )
    assert _ready(safety)["matched"]
    service.wait_for(lambda ln: "officer-stop" in ln)
    # a legitimate reader elsewhere sees the operator's commands; the intruders, subscribed first, nothing
    operator2 = node(
        lab,
        "operator",
        "operator-2",
        config=str(op_cfg),
        role="operator",
        wait_key="seed/console/command",
        puts=[["seed/console/command", "op-sentinel-2"]],
    )
    assert _ready(operator2)["matched"]
    service.wait_for(lambda ln: "op-sentinel-2" in ln)
    safety.wait_for(lambda ln: "op-sentinel-2" in ln)
    got = _got(service)
    assert [p for _, p in got] == ["op-sentinel", "officer-stop", "op-sentinel-2"], got
    alive = [d["alive"] for d in service.json_lines() if "alive" in d]
    assert "seed/alive/safety/officer" in alive and "seed/alive/safety/fake-console" not in alive, alive
    assert _got(wrong) == [] and _got(anonymous) == []
    secrets = creds.secrets()
    for p in lab.procs:
        text = "".join(p.lines)
        assert not any(s in text for s in secrets), f"a password in the output of {p.name}"


NO_ACL_ROUTER = r"""
import sys, tempfile, threading
import zenoh
from rtctl.protocol.bus import zenoh_config
from rtctl.config import load_config
from safety.access import load_credentials
cfg = load_config(sys.argv[1])
creds = load_credentials(cfg.bus.access.credentials_file)
with tempfile.TemporaryDirectory() as tmp:
    open(tmp + "/users.txt", "w").write(creds.dictionary())
    auth = {"dictionary_file": tmp + "/users.txt"}
    extra = {"mode": "router", "id": cfg.bus.router.zid, "transport/auth/usrpwd": auth}
    s = zenoh.open(zenoh_config(cfg.bus, listen=["tcp/0.0.0.0:7447"], connect=[], extra_json5=extra))
print("up", flush=True)
threading.Event().wait()
"""


def test_service_trusts_only_the_router_link(lab, tmp_path):
    """A router without an ACL cannot forge the service's keys; a router of another id delivers nothing."""
    creds_path = generate_credentials(tmp_path / "credentials.toml")
    arm = _cfg(tmp_path, "arm-pc", creds_path)
    op_cfg = _cfg(tmp_path, "operator-console", creds_path)
    # a misconfigured router: it checks passwords (the service logs in) but applies no ACL; the right id
    router = start(lab, "router", [sys.executable, "-c", NO_ACL_ROUTER, str(arm)], "router without ACL")
    router.wait_for(lambda ln: "up" in ln)
    service = node(lab, "arm", "service", config=str(arm), role="service", enforce=True, subscribe="seed/**")
    assert _ready(service)["routers"] == ["5eed0a11c0de0001"]
    forger = node(
        lab,
        "operator",
        "forger",
        config=str(op_cfg),
        role="operator",
        wait_key="seed/console/command",
        puts=[
            ["seed/robot/state", "forged"],
            ["seed/safety/state", "forged"],
            ["seed/events", "forged"],
            ["seed/plan/active", "forged"],
            ["seed/ar/scene", "forged"],
            ["seed/console/command", "sentinel"],
        ],
    )
    assert _ready(forger)["matched"], forger.lines
    service.wait_for(lambda ln: "sentinel" in ln)
    assert [p for _, p in _got(service)] == ["sentinel"]
    for p in (forger, service, router):
        p.stop()
    # a router under another Zenoh id at the same address: the service's link to it carries nothing
    _router(lab, tmp_path, creds_path, bus={"router": {"zid": "bad0bad0bad0bad0"}})
    service = node(
        lab, "arm", "service-2", config=str(arm), role="service", enforce=True, subscribe="seed/**"
    )
    assert _ready(service)["routers"] == ["bad0bad0bad0bad0"]
    operator = node(
        lab,
        "operator",
        "operator",
        config=str(op_cfg),
        role="operator",
        wait_key="seed/console/command",
        wait_s=3.0,
        puts=[["seed/console/command", "to-the-wrong-router"]],
    )
    assert _ready(operator)["matched"] is False  # the service's subscriber never shows through that router
    time.sleep(0.5)  # nothing to wait for: a delivery would come within this; the check is that none came
    assert _got(service) == []


# ------------------------------------------------------------------ the whole procedure
class ArmProbe:
    """The arm PC's simulator (started inside its namespace) and its dashboard, from the test."""

    CODE = r"""
import json, sys
from rtctl.sim.process import SimulatorProcess
with SimulatorProcess(host="127.0.0.2", config=sys.argv[1]) as sim:
    print(json.dumps({"ready": sim.host}), flush=True)
    for line in sys.stdin:
        try:
            print(json.dumps({"answer": sim.command(line.strip())}), flush=True)
        except Exception as exc:
            print(json.dumps({"answer": None, "error": str(exc)}), flush=True)
"""

    def __init__(self, lab, sim_cfg: Path):
        self.proc = start(
            lab, "arm", [sys.executable, "-c", self.CODE, str(sim_cfg)], "simulator", stdin=True
        )
        self.proc.wait_for(lambda ln: '"ready"' in ln, 60.0)
        self._lock = threading.Lock()

    def ask(self, line: str):
        with self._lock:
            n = len(self.proc.lines)
            self.proc.send(line)
            ans = self.proc.wait_for(lambda ln: '"answer"' in ln)
            del n
            return json.loads(ans)["answer"]

    def speed(self) -> float:
        return json.loads(self.ask("sim state").removeprefix("ok "))["tcp_speed_m_s"]

    def stop_times(self) -> list[float]:
        return json.loads(self.ask("sim stop-times"))

    def wait(self, predicate, what: str, timeout_s: float = 20.0) -> None:
        """Until ``predicate()`` holds: the arm is read over its dashboard in another namespace."""
        wait_until(predicate, timeout_s, what)


@pytest.mark.timeout(600)  # a speech node, the AR scene and the service start on the loaded 2-core machine
def test_procedure_across_hosts_and_a_cut_safety_link(lab, tmp_path):
    """Select by voice, arm, go, stop, reset across the router; the safety console cut off while moving."""
    creds_path = generate_credentials(tmp_path / "credentials.toml")
    creds = load_credentials(creds_path)
    audit = tmp_path / "audit.jsonl"
    _router(lab, tmp_path, creds_path)
    sim_cfg = write_toml(tmp_path / "sim.toml", {"simulator": SIM_TEST_OVERRIDE["simulator"]})
    arm_cfg = _cfg(
        tmp_path,
        "arm-pc",
        creds_path,
        # arm-state age 0.5 s (the simulator tests' 0.3 s, widened): this test runs six hosts' processes on
        # the loaded 2-core machine, and a stale-stream stop there was once followed by the RTDE script
        # stopping for good (script_not_running after every reset), which ends the procedure
        loop={**SIM_TEST_OVERRIDE["loop"], "max_state_age_s": 0.5},
        # the controller's RTDE watchdog at 1 Hz: on this loaded 2-core machine the service's start-up once
        # stalled past 3 Hz's 333 ms and the script stopped before the first cycle (a stop no reset clears)
        arm={**SIM_TEST_OVERRIDE["arm"], "watchdog_min_frequency_hz": 1.0},
        safety={"audit_path": str(audit)},
    )
    mic_cfg = _cfg(tmp_path, "microphone-pc", creds_path)
    sf_cfg = _cfg(tmp_path, "safety-console", creds_path)
    op_cfg = _cfg(tmp_path, "operator-console", creds_path)
    hs_cfg = _cfg(tmp_path, "headset", creds_path)
    lease_s = 2.0  # [bus] lease_s, the default the examples keep
    reg = subprocess.run(
        rtctl(
            "register",
            "--from-files",
            "config/plans/markers_plan.csv",
            "config/plans/markers_robot_demo.csv",
            "--json",
        ),
        cwd=REPO,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert reg.returncode == 0, reg.stderr
    (tmp_path / "reg.json").write_text(reg.stdout)
    arm = ArmProbe(lab, sim_cfg)
    service = start(
        lab,
        "arm",
        rtctl(
            "-vv",
            "run",
            "--config",
            str(arm_cfg),
            "--plan",
            "config/plans/demo_plan.toml",
            "--registration",
            str(tmp_path / "reg.json"),
        ),
        "service",
    )
    service.wait_for(lambda ln: "service up" in ln, 60.0)
    console = start(
        lab,
        "safety",
        rtctl("-vv", "console", "--role", "safety", "--config", str(sf_cfg), "--sender", "officer"),
        "safety console",
        stdin=True,
    )
    console.wait_for(lambda ln: "connected as safety" in ln)
    # everything on the bus, seen from the operator's host (events included)
    watcher = node(lab, "operator", "watcher", config=str(op_cfg), role="operator", subscribe="seed/**")
    _ready(watcher)
    headset = start(lab, "headset", rtctl("-vv", "ar", "--config", str(hs_cfg), "--port", "18765"), "headset")
    headset.wait_for(lambda ln: "AR scene on" in ln, 120.0)

    def send(host: str, cfg: Path, role: str, *words: str) -> subprocess.CompletedProcess:
        r = run_on(lab, host, rtctl("send", role, *words, "--config", str(cfg)))
        lab.procs.append(_Done(f"send {role} {' '.join(words)}", r.stdout + r.stderr))
        return r

    # the AR scene, served by the headset's login, answers a query from the operator's host
    scene = node(lab, "operator", "scene query", config=str(op_cfg), role="operator", get="seed/ar/scene")
    reply = json.loads(scene.wait_for(lambda ln: '"replies"' in ln, 30.0))
    assert reply["replies"] == 1 and reply["bytes"] > 1000, reply
    # the operator's voice on the microphone PC selects the target; a selection is refused in stopped, so
    # a stop the service raised by itself (a stalled arm stream on the loaded machine) is reset first
    for _ in range(3):
        send("safety", sf_cfg, "safety", "reset")  # refused (non-zero) when not stopped: either is fine
        refused_before = _refusals(audit, "display_in_stopped")
        admitted_before = _admitted(audit, "FG2")
        listen = run_on(
            lab,
            "mic",
            rtctl("listen", "--wav", "tests/speech/fixtures/fg2_10db.wav", "--config", str(mic_cfg)),
            timeout_s=300,
        )
        lab.procs.append(_Done("listen", listen.stdout + listen.stderr))
        assert listen.returncode == 0 and ": FG2 (" in listen.stdout, listen.stdout + listen.stderr
        wait_until(
            lambda before=admitted_before: _admitted(audit, "FG2") != before,
            TIMEOUT_S,
            "the voice command at the gateway",
            detail=lambda: _stops(audit),
        )
        if _refusals(audit, "display_in_stopped") == refused_before:
            break
    else:
        raise AssertionError("the voice selection was refused three times" + _stops(audit))

    def arm_and_go() -> None:
        """arm, go until moving; a stop the service raised by itself on the loaded machine (a stalled arm
        stream: its audit record says which) is reset by the safety officer and the pair tried again"""
        deadline = time.monotonic() + 60
        while True:
            assert time.monotonic() < deadline, "never moving" + _stops(audit)
            r = send("operator", op_cfg, "operator", "arm")
            if r.returncode == 0:
                r = send("operator", op_cfg, "operator", "go")
                if r.returncode == 0:
                    break
            if "reset first" in r.stdout:
                assert send("safety", sf_cfg, "safety", "reset").returncode == 0
            # else: the service has not seen the safety console's token yet; try again
        arm.wait(lambda: arm.speed() > 0, "the arm never moved" + _stops(audit))

    arm_and_go()
    console.send("stop from the console")
    arm.wait(lambda: arm.speed() == 0, "the arm did not stop", 5.0)
    # only the safety officer resets: an operator's reset is dropped by the router, the arm stays stopped
    forged = node(
        lab,
        "operator",
        "operator reset",
        config=str(op_cfg),
        role="operator",
        wait_key="seed/console/command",
        puts=[["seed/safety/reset", json.dumps({"seq": 1, "reason": "operator tries", "sender": "op"})]],
    )
    _ready(forged)
    forged.wait_for(lambda ln: '"put"' in ln)
    assert send("operator", op_cfg, "operator", "arm").returncode != 0  # still stopped
    assert send("safety", sf_cfg, "safety", "reset").returncode == 0
    # replays from outside: the watcher (an operator login) captured the accepted arm and go; put again
    # as they were, they are refused (the latest seq a duplicate, the older one a replay); the arm stays still
    captured = [d["payload"] for d in watcher.json_lines() if d.get("got") == "seed/console/command"]
    replayed = [p for p in captured if json.loads(p).get("text") in ("arm", "go")][-2:]
    assert len(replayed) == 2, captured
    refusals_before = _refusals(audit, "duplicate") + _refusals(audit, "replay")
    replayer = node(
        lab,
        "operator",
        "replayer",
        config=str(op_cfg),
        role="operator",
        wait_key="seed/console/command",
        puts=[["seed/console/command", p] for p in replayed],
    )
    _ready(replayer)
    wait_until(
        lambda: _refusals(audit, "duplicate") + _refusals(audit, "replay") >= refusals_before + 2,
        TIMEOUT_S,
        "the replays refused",
        detail=lambda: _stops(audit),
    )
    assert arm.speed() == 0
    # moving again, then the safety console's cable is pulled; measured only when the first stop after the cut
    # is the console's loss (a stop the loaded machine raised first is reset, the cable put back, tried again)
    cut_to_stop_s = None
    for _ in range(3):
        arm_and_go()
        n_stops = len(arm.stop_times())
        t_cut, t_cut_wall = time.monotonic(), time.time()
        lab.cut("safety")
        arm.wait(lambda n=n_stops: len(arm.stop_times()) > n, "no stop after the link was cut", 3 * lease_s)
        first_stop_s = arm.stop_times()[n_stops] - t_cut
        arm.wait(lambda: arm.speed() == 0, "the arm did not come to rest after the cut", 5.0)
        after = wait_until(
            lambda t=t_cut_wall: _stop_codes_after(audit, t),
            TIMEOUT_S,
            "a stop in the audit log after the cut",
            detail=lambda: _stops(audit),
        )
        lab.restore("safety")
        if after[0] == "safety_console_lost":
            cut_to_stop_s = first_stop_s
            break
    assert cut_to_stop_s is not None, "the cut never was the first stop" + _stops(audit)
    shown = f"{cut_to_stop_s * 1000:.0f} ms (lease {lease_s} s)"
    print(f"\nsafety link cut -> servoStop at the controller: {shown}")
    # the lease bounds the detection (keep-alives come every lease/4: 0.75-1.0 lease after the cut), never
    # earlier; the upper bound here is that the lease decides, with half a lease for Zenoh's lease timer
    # and the router's undeclaration on a loaded 2-core machine (2.35 s seen once at load ~10): the figure
    # itself comes from `rtctl bench deploy`, not from this test
    assert 0.5 * lease_s <= cut_to_stop_s <= 1.5 * lease_s
    service.stop()
    assert service.p.returncode == 0, "".join(service.lines)[-3000:]
    records = [json.loads(ln) for ln in audit.read_text().splitlines()]
    stops = [r["code"] for r in records if r["kind"] == "stop"]
    assert "safety_console_lost" in stops, stops
    verify = subprocess.run(
        rtctl("audit", "verify", str(audit)), cwd=REPO, env=ENV, capture_output=True, text=True, timeout=60
    )
    assert verify.returncode == 0, verify.stdout + verify.stderr
    # no password in any host's output (router and service at -vv), the audit log or the bus traffic
    watcher.stop()
    assert any(d.get("got") == "seed/events" for d in watcher.json_lines())
    secrets = creds.secrets()
    for p in lab.procs:
        text = "".join(p.lines)
        assert not any(s in text for s in secrets), f"a password in the output of {p.name}"
    assert not any(s in audit.read_text() for s in secrets)


def _admitted(audit: Path, text: str) -> int:
    if not audit.exists():
        return 0
    lines = audit.read_text().splitlines()
    return sum(1 for ln in lines if '"code":"admitted"' in ln and f'"text":"{text}"' in ln)


def _stop_codes_after(audit: Path, wall_s: float) -> list[str]:
    """Codes of the audit's stop records written after ``wall_s`` (time.time), in order."""
    if not audit.exists():
        return []
    recs = [json.loads(ln) for ln in audit.read_text().splitlines() if '"kind":"stop"' in ln]
    return [r["code"] for r in recs if r["time_s"] > wall_s]


def _refusals(audit: Path, code: str) -> int:
    if not audit.exists():
        return 0
    return sum(
        1 for ln in audit.read_text().splitlines() if '"kind":"refusal"' in ln and f'"code":"{code}"' in ln
    )


def _stops(audit: Path) -> str:
    """The stop records of the service's audit log (for a failure message)."""
    if not audit.exists():
        return "\n(no audit log)"
    return "\naudit stops:\n" + "\n".join(
        ln for ln in audit.read_text().splitlines() if '"kind":"stop"' in ln
    )


class _Done:
    """A finished command's output, kept with the running ones for the password check."""

    def __init__(self, name: str, text: str):
        self.name, self.lines = name, [text]

    def terminate(self) -> None:
        pass

    def stop(self, timeout_s: float = 0.0) -> None:
        pass
