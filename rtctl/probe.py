"""The command path's timestamps for benchmarks and tests: the probe hook of the service's parts.

:class:`rtctl.service.Service` (the one composition root) hands its probe to the control loop and to
the stop latch.  Each method is called on the thread where the event happens, with that part's clock
(``time.monotonic`` in the service: one system-wide clock on Linux, comparable across processes), and
must return at once: it runs inside the stop path.  The default records nothing; a benchmark subclasses
it (``rtctl bench stop`` / ``command``) instead of wrapping the arm's methods.
"""

from __future__ import annotations


class CommandPathProbe:
    """No-op probe: the service's default."""

    def stop_latched(self, t_s: float) -> None:
        """A bus thread latched a stop command (after decoding and its checks) and raised the flag."""

    def stop_issued(self, t_s: float) -> None:
        """The loop thread is about to send servoStop (a first halt or a repeated one)."""

    def stop_returned(self, t_s: float) -> None:
        """servoStop returned (ur-rtde: the controller acknowledged it; the connection process: queued)."""

    def goal_servo_sent(self, t_s: float) -> None:
        """The first servoL towards a goal set by ``ControlLoop.move_to`` returned."""


NO_PROBE = CommandPathProbe()
