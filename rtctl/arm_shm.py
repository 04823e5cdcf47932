"""The shared-memory block between the service and its arm connection process.

One page of anonymous shared memory (``memfd``), mapped by both processes:

- the **state slot**, written by the connection process each time ur-rtde has a new package (and when
  the link flags change), read by the control loop each cycle without a round trip;
- the **command slots**, written by the control loop and read by the connection process: a servoL
  target, a watchdog kick, a servoStop and a watchdog arming, each with its own counter so that a
  later command never overwrites an earlier stop;
- a few words the connection process sets once (connected, link lost since).

The state is double-buffered: the copier writes the slot the loop is not reading, then publishes
it, so a copier preempted mid-write (by the loop itself: they share a CPU) never holds the loop up.
Each state slot and the servoL slot are sequence locks: the writer makes the counter odd, writes,
makes it even again; a reader copies and accepts the copy when the counter was even and unchanged.
Python's numpy stores and loads are plain memory accesses in program order and x86-64 keeps stores
in order and loads in order (TSO), which is what a sequence lock needs; on a weakly ordered CPU
(ARM) fences would be needed.  The arm PC is x86-64.
"""

from __future__ import annotations

import mmap
import os

import numpy as np

SIZE_BYTES = 4096
COPY_PERIOD_S = 0.0005  # state copier poll: a new package is in the block at most 0.5 ms after ur-rtde has it

# int64 words (index into the int64 view)
STATE_SEQ = 0  # states written (the published slot is STATE_SEQ % 2); 0: none yet
LINK_LOST = 1  # 1 once ur-rtde reported the link down: these interfaces are never commanded again
TICKS = 2  # the connection process's state-copy ticks (it is alive and polling)
STOP_SEQ = 8  # servoStop requests (counter)
SERVO_SEQ = 9  # sequence lock of the servoL slot (even: stable)
KICK_SEQ = 10  # watchdog kicks (counter)
WATCHDOG_SEQ = 11  # watchdog arming requests (counter)
COMMAND_ERRORS = 12  # streaming commands the connection process failed to send
LAST_SERVO_SENT = 13  # SERVO_SEQ value of the last servoL sent (for tests and benchmarks)

# float64 words (index into the float64 view)
STATE_AT = (32, 64)  # two state slots of STATE_LEN values each: see STATE_FIELDS
SLOT_SEQ = (4, 5)  # sequence lock of each state slot
STATE_FIELDS = (
    ("time_s", 1), ("tcp_pose", 6), ("tcp_speed", 6), ("q", 6), ("robot_mode", 1), ("safety_mode", 1),
    ("runtime_state", 1), ("connected", 1), ("protective_stopped", 1), ("emergency_stopped", 1),
    ("digital_out", 1),
)
STATE_LEN = sum(n for _, n in STATE_FIELDS)
CONNECTED = 22  # index of "connected" in the state values
STOP_DECEL_AT = 96  # servoStop deceleration, m/s^2
SERVO_POSE_AT = 100  # 6 values: servoL target, m and rad (rotation vector)
# CLOCK_MONOTONIC readings (s; one clock for every process on the host), written by the state copier:
# which side held a late state back, the connection process or the stream into it
COPIER_POLL_AT = 110  # the copier's last poll of ur-rtde
NEW_PACKAGE_AT = 111  # the last poll that found a new controller package


class SharedBlock:
    """The mapped block with typed views; ``fd`` is passed to the connection process."""

    def __init__(self, fd: int | None = None):
        if fd is None:
            fd = os.memfd_create("rtctl-arm", 0)
            os.ftruncate(fd, SIZE_BYTES)
        self.fd = fd
        self._map = mmap.mmap(fd, SIZE_BYTES)
        self.words = np.frombuffer(self._map, dtype=np.int64)
        self.values = np.frombuffer(self._map, dtype=np.float64)

    def close(self) -> None:
        """Close this process's descriptor.  The mapping stays until the last view is gone (the loop
        thread may be reading it while a recovery replaces the block)."""
        try:
            os.close(self.fd)
        except OSError:
            pass

    # ------------------------------------------------------------------ state slots (the child writes)
    def write_state(self, values: np.ndarray) -> None:
        w = self.words
        n = int(w[STATE_SEQ]) + 1
        k = n % 2  # the slot not published now
        at = STATE_AT[k]
        w[SLOT_SEQ[k]] += 1  # odd: being written
        self.values[at:at + STATE_LEN] = values
        w[SLOT_SEQ[k]] += 1
        w[STATE_SEQ] = n  # publish

    def read_state(self, tries: int = 100) -> tuple[int, np.ndarray] | None:
        """(state number, copy of the published state values), or None when nothing was written yet
        (or the copier lapped this reader ``tries`` times: it never waits for the copier)."""
        w, v = self.words, self.values
        for _ in range(tries):
            n = int(w[STATE_SEQ])
            if n == 0:
                return None
            k = n % 2
            s1 = int(w[SLOT_SEQ[k]])
            if s1 & 1:  # lapped: the copier is writing the published slot again
                continue
            at = STATE_AT[k]
            copy = v[at:at + STATE_LEN].copy()
            if int(w[SLOT_SEQ[k]]) == s1:
                return n, copy
        return None

    # ------------------------------------------------------------------ servoL slot (control loop writes)
    def write_servo(self, pose) -> int:
        w = self.words
        w[SERVO_SEQ] += 1
        self.values[SERVO_POSE_AT:SERVO_POSE_AT + 6] = pose
        w[SERVO_SEQ] += 1
        return int(w[SERVO_SEQ])

    def read_servo(self, tries: int = 100) -> tuple[int, np.ndarray] | None:
        w, v = self.words, self.values
        for _ in range(tries):
            s1 = int(w[SERVO_SEQ])
            if s1 & 1:
                continue
            pose = v[SERVO_POSE_AT:SERVO_POSE_AT + 6].copy()
            if int(w[SERVO_SEQ]) == s1:
                return s1, pose
        return None


def state_values(state) -> np.ndarray:
    """The state slot's values for an :class:`rtctl.arm.ArmState`."""
    out = np.empty(STATE_LEN)
    i = 0
    for name, n in STATE_FIELDS:
        out[i:i + n] = getattr(state, name)
        i += n
    return out


def unpack_state(values: np.ndarray) -> dict:
    """Field name -> value (arrays for the 6-vectors, floats otherwise) of a state slot copy."""
    out = {}
    i = 0
    for name, n in STATE_FIELDS:
        out[name] = values[i:i + n].copy() if n > 1 else float(values[i])
        i += n
    return out
