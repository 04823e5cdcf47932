"""Teach-mode marker acquisition on the arm: the operator touches each skin marker and says "mark".

The arm is put in freedrive (teach mode) through the control loop, which
keeps the RTDE watchdog kicked and sends every arm command from its own
thread; the needle tip (TCP) position is recorded on each "mark".  After the
last marker the FRE and the predicted TRE at the plan's targets are shown and
the operator accepts or rejects (and re-touches).  Every step goes into the audit log (the
service's, ``[safety] audit_path``; the service and a teach session never hold it at once): the session's
start and end, each touch with the tip position, each computed FRE / TRE, the accepted transform.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


class TeachAborted(RuntimeError):
    """The operator quit, or the input ended, before a registration was accepted."""


def acquire_registration(
    config,
    plan_markers_mm,
    targets_mm,
    read_line: Callable[[], str | None],
    write: Callable[[str], None],
    *,
    audit,
):
    """Run the acquisition dialogue; return the accepted Registration.

    ``read_line`` returns the operator's next word ("mark", "redo K",
    "accept", "reject", "quit"; None at end of input); ``write`` shows a line;
    ``audit`` takes ``submit(kind, code, message, details)`` (a
    :class:`safety.audit.AuditWriter`).
    """
    from perception.acquisition import AcquisitionError, MarkerAcquisition
    from rtctl.arm import ArmAdapter
    from rtctl.loop import ControlLoop
    from safety.reactions import ArmReactions

    acq = MarkerAcquisition(plan_markers_mm, config.perception.registration, targets_mm=targets_mm)
    # ur-rtde's receive threads at the loop's priority, as in the service: a SCHED_FIFO loop must not
    # wait on state kept by normal-priority threads (see ArmAdapter.connect)
    arm = ArmAdapter.from_config(config)
    audit.submit("info", "teach_start", f"teach-mode registration on {config.arm.host}: "
                 f"{acq.n_markers} markers to touch", {"host": config.arm.host})
    try:
        arm.connect()
    except Exception as exc:
        audit.submit("info", "teach_end", f"teach-mode registration not started: {exc}", {"accepted": False})
        raise
    accepted = False
    end = "teach-mode registration aborted before it was accepted"
    loop = ControlLoop(config, arm, reactions=ArmReactions.for_loop(config.loop, arm.stale_cause))
    loop.start()
    try:
        if not loop.call(lambda: arm.teach_mode(True), timeout_s=10.0):
            # ur-rtde's teachMode() is False when the controller did not finish the command (script not
            # running, a protective stop): say so here, not later as a guide that does nothing
            st = loop.state
            why = "no arm state" if st is None else (
                f"script running {st.program_running}, protective stop {st.protective_stopped}, "
                f"e-stop {st.emergency_stopped}")
            last = f"; last loop stop: {loop.stats.stops[-1].code}" if loop.stats.stops else ""
            raise TeachAborted(f"the controller did not enter teach mode ({why}{last})")
        write("teach mode: guide the needle tip by hand")
        while True:
            if acq.state.value == "accepted":
                break
            write(acq.prompt())
            line = read_line()
            if line is None or line.strip().lower() == "quit":
                raise TeachAborted("teach-mode registration aborted before it was accepted")
            word, *rest = line.strip().lower().split() or [""]
            try:
                if word == "mark":
                    tip = np.asarray(loop.state.tcp_pose[:3], dtype=float)
                    k = acq.touch_next(tip)
                    _touched(audit, k, tip)
                    write(f"marker {k + 1}: tip at {np.round(tip * 1000, 2).tolist()} mm")
                    if acq.next_index is None:
                        _computed(audit, acq.compute())
                elif word == "redo" and rest:
                    k = int(rest[0]) - 1
                    if acq.state.value == "computed":
                        acq.reject([k])  # keep the other touches
                    tip = np.asarray(loop.state.tcp_pose[:3], dtype=float)
                    acq.touch(k, tip)
                    _touched(audit, k, tip, again=True)
                    if acq.next_index is None:
                        _computed(audit, acq.compute())
                elif word == "accept":
                    acq.accept()
                    reg = acq.result
                    audit.submit("info", "registration_accepted",
                                 f"teach-mode registration accepted: FRE {reg.fre_mm:.3f} mm", reg.to_dict())
                elif word == "reject":
                    acq.reject()
                    audit.submit("info", "registration_rejected", "teach-mode registration rejected: "
                                 "every marker to be touched again", {})
                else:
                    write(f"{line.strip()!r}: say mark, redo K, accept, reject or quit")
            except (AcquisitionError, ValueError) as exc:
                audit.submit("refusal", "teach_refused", f"{line.strip()!r} refused: {exc}", {})
                write(f"refused: {exc}")
        write("registration accepted")
        accepted, end = True, "teach-mode registration ended: accepted"
        return acq.result
    except Exception as exc:
        end = f"teach-mode registration ended: {exc}"
        raise
    finally:
        try:
            loop.call(lambda: arm.teach_mode(False), timeout_s=10.0)
        finally:
            loop.shutdown()
            arm.disconnect()
            stops = [f"{s.code}: {s.reason}" for s in loop.stats.stops]
            audit.submit("info", "teach_end", end, {"accepted": accepted, "loop_stops": stops})


def _touched(audit, k: int, tip_m: np.ndarray, again: bool = False) -> None:
    tip_mm = np.round(tip_m * 1000.0, 3).tolist()
    audit.submit("info", "teach_marker", f"marker {k + 1} {'touched again' if again else 'touched'} at "
                 f"{tip_mm} mm", {"marker": k + 1, "tip_mm": tip_mm})


def _computed(audit, reg) -> None:
    tre = reg.predicted_tre_mm
    worst = f", predicted TRE up to {tre.max():.3f} mm" if len(tre) else ""
    audit.submit("info", "registration_computed",
                 f"teach-mode registration computed: FRE {reg.fre_mm:.3f} mm on {reg.n_used} markers{worst}",
                 {"fre_mm": reg.fre_mm, "n_used": reg.n_used, "predicted_tre_mm": tre.tolist()})
