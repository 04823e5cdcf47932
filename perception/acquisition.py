"""Teach-mode marker acquisition, as a pure state machine.

The operator puts the arm in freedrive, touches planned marker ``k`` with the
needle tip and says or types "mark"; whoever talks to the arm passes the TCP
position here.  After every marker is touched, :meth:`MarkerAcquisition.compute`
registers them and shows FRE and predicted TRE; the operator accepts or
rejects (then re-touches some or all markers).  Nothing here touches the arm
or a clock, so the same class serves the real arm, the simulator and tests
with scripted touches.
"""

from __future__ import annotations

import enum
import math

import numpy as np

from perception.registration import Registration, RegistrationError, as_points_mm, register
from perception.settings import RegistrationSettings


class AcquisitionError(ValueError):
    """An acquisition step out of order or refused.  ``code`` is stable, ``str(err)`` a sentence."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


class AcquisitionState(str, enum.Enum):
    TOUCHING = "touching"  # markers still to touch
    COMPUTED = "computed"  # a registration awaits accept / reject
    ACCEPTED = "accepted"


class MarkerAcquisition:
    """Collect touched marker positions and turn them into an accepted registration.

    Parameters
    ----------
    plan_markers_mm : (n, 3) array_like, mm
        the planned markers {v_i}, in touching order.
    settings : RegistrationSettings, optional
        method, FLE prior and ``max_accept_fre_mm``.
    targets_mm : (k, 3) array_like, mm, optional
        plan-frame targets for the predicted TRE shown before accepting.
    """

    def __init__(self, plan_markers_mm, settings: RegistrationSettings | None = None, targets_mm=None):
        self.plan_markers_mm = as_points_mm(plan_markers_mm, "plan markers")
        if len(self.plan_markers_mm) < 3:
            raise AcquisitionError(
                "too_few_markers", "teach-mode registration needs at least 3 planned markers"
            )
        self.settings = settings or RegistrationSettings()
        self.targets_mm = None if targets_mm is None else as_points_mm(targets_mm, "targets")
        self._touched: list[np.ndarray | None] = [None] * len(self.plan_markers_mm)
        self.state = AcquisitionState.TOUCHING
        self.result: Registration | None = None

    @property
    def n_markers(self) -> int:
        return len(self.plan_markers_mm)

    @property
    def missing(self) -> list[int]:
        """Indices of markers not touched yet."""
        return [i for i, p in enumerate(self._touched) if p is None]

    @property
    def next_index(self) -> int | None:
        m = self.missing
        return m[0] if m else None

    def prompt(self) -> str:
        """What to tell the operator now."""
        if self.state is AcquisitionState.ACCEPTED:
            return "registration accepted"
        if self.state is AcquisitionState.COMPUTED:
            r = self.result
            assert r is not None
            tre = (
                f", predicted TRE up to {r.predicted_tre_mm.max():.2f} mm" if len(r.predicted_tre_mm) else ""
            )
            return f"FRE {r.fre_mm:.2f} mm on {r.n_used} markers{tre}: accept or reject"
        k = self.next_index
        v = self.plan_markers_mm[k]
        where = f"plan {v[0]:.1f}, {v[1]:.1f}, {v[2]:.1f} mm"
        return f"touch marker {k + 1} of {self.n_markers} ({where}) and say 'mark'"

    def touch(self, index: int, tcp_position_m) -> None:
        """Record the TCP (needle tip) position, base frame, metres, for marker ``index`` (0-based).

        Touching a marker again replaces its position.

        Raises
        ------
        AcquisitionError
            ``bad_index``, ``not_finite``, or ``not_touching`` after compute / accept.
        """
        if self.state is not AcquisitionState.TOUCHING:
            raise AcquisitionError(
                "not_touching", f"cannot record a touch while {self.state.value}: reject first to re-touch"
            )
        if not isinstance(index, int) or not 0 <= index < self.n_markers:
            raise AcquisitionError(
                "bad_index", f"marker index must be 0..{self.n_markers - 1}, got {index!r}"
            )
        p = np.asarray(tcp_position_m, dtype=float)
        if p.shape != (3,) or not np.isfinite(p).all():
            raise AcquisitionError(
                "not_finite", f"TCP position must be 3 finite numbers (m), got {tcp_position_m!r}"
            )
        if np.abs(p).max() > 2.0:  # a UR5e reaches 0.85 m: anything beyond 2 m is a unit mistake (mm?)
            raise AcquisitionError(
                "out_of_reach", f"TCP position {p.tolist()} m is out of reach: metres expected"
            )
        self._touched[index] = p * 1000.0

    def touch_next(self, tcp_position_m) -> int:
        """Record the next untouched marker ("mark"); return its index."""
        k = self.next_index
        if k is None:
            raise AcquisitionError("all_touched", "every marker is touched: compute the registration")
        self.touch(k, tcp_position_m)
        return k

    def compute(self) -> Registration:
        """Register the touched markers; the result awaits accept / reject.

        Raises
        ------
        AcquisitionError
            ``markers_missing``; or ``registration_failed`` carrying the
            registration's reason (collinear, no consensus, ...).
        """
        if self.state is AcquisitionState.ACCEPTED:
            raise AcquisitionError("already_accepted", "the registration is already accepted")
        if self.missing:
            raise AcquisitionError(
                "markers_missing", f"markers {[i + 1 for i in self.missing]} are not touched yet"
            )
        robot = np.array(self._touched)
        try:
            self.result = register(
                self.plan_markers_mm, robot, targets_mm=self.targets_mm, settings=self.settings
            )
        except RegistrationError as exc:
            raise AcquisitionError("registration_failed", f"{exc.code}: {exc}") from None
        self.state = AcquisitionState.COMPUTED
        return self.result

    def accept(self) -> Registration:
        """Accept the computed registration.

        Raises
        ------
        AcquisitionError
            ``nothing_computed``, ``reflection`` or ``fre_too_large``
            (above ``max_accept_fre_mm``): then reject and re-touch.
        """
        if self.state is not AcquisitionState.COMPUTED or self.result is None:
            raise AcquisitionError("nothing_computed", "touch every marker and compute before accepting")
        r = self.result
        if r.is_reflection:
            raise AcquisitionError("reflection", "the registration is a reflection: reject and re-touch")
        if not math.isfinite(r.fre_mm) or r.fre_mm > self.settings.max_accept_fre_mm:
            raise AcquisitionError(
                "fre_too_large",
                f"FRE {r.fre_mm:.2f} mm exceeds max_accept_fre_mm {self.settings.max_accept_fre_mm} mm: "
                "reject and re-touch the markers",
            )
        self.state = AcquisitionState.ACCEPTED
        return r

    def reject(self, retouch: list[int] | None = None) -> None:
        """Discard the computed registration; forget the touches of ``retouch`` (all when None).

        The robust method's rejected markers are natural candidates:
        ``acq.reject(list(acq.result.rejected))``.
        """
        if self.state is AcquisitionState.ACCEPTED:
            raise AcquisitionError("already_accepted", "the registration is already accepted")
        indices = range(self.n_markers) if retouch is None else retouch
        for i in indices:
            if not isinstance(i, int) or not 0 <= i < self.n_markers:
                raise AcquisitionError(
                    "bad_index", f"marker index must be 0..{self.n_markers - 1}, got {i!r}"
                )
        for i in indices:
            self._touched[i] = None
        self.result = None
        self.state = AcquisitionState.TOUCHING
