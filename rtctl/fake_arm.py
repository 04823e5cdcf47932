"""A scripted arm for tests and offline runs: implements :class:`rtctl.arm.ServiceArm` with no controller.

Its TCP follows the last servo target at once; every call is recorded in order.  Faults are set by
attributes (``frozen_time_s``, ``protective``, ``estop``, ``running``, ``connected``, ``read_error``,
``work_s``).  :class:`FakeClock` is the manual monotonic clock it and a loop under test share, so a
test decides how time passes.
"""

from __future__ import annotations

import numpy as np

from .arm import ArmError, ArmState

__all__ = ["HOME_POSE", "FakeArm", "FakeClock"]

# a reachable UR5e TCP pose above the guide plate, m and rad (rotation vector)
HOME_POSE = np.array([-0.4919, -0.1333, 0.4879, 2.2214, 2.2214, 0.0])


class FakeClock:
    """A monotonic clock in seconds that moves only when told (``sleep`` or ``t``)."""

    def __init__(self, start_s: float = 1000.0) -> None:
        self.t = start_s

    def __call__(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.t += seconds


class FakeArm:
    """Records every call in order; its TCP follows the last servo target at once."""

    def __init__(self, clock: FakeClock, pose=HOME_POSE) -> None:
        self.clock = clock
        self.calls: list[tuple] = []
        self.pose = np.array(pose, dtype=float)
        self.frozen_time_s: float | None = None  # the state's controller timestamp stops here (frozen stream)
        self.protective = False
        self.estop = False
        self.running = True
        self.connected = True
        self.read_error: ArmError | None = None
        self.work_s = 0.0  # how long each read takes on the clock, to force overruns
        self.digital = 0
        self.rtde_thread_ids: set[int] = set()  # no ur-rtde threads

    def read_state(self) -> ArmState:
        self.calls.append(("read_state",))
        self.clock.t += self.work_s
        if self.read_error is not None:
            raise self.read_error
        return ArmState(
            time_s=self.clock() if self.frozen_time_s is None else self.frozen_time_s,
            tcp_pose=self.pose.copy(),
            tcp_speed=np.zeros(6),
            q=np.zeros(6),
            robot_mode=7,
            safety_mode=3 if self.protective else 1,
            runtime_state=2 if self.running else 1,
            connected=self.connected,
            program_running=self.running,
            protective_stopped=self.protective,
            emergency_stopped=self.estop,
            digital_out=self.digital,
        )

    def servo_l(self, pose) -> bool:
        self.calls.append(("servo_l", np.array(pose)))
        self.pose = np.array(pose, dtype=float)
        return True

    def servo_stop(self, decel_m_s2: float) -> bool:
        self.calls.append(("servo_stop", decel_m_s2))
        return True

    def kick_watchdog(self) -> None:
        self.calls.append(("kick_watchdog",))

    def arm_watchdog(self) -> None:
        self.calls.append(("arm_watchdog",))

    def set_digital_out(self, output: int, level: bool) -> bool:
        self.calls.append(("set_digital_out", output, level))
        self.digital = (self.digital | (1 << output)) if level else (self.digital & ~(1 << output))
        return True

    def recover_protective_stop(self, timeout_s: float = 15.0) -> None:
        self.calls.append(("recover_protective_stop",))
        self.protective = False
        self.running = True

    def stale_cause(self) -> str:
        return ""

    def connect(self) -> None:
        self.calls.append(("connect",))
        self.connected = True

    def disconnect(self) -> None:
        self.calls.append(("disconnect",))
        self.connected = False

    def link_alive(self) -> bool:
        return self.connected

    def restore(self) -> str:
        """After a reset: the script running again on a connected arm (what ``ArmAdapter.restore`` does)."""
        self.calls.append(("restore",))
        done = "" if (self.connected and self.running) else "uploaded the control script again"
        self.connected = self.running = True
        return done

    def names(self) -> list[str]:
        """The names of the calls so far, in order."""
        return [c[0] for c in self.calls]

    def servo_targets(self) -> list[np.ndarray]:
        """Every servo target sent, in order."""
        return [c[1] for c in self.calls if c[0] == "servo_l"]
