"""The shared block between the service and its arm connection process: the layout round-trips an
ArmState, a copier caught mid-write never stalls the reader, a servoL slot torn by a writer is
never taken, and a late state names the side that held it back."""

from __future__ import annotations

import time

import numpy as np

from rtctl import arm_shm as shm
from rtctl.arm import ArmState
from rtctl.arm_process import ArmProcess


def _state(t: float) -> ArmState:
    return ArmState(time_s=t, tcp_pose=np.arange(6) * 0.1 + t, tcp_speed=np.full(6, -0.5),
                    q=np.arange(6) * 1.0,
                    robot_mode=7, safety_mode=1, runtime_state=2, connected=True, program_running=True,
                    protective_stopped=False, emergency_stopped=True, digital_out=5)


def test_a_state_round_trips_through_the_block_field_by_field():
    block = shm.SharedBlock()
    try:
        assert block.read_state() is None  # nothing written yet
        block.write_state(shm.state_values(_state(1.5)))
        n, vals = block.read_state()
        assert n == 1
        got = shm.unpack_state(vals)
        assert got["time_s"] == 1.5 and got["robot_mode"] == 7 and got["digital_out"] == 5
        assert got["connected"] == 1.0 and got["emergency_stopped"] == 1.0
        assert got["protective_stopped"] == 0.0
        np.testing.assert_array_equal(got["tcp_pose"], np.arange(6) * 0.1 + 1.5)
        assert vals[shm.CONNECTED] == 1.0
    finally:
        block.close()


def test_a_copier_stopped_in_the_middle_of_a_write_leaves_the_last_published_state_readable():
    block = shm.SharedBlock()
    try:
        block.write_state(shm.state_values(_state(1.0)))
        # the copier begins the next state in the other slot and is preempted there (odd sequence)
        n = int(block.words[shm.STATE_SEQ])
        other = (n + 1) % 2
        block.words[shm.SLOT_SEQ[other]] += 1
        block.values[shm.STATE_AT[other]] = 99.0
        got = block.read_state(tries=1)
        assert got is not None and got[1][0] == 1.0
    finally:
        block.close()


def test_a_torn_servo_slot_is_not_taken_and_a_complete_one_is():
    block = shm.SharedBlock()
    try:
        seq = block.write_servo([0.1, 0.2, 0.3, 0.0, 3.1, 0.0])
        got = block.read_servo()
        assert got is not None and got[0] == seq
        np.testing.assert_array_equal(got[1], [0.1, 0.2, 0.3, 0.0, 3.1, 0.0])
        block.words[shm.SERVO_SEQ] += 1  # a writer in the middle of the next pose
        assert block.read_servo(tries=3) is None
    finally:
        block.close()


def test_a_second_mapping_of_the_descriptor_sees_the_same_block():
    import os

    block = shm.SharedBlock()
    try:
        other = shm.SharedBlock(os.dup(block.fd))
        block.write_state(shm.state_values(_state(2.0)))
        assert other.read_state()[1][0] == 2.0
        other.words[shm.STOP_SEQ] += 1
        assert block.words[shm.STOP_SEQ] == 1
        other.close()
    finally:
        block.close()


def test_a_late_state_is_blamed_on_the_side_that_held_it_back():
    """The stale stop's sentence: a copier that has not polled for long is this host's scheduling; a
    copier polling with no new package is the stream into the connection process."""
    arm = ArmProcess(None, None, 0.002)
    arm._block = shm.SharedBlock()
    try:
        now = time.monotonic()
        arm._block.values[shm.COPIER_POLL_AT] = now - 0.250  # s: not run for 250 ms
        arm._block.values[shm.NEW_PACKAGE_AT] = now - 0.300
        assert "descheduled" in arm.stale_cause() and "last ran 2" in arm.stale_cause()
        arm._block.values[shm.COPIER_POLL_AT] = time.monotonic()  # polling, but no package for 300 ms
        why = arm.stale_cause()
        assert "descheduled" not in why and "package came 3" in why, why
    finally:
        arm._block.close()
