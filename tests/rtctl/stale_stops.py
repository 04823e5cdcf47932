"""How many motions end in a stop, by stop code, with nothing but the service, the simulator and a
console on the machine (README's desk setup with the default 100 ms arm-state age limits).

``python tests/rtctl/stale_stops.py N OUT.json``: N needle sequences (select, arm, go, arrive or stop;
a stop is reset by the safety officer), `rtctl sim` and `rtctl run` as processes, this script as the
consoles (tests/rtctl/service_rig.py).  Prints the outcome counts as it goes and writes them, with
each stop's sentence and when it came, to OUT.json.  Not a test: a measurement, run by hand.
"""

from __future__ import annotations

import collections
import json
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE.parent), str(HERE)]

from service_rig import ServiceRig  # noqa: E402  (needs the paths above)


def main() -> int:
    if len(sys.argv) != 3 or not sys.argv[1].isdigit() or int(sys.argv[1]) < 1:
        print("usage: python tests/rtctl/stale_stops.py N OUT.json")  # noqa: T201
        return 2
    n, out = int(sys.argv[1]), Path(sys.argv[2])
    rig = ServiceRig(Path(tempfile.mkdtemp(prefix="stale-stops-")),
                     loop={"max_state_age_s": 0.1},
                     template={"insertion_speed_mm_s": 40.0, "retraction_speed_mm_s": 50.0})
    outcomes: collections.Counter = collections.Counter()
    details: list[str] = []
    try:
        for i in range(n):
            since = len(rig.events)
            try:
                rig.go(("FG2", "FG3")[i % 2])
            except AssertionError as exc:
                outcomes["go_failed"] += 1
                details.append(f"{i}: go failed: {str(exc)[:300]}")
                continue
            t_moving = time.monotonic()
            ev = rig.wait_event(
                lambda e: e.kind == "stop" or (e.kind == "transition" and e.code == "arrived"),
                since=since, timeout_s=60,
            )
            if ev.kind == "stop":
                outcomes[ev.code] += 1
                details.append(f"{i}: {ev.code}: {ev.message} ({time.monotonic() - t_moving:.2f} s after the "
                               "arm started moving)")
                rig.reset()
                rig.wait_state("idle", since=max(0, len(rig.states) - 1))
            else:
                outcomes["arrived"] += 1
            print(i + 1, dict(outcomes), flush=True)  # noqa: T201
    finally:
        rig.close()
    out.write_text(json.dumps({"motions": n, "outcomes": outcomes, "details": details}, indent=1))
    print(json.dumps({"motions": n, "outcomes": outcomes, "details": details}, indent=1))  # noqa: T201
    return 0


if __name__ == "__main__":
    sys.exit(main())
