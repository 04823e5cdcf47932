"""`rtctl bench deploy`: stop latency across a Zenoh router, the hosts in network namespaces.

The same trials as `rtctl bench stop` (rtctl.bench.stop: reset, arm, go,
stop while moving; the simulator, ur-rtde, the 500 Hz loop and the
supervision as the service wires them), run twice in one invocation:

- loopback: service and console on this machine's loopback (the desk);
- router: a :class:`rtctl.netns_lab.NetnsLab` with a router host running
  `rtctl router` (passwords, per-user ACL), the arm PC (simulator + service,
  which connects to the router and listens on nothing) and the safety
  console's host (the console process, safety and operator sessions),
  each in its own network namespace on a virtual switch.

Measured per trial: the console's ``put`` on seed/safety/stop -> the
simulator applying the servoStop (``sim stop-times``), on the system-wide
monotonic clock (namespaces do not change it).  Target across the router:
p99 <= 6 ms.  Needs root (network namespaces); says so and exits 2 without.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

TARGET_P99_MS = 6.0
_REPO = Path(__file__).resolve().parents[2]  # the repository (rtctl/bench/deploy.py)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--trials", type=int, default=200, help="stop trials per topology (default 200)")
    parser.add_argument("--config", metavar="FILE", help="override file over the shipped config")
    parser.add_argument("--no-loopback", action="store_true", help="skip the loopback run (router only)")


def _inner(spec_path: str) -> None:  # pragma: no cover - runs in the arm PC's namespace
    """The arm PC: bench_stop's measurement with the service behind the router, the console elsewhere."""
    from rtctl.bench.stop import measure
    from rtctl.protocol.bus import BusSettings

    spec = json.loads(Path(spec_path).read_text())
    try:
        data = measure(
            spec["trials"],
            spec["config"],
            0.0,
            bus=BusSettings.model_validate(spec["bus"]),
            credentials_path=spec["credentials"],
            console_netns=spec["console_netns"],
        )
    except Exception as exc:  # reported by the parent as the run's failure, with the sentence
        data = {"error": f"{type(exc).__name__}: {exc}"}
    Path(spec["out"]).write_text(json.dumps(data))


def _wait_line(proc: subprocess.Popen, needle: str, timeout_s: float) -> str:
    """Read the process's output until a line holds ``needle`` (or it ends / the time is up)."""
    import selectors

    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    seen = []
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        if not sel.select(left):
            break
        line = proc.stdout.readline()
        if not line:
            break
        seen.append(line)
        if needle in line:
            return line
    raise RuntimeError(f"{needle!r} not seen within {timeout_s:.0f} s; output: {''.join(seen)[-2000:]}")


def measure_router(trials: int, config: str | None) -> dict[str, Any]:
    """Router topology: the lab, `rtctl router`, the measurement in the arm PC's namespace."""
    from rtctl.config import load_config
    from rtctl.netns_lab import NetnsLab
    from safety.access import generate_credentials

    cfg = load_config(config)
    with (
        tempfile.TemporaryDirectory(prefix="rtctl-bench-deploy-") as tmp,
        NetnsLab(("router", "arm", "safety")) as lab,
    ):
        creds = generate_credentials(Path(tmp) / "credentials.toml")
        bus = cfg.bus.model_copy(deep=True)
        bus.router.endpoints = [lab.endpoint("router")]
        bus.access.credentials_file = str(creds)
        router_cfg = Path(tmp) / "router.toml"
        router_cfg.write_text(
            f'[bus.router]\nendpoints = ["{lab.endpoint("router")}"]\nzid = "{bus.router.zid}"\n'
            f'[bus.access]\ncredentials_file = "{creds}"\n'
        )
        env = dict(os.environ, PYTHONPATH=str(_REPO))
        router = subprocess.Popen(
            lab.hosts["router"].argv(
                sys.executable, "-m", "rtctl.cli", "router", "--config", str(router_cfg)
            ),
            cwd=_REPO,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        try:
            _wait_line(router, "rtctl router: up", 60.0)
            spec = {
                "trials": trials,
                "config": config,
                "bus": json.loads(bus.model_dump_json()),
                "credentials": str(creds),
                "console_netns": lab.hosts["safety"].netns,
                "out": str(Path(tmp) / "result.json"),
            }
            (Path(tmp) / "spec.json").write_text(json.dumps(spec))
            code = "import sys; from rtctl.bench.deploy import _inner; _inner(sys.argv[1])"
            arm = subprocess.run(
                lab.hosts["arm"].argv(sys.executable, "-c", code, str(Path(tmp) / "spec.json")),
                cwd=_REPO,
                env=env,
                capture_output=True,
                text=True,
                timeout=600 + 5 * trials,
            )
            out = Path(spec["out"])
            if not out.exists():
                return {
                    "error": f"the arm PC's run ended ({arm.returncode}) without figures: "
                    f"{arm.stderr[-2000:]}"
                }
            data = json.loads(out.read_text())
            data["topology"] = {
                "router": lab.endpoint("router"),
                "hosts": {n: h.address for n, h in lab.hosts.items()},
                "router_zid": bus.router.zid,
            }
            return data
        finally:
            router.terminate()
            try:
                router.wait(10)
            except subprocess.TimeoutExpired:
                router.kill()
                router.wait(10)


def run(args: argparse.Namespace) -> int:
    from rtctl.bench.report import print_table, summarize, write_json
    from rtctl.bench.stop import measure
    from rtctl.netns_lab import unavailable_reason

    reason = unavailable_reason()
    if reason is not None:
        print(f"rtctl bench deploy: cannot make the hosts: {reason}")
        return 2
    runs: dict[str, dict[str, Any]] = {}
    if not args.no_loopback:
        try:
            runs["loopback"] = measure(args.trials, args.config, 0.0)
        except Exception as exc:  # a stop or failure the run met: reported, not a traceback
            runs["loopback"] = {"error": f"{type(exc).__name__}: {exc}"}
    runs["router"] = measure_router(args.trials, args.config)
    rows, out = [], {"target_p99_ms": TARGET_P99_MS, "runs": {}}
    for name, data in runs.items():
        if "error" in data:
            print(f"{name}: no figures: {data['error']}")
            out["runs"][name] = {"error": data["error"]}
            continue
        seen = summarize(data["stop_seen_ms"], (50, 99))
        latched = summarize(data["stop_latched_ms"], (50, 99))
        rows.append(
            [
                name,
                len(data["stop_seen_ms"]),
                seen["p50"],
                seen["p99"],
                seen["max"],
                latched["p99"],
                data["trial_failures"],
                data["loop"]["overruns"],
            ]
        )
        out["runs"][name] = {
            "trials": len(data["stop_seen_ms"]),
            "latency_ms": {"p50": seen["p50"], "p99": seen["p99"], "max": seen["max"]},
            "latched_latency_ms": {"p50": latched["p50"], "p99": latched["p99"], "max": latched["max"]},
            "samples_ms": data["stop_seen_ms"],
            "other": {
                k: v for k, v in data.items() if k not in ("stop_seen_ms", "go_seen_ms", "console_encode_ms")
            },
        }
    print_table(
        "rtctl bench deploy: safety/stop put -> servoStop seen by the simulator, loopback vs across a router",
        [
            "topology",
            "trials",
            "p50 ms",
            "p99 ms",
            "max ms",
            "latched p99 ms",
            "failed trials",
            "loop overruns",
        ],
        rows,
    )
    router = out["runs"].get("router", {})
    if "latency_ms" in router:
        p99 = router["latency_ms"]["p99"]
        verdict = "meets" if p99 <= TARGET_P99_MS else "misses"
        print(f"across the router: p99 {p99:.2f} ms {verdict} the target p99 <= {TARGET_P99_MS:.0f} ms")
        lo = out["runs"].get("loopback", {}).get("latency_ms")
        if lo:
            print(f"router / loopback p99: {p99 / lo['p99']:.2f}x (same invocation)")
    write_json(args.json, out)
    return 0 if "latency_ms" in router else 1
