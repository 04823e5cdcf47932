"""Rigid registration of planned markers {v_i} (plan frame) to touched markers {r_i} (robot base).

Four methods, one result type (:class:`Registration`):

``paper-svd``
    The paper's SVD method exactly as written (section 2.2, Eq 3-11): centroids,
    centred sets, ``H = sum v_ci r_ci^T``, ``H = U S V^T``, ``R = V U^T``,
    ``T = r_bar - R v_bar``.  There is no determinant guard, so ``R`` can be a
    reflection.  With the paper's mannequin markers (z = 0, coplanar) the
    smallest singular value of ``H`` is pure noise and the sign of its singular
    vectors is a coin flip: about half the results are reflections through the
    marker plane.  The marker residuals of a reflection are as small as those
    of the rotation, while targets off the plane land mirrored, far away.
    Kept for comparison only.
``paper-iterative``
    The paper's "improved" loop (Eq 12): apply the SVD result to {v_i}, take
    ``d = max ||v_i - r_i||^2`` and repeat the SVD on the moved set until
    ``d < epsilon^2`` (the experiment's condition "maximum distance below
    0.5 mm") or ``N_max`` iterations.  The SVD is already the least-squares
    optimum, so every iteration after the first returns (nearly) the identity;
    with marker noise above epsilon the loop simply runs ``N_max`` times.  On
    coplanar markers each iteration flips its own coin for a reflection.
``kabsch``
    Least squares with the reflection guard (Kabsch 1976, Umeyama 1991), via
    :meth:`scipy.spatial.transform.Rotation.align_vectors`.
``robust`` (default)
    Consensus over minimal 3-marker subsets (all of them for few markers, a
    seeded random sample for many): a marker is an inlier when its residual is
    below ``outlier_k_sigma * fle_mm``; the largest consensus (ties: lowest
    truncated squared residual, MSAC) is refitted with Kabsch until the inlier
    set is stable.  Fewer than 3 consistent markers is an error, never a
    silent fit on 2.

Every result carries the FRE (RMS residual of the markers used) and the
predicted TRE at each target from Fitzpatrick, West and Maurer (1998):
``TRE^2(r) = FLE^2 / N * (1 + 1/3 * sum_k d_k^2 / f_k^2)``, where ``d_k`` is
the target's distance from principal axis ``k`` of the marker configuration
and ``f_k`` the RMS distance of the markers from that axis.  FLE is the RMS 3D
marker localisation error, a configured prior (FRE is a poor estimate of it
with few markers, and FRE does not predict TRE).

Units: millimetres everywhere in this module; :meth:`Registration.point_in_base_m`
gives metres for the motion code (UR convention).
"""

from __future__ import annotations

import itertools
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from perception.settings import RegistrationSettings

log = logging.getLogger(__name__)

METHODS = ("paper-svd", "paper-iterative", "kabsch", "robust")

# above this many 3-subsets the robust method samples instead of enumerating (C(14, 3) = 364)
_MAX_ENUMERATED_SUBSETS = 400
_SAMPLED_SUBSETS = 400
_MAX_SCORING_POINTS = 200


class RegistrationError(ValueError):
    """Markers that cannot be registered.  ``code`` is stable for audit, ``str(err)`` a sentence."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


# ------------------------------------------------------------------------ input checks
def as_points_mm(points, name: str) -> np.ndarray:
    """Return ``points`` as a finite ``(n, 3)`` float array or raise :class:`RegistrationError`.

    Parameters
    ----------
    points : array_like, (n, 3), mm
    name : str
        what the points are, for the message ("plan markers").
    """
    try:
        arr = np.asarray(points, dtype=float)
    except (TypeError, ValueError) as exc:
        raise RegistrationError("bad_points", f"{name}: not numeric ({exc})") from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise RegistrationError("bad_shape", f"{name}: expected shape (n, 3), got {arr.shape}")
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise RegistrationError(
            "not_finite", f"{name}: point(s) {np.flatnonzero(bad).tolist()} contain NaN or infinity"
        )
    return arr


def principal_spreads_mm(points_mm: np.ndarray) -> np.ndarray:
    """RMS spread of ``points_mm`` (n, 3) along its principal axes, largest first, (3,) mm."""
    centred = points_mm - points_mm.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    s = np.concatenate([s, np.zeros(3 - s.size)])
    return s / math.sqrt(len(points_mm))


def check_layout(
    points_mm: np.ndarray, name: str, settings: RegistrationSettings, warn_coplanar: bool = True
) -> list[str]:
    """Refuse fewer than 3 or collinear markers; return warnings (coplanar layout).

    Raises
    ------
    RegistrationError
        ``too_few_markers`` or ``collinear_markers``.
    """
    if len(points_mm) < 3:
        raise RegistrationError(
            "too_few_markers", f"{name}: a rigid registration needs at least 3 markers, got {len(points_mm)}"
        )
    spread = principal_spreads_mm(points_mm)
    if spread[1] < settings.collinear_tolerance_mm:
        raise RegistrationError(
            "collinear_markers",
            f"{name}: markers are (nearly) collinear: RMS spread off their line is {spread[1]:.3f} mm "
            f"< {settings.collinear_tolerance_mm} mm, so the rotation about that line is undetermined",
        )
    warnings = []
    if warn_coplanar and spread[2] < settings.coplanar_tolerance_mm:
        warnings.append(
            f"{name}: markers are (nearly) coplanar (RMS spread off their plane {spread[2]:.3f} mm "
            f"< {settings.coplanar_tolerance_mm} mm): an unguarded SVD may return a reflection; "
            "targets far from the marker plane have larger TRE"
        )
    return warnings


# ------------------------------------------------------------------------ the methods
def paper_svd(plan_mm: np.ndarray, robot_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The paper's SVD registration, Eq 3-11, with no reflection guard.

    Eq 8 prints ``H = sum r_ci^T v_ci``; read as the 3 x 3 cross-covariance of
    Arun et al. (1987), whose method this is, it is ``H = sum v_ci r_ci^T``, the
    only reading for which Eq 10 (``R = V U^T``) maps v to r.

    Parameters
    ----------
    plan_mm, robot_mm : (n, 3) float, mm
        corresponding markers {v_i} and {r_i}.

    Returns
    -------
    rotation : (3, 3) orthogonal, det may be -1
    translation_mm : (3,)
    """
    v_bar = plan_mm.mean(axis=0)  # Eq 3
    r_bar = robot_mm.mean(axis=0)  # Eq 4
    v_c = plan_mm - v_bar  # Eq 5
    r_c = robot_mm - r_bar  # Eq 6
    h = v_c.T @ r_c  # Eq 8: sum_i v_ci r_ci^T
    u, _, vt = np.linalg.svd(h)  # Eq 9
    rotation = vt.T @ u.T  # Eq 10, no det(R) check
    translation = r_bar - rotation @ v_bar  # Eq 11
    return rotation, translation


def paper_iterative(
    plan_mm: np.ndarray, robot_mm: np.ndarray, max_iterations: int = 20, epsilon_mm: float = 0.5
) -> tuple[np.ndarray, np.ndarray, int]:
    """The paper's iterative variant (steps 6-8, Eq 12).

    Each iteration registers the current virtual set to {r_i} with
    :func:`paper_svd`, moves the virtual set by the result (Eq 1) and composes
    it into the total transform; the loop ends when ``d = max ||v_i - r_i||^2``
    (Eq 12, mm^2) is below ``epsilon_mm^2`` or after ``max_iterations``.

    Returns
    -------
    rotation : (3, 3), translation_mm : (3,), iterations : int
    """
    v = plan_mm.copy()
    rotation = np.eye(3)
    translation = np.zeros(3)
    iterations = 0
    while iterations < max_iterations:
        iterations += 1
        r_k, t_k = paper_svd(v, robot_mm)
        v = v @ r_k.T + t_k  # step 6: the new virtual point set
        rotation = r_k @ rotation
        translation = r_k @ translation + t_k
        d = float(np.max(np.sum((v - robot_mm) ** 2, axis=1)))  # Eq 12
        if d < epsilon_mm**2:  # the experiment's "maximum distance below 0.5 mm"
            break
    return rotation, translation, iterations


def kabsch(plan_mm: np.ndarray, robot_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotation and translation with the reflection guard (det R = +1).

    Parameters
    ----------
    plan_mm, robot_mm : (n, 3) float, mm, n >= 3 and not collinear.

    Returns
    -------
    rotation : (3, 3) proper rotation, translation_mm : (3,)
    """
    v_bar = plan_mm.mean(axis=0)
    r_bar = robot_mm.mean(axis=0)
    rot, _ = Rotation.align_vectors(robot_mm - r_bar, plan_mm - v_bar)
    rotation = rot.as_matrix()
    return rotation, r_bar - rotation @ v_bar


def _kabsch_batch(plan_sets: np.ndarray, robot_sets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Guarded least-squares fits of many small sets at once, (b, m, 3) -> (b, 3, 3), (b, 3).

    Used only to score the robust method's hypotheses (hundreds per call, where
    one scipy call each would dominate); the final fit uses :func:`kabsch`.
    """
    v_bar = plan_sets.mean(axis=1, keepdims=True)
    r_bar = robot_sets.mean(axis=1, keepdims=True)
    h = np.swapaxes(plan_sets - v_bar, 1, 2) @ (robot_sets - r_bar)
    u, _, vt = np.linalg.svd(h)
    sign = np.sign(np.linalg.det(np.swapaxes(vt, 1, 2) @ np.swapaxes(u, 1, 2)))
    sign[sign == 0] = 1.0
    d = np.ones((len(h), 3))
    d[:, 2] = sign
    rotation = np.swapaxes(vt, 1, 2) @ (d[:, :, None] * np.swapaxes(u, 1, 2))
    translation = r_bar[:, 0, :] - np.einsum("bij,bj->bi", rotation, v_bar[:, 0, :])
    return rotation, translation


def _residuals_mm(plan_mm, robot_mm, rotation, translation) -> np.ndarray:
    return np.linalg.norm(plan_mm @ rotation.T + translation - robot_mm, axis=1)


def robust_fit(
    plan_mm: np.ndarray,
    robot_mm: np.ndarray,
    threshold_mm: float,
    collinear_tolerance_mm: float,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Consensus fit over 3-marker subsets, refined with Kabsch on the inliers.

    Parameters
    ----------
    plan_mm, robot_mm : (n, 3) float, mm, n >= 3
    threshold_mm : float
        residual above which a marker is an outlier.
    collinear_tolerance_mm : float
        subsets (and final inlier sets) flatter than this are skipped / refused.
    seed : int
        random subset sampling when there are too many subsets to enumerate.

    Returns
    -------
    rotation : (3, 3), translation_mm : (3,), inliers : (n,) bool

    Raises
    ------
    RegistrationError
        ``no_consensus`` when no 3 non-collinear markers agree.
    """
    n = len(plan_mm)
    rng = np.random.default_rng(seed)
    if math.comb(n, 3) <= _MAX_ENUMERATED_SUBSETS:
        subsets = np.array(list(itertools.combinations(range(n), 3)))
    else:
        # draw with replacement and drop the few subsets with a repeated marker (cheaper than n-wide shuffles)
        subsets = rng.integers(0, n, (_SAMPLED_SUBSETS, 3))
        subsets = subsets[
            (subsets[:, 0] != subsets[:, 1])
            & (subsets[:, 1] != subsets[:, 2])
            & (subsets[:, 0] != subsets[:, 2])
        ]
    # hypotheses are scored on at most this many markers (all of them for marker-sized sets); the
    # refinement below uses every marker
    scoring = np.arange(n) if n <= _MAX_SCORING_POINTS else rng.choice(n, _MAX_SCORING_POINTS, replace=False)
    # a subset whose plan triangle is too thin does not fix a rotation
    tri = plan_mm[subsets]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    longest = np.max(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2), axis=1)
    subsets = subsets[area2 / np.maximum(longest, 1e-12) > collinear_tolerance_mm]
    if len(subsets) == 0:
        raise RegistrationError("no_consensus", "no 3 markers span a triangle: cannot register")
    rotations, translations = _kabsch_batch(plan_mm[subsets], robot_mm[subsets])
    moved = np.einsum("bij,nj->bni", rotations, plan_mm[scoring]) + translations[:, None, :]
    res = np.linalg.norm(moved - robot_mm[scoring][None], axis=2)  # (b, n_scoring)
    inlier_counts = (res < threshold_mm).sum(axis=1)
    msac_cost = np.minimum(res, threshold_mm) ** 2
    best = np.lexsort((msac_cost.sum(axis=1), -inlier_counts))[0]
    rotation, translation = rotations[best], translations[best]
    inliers = _residuals_mm(plan_mm, robot_mm, rotation, translation) < threshold_mm
    for _ in range(10):  # refit on the consensus until it stops changing
        if inliers.sum() < 3 or principal_spreads_mm(plan_mm[inliers])[1] < collinear_tolerance_mm:
            break
        rotation, translation = kabsch(plan_mm[inliers], robot_mm[inliers])
        new = _residuals_mm(plan_mm, robot_mm, rotation, translation) < threshold_mm
        if (new == inliers).all():
            break
        if new.sum() < 3:
            break
        inliers = new
    if inliers.sum() < 3 or principal_spreads_mm(plan_mm[inliers])[1] < collinear_tolerance_mm:
        raise RegistrationError(
            "no_consensus",
            f"only {int(inliers.sum())} of {n} markers agree within {threshold_mm:.2f} mm "
            "(at least 3 non-collinear are needed): check the marker order and the touches",
        )
    rotation, translation = kabsch(plan_mm[inliers], robot_mm[inliers])
    return rotation, translation, inliers


# ------------------------------------------------------------------------ TRE prediction
def predicted_tre_mm(plan_markers_mm: np.ndarray, targets_mm: np.ndarray, fle_mm: float) -> np.ndarray:
    """Expected RMS target registration error at each target (Fitzpatrick, West, Maurer 1998).

    Parameters
    ----------
    plan_markers_mm : (n, 3) float, mm
        the markers used by the registration, in the plan frame.
    targets_mm : (k, 3) float, mm, plan frame
    fle_mm : float
        RMS 3D fiducial localisation error.

    Returns
    -------
    (k,) float, mm
    """
    targets_mm = np.asarray(targets_mm, dtype=float).reshape(-1, 3)
    n = len(plan_markers_mm)
    centroid = plan_markers_mm.mean(axis=0)
    x = plan_markers_mm - centroid
    _, _, axes = np.linalg.svd(x)  # rows: principal axes of the marker configuration
    p = targets_mm - centroid
    along_x = x @ axes.T  # (n, 3) coordinates along each axis
    along_p = p @ axes.T  # (k, 3)
    f2 = np.mean(np.sum(x**2, axis=1)[:, None] - along_x**2, axis=0)  # (3,) RMS^2 distance from axis k
    d2 = np.sum(p**2, axis=1)[:, None] - along_p**2  # (k, 3) squared distance from axis k
    return np.sqrt(fle_mm**2 / n * (1.0 + np.sum(d2 / f2, axis=1) / 3.0))


# ------------------------------------------------------------------------ result
@dataclass(frozen=True, eq=False)  # numpy fields: compare explicitly, not with ==
class Registration:
    """A plan -> robot base transform with its quality figures.

    ``robot = rotation @ plan + translation_mm`` (Eq 1 of the paper).

    Attributes
    ----------
    rotation : (3, 3) float
        plan to robot base; det -1 only from the paper's unguarded methods.
    translation_mm : (3,) float, mm
    method : str
    fre_mm : float
        RMS residual of the markers used, mm.
    residuals_mm : (n,) float
        residual of every marker given (rejected ones included), mm.
    rejected : tuple of int
        indices of markers rejected as outliers.
    fle_mm : float
        the FLE prior behind the predicted TRE, mm.
    plan_markers_mm : (m, 3) float
        the markers used (plan frame), kept for TRE prediction at new targets.
    predicted_tre_mm : (k,) float
        predicted TRE at the targets given to :func:`register`, mm.
    warnings : tuple of str
    iterations : int
        SVD iterations (1 except for paper-iterative).
    """

    rotation: np.ndarray
    translation_mm: np.ndarray
    method: str
    fre_mm: float
    residuals_mm: np.ndarray
    rejected: tuple[int, ...]
    fle_mm: float
    plan_markers_mm: np.ndarray
    predicted_tre_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))
    warnings: tuple[str, ...] = ()
    iterations: int = 1

    @property
    def is_reflection(self) -> bool:
        """True when ``rotation`` mirrors space (det -1): never a valid patient registration."""
        return bool(np.linalg.det(self.rotation) < 0)

    @property
    def n_used(self) -> int:
        return len(self.plan_markers_mm)

    def apply(self, points_mm) -> np.ndarray:
        """Map plan-frame points to the robot base frame, (3,) or (n, 3) mm -> same shape, mm."""
        pts = np.asarray(points_mm, dtype=float)
        if pts.shape[-1] != 3 or pts.ndim > 2:
            raise ValueError(f"points must have shape (3,) or (n, 3), got {pts.shape}")
        return pts @ self.rotation.T + self.translation_mm

    def apply_direction(self, vectors) -> np.ndarray:
        """Rotate plan-frame directions (needle axes) into the base frame, (3,) or (n, 3)."""
        vec = np.asarray(vectors, dtype=float)
        if vec.shape[-1] != 3 or vec.ndim > 2:
            raise ValueError(f"directions must have shape (3,) or (n, 3), got {vec.shape}")
        return vec @ self.rotation.T

    def point_in_base_m(self, point_mm) -> np.ndarray:
        """A plan-frame point (mm) as a robot base point in metres (UR convention), (3,)."""
        return self.apply(point_mm) / 1000.0

    def predict_tre_mm(self, targets_mm) -> np.ndarray:
        """Predicted TRE (mm) at plan-frame targets (k, 3) for this marker set and FLE."""
        return predicted_tre_mm(self.plan_markers_mm, np.asarray(targets_mm, dtype=float), self.fle_mm)

    def as_matrix(self) -> np.ndarray:
        """4 x 4 homogeneous plan -> base transform, translation in mm."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation_mm
        return m

    def to_dict(self) -> dict:
        """The JSON shape of ``rtctl register --json``."""
        return {
            "method": self.method,
            "rotation": self.rotation.tolist(),
            "translation_mm": self.translation_mm.tolist(),
            "fre_mm": self.fre_mm,
            "predicted_tre_mm": self.predicted_tre_mm.tolist(),
            "rejected": list(self.rejected),
            "warnings": list(self.warnings),
            "residuals_mm": self.residuals_mm.tolist(),
            "markers_used": self.n_used,
            "fle_mm": self.fle_mm,
            "iterations": self.iterations,
            "is_reflection": self.is_reflection,
            "plan_markers_used_mm": self.plan_markers_mm.tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict) -> "Registration":
        """Rebuild a registration saved with :meth:`to_dict` (``rtctl register --json > FILE``).

        Raises
        ------
        RegistrationError
            ``bad_registration`` when a field is missing, not finite, or the
            rotation is not a proper rotation (a saved reflection is refused too).
        """
        try:
            rotation = np.asarray(data["rotation"], dtype=float)
            translation = np.asarray(data["translation_mm"], dtype=float)
            used = as_points_mm(data["plan_markers_used_mm"], "plan_markers_used_mm")
            fre = float(data["fre_mm"])
            fle = float(data["fle_mm"])
            method = str(data["method"])
        except (KeyError, TypeError, ValueError) as exc:
            raise RegistrationError(
                "bad_registration", f"saved registration is incomplete or malformed: {exc}"
            ) from None
        if rotation.shape != (3, 3) or translation.shape != (3,):
            raise RegistrationError(
                "bad_registration",
                f"rotation must be 3 x 3 and translation_mm 3 values, got {rotation.shape}, "
                f"{translation.shape}",
            )
        if not (np.isfinite(rotation).all() and np.isfinite(translation).all() and math.isfinite(fre)):
            raise RegistrationError("bad_registration", "saved registration contains NaN or infinity")
        if np.abs(rotation @ rotation.T - np.eye(3)).max() > 1e-6 or np.linalg.det(rotation) < 0:
            raise RegistrationError(
                "bad_registration", "saved rotation is not a proper rotation (orthonormal, det +1)"
            )
        if method not in METHODS or not 0.0 < fle <= 10.0 or len(used) < 3:
            raise RegistrationError(
                "bad_registration", f"saved method {method!r}, fle_mm {fle} or markers invalid"
            )
        return cls(
            rotation=rotation,
            translation_mm=translation,
            method=method,
            fre_mm=fre,
            residuals_mm=np.asarray(data.get("residuals_mm", []), dtype=float),
            rejected=tuple(int(i) for i in data.get("rejected", [])),
            fle_mm=fle,
            plan_markers_mm=used,
            predicted_tre_mm=np.asarray(data.get("predicted_tre_mm", []), dtype=float),
            warnings=tuple(str(w) for w in data.get("warnings", [])),
            iterations=int(data.get("iterations", 1)),
        )


def register(
    plan_mm,
    robot_mm,
    method: str | None = None,
    targets_mm: Sequence | np.ndarray | None = None,
    settings: RegistrationSettings | None = None,
) -> Registration:
    """Register planned markers to robot-touched markers (same order).

    Parameters
    ----------
    plan_mm, robot_mm : (n, 3) array_like, mm
        {v_i} in the plan frame and {r_i} in the robot base frame.
    method : str, optional
        one of :data:`METHODS`; default ``settings.method``.
    targets_mm : (k, 3) array_like, mm, optional
        plan-frame targets at which to predict TRE.
    settings : RegistrationSettings, optional
        FLE prior, thresholds, the paper's N_max and epsilon.

    Raises
    ------
    RegistrationError
        bad shapes, NaN, mismatched counts, fewer than 3 or collinear markers,
        unknown method, or no consensus (robust).
    """
    settings = settings or RegistrationSettings()
    method = method or settings.method
    if method not in METHODS:
        raise RegistrationError(
            "unknown_method", f"unknown method {method!r}; choose one of {', '.join(METHODS)}"
        )
    plan = as_points_mm(plan_mm, "plan markers")
    robot = as_points_mm(robot_mm, "robot markers")
    if len(plan) != len(robot):
        raise RegistrationError(
            "count_mismatch",
            f"{len(plan)} plan markers but {len(robot)} robot markers: they must correspond 1:1",
        )
    targets = (
        np.zeros((0, 3))
        if targets_mm is None or len(targets_mm) == 0
        else as_points_mm(targets_mm, "targets")
    )
    warnings = check_layout(plan, "plan markers", settings)
    check_layout(robot, "robot markers", settings, warn_coplanar=False)  # the plan set says it already

    iterations = 1
    inliers = np.ones(len(plan), dtype=bool)
    if method == "paper-svd":
        rotation, translation = paper_svd(plan, robot)
    elif method == "paper-iterative":
        rotation, translation, iterations = paper_iterative(
            plan, robot, settings.paper_max_iterations, settings.paper_epsilon_mm
        )
    elif method == "kabsch":
        rotation, translation = kabsch(plan, robot)
    else:
        if len(plan) == 3:
            warnings.append("3 markers: no redundancy, an outlier cannot be detected")
        rotation, translation, inliers = robust_fit(
            plan, robot, settings.outlier_k_sigma * settings.fle_mm, settings.collinear_tolerance_mm
        )

    residuals = _residuals_mm(plan, robot, rotation, translation)
    used = plan[inliers]
    fre = float(np.sqrt(np.mean(residuals[inliers] ** 2)))
    rejected = tuple(int(i) for i in np.flatnonzero(~inliers))
    if rejected:
        warnings.append(
            f"rejected {len(rejected)} marker(s) {list(rejected)} as outliers "
            f"(residual > {settings.outlier_k_sigma} x FLE {settings.fle_mm} mm); "
            f"registered on {len(used)} of {len(plan)}"
        )
    if len(used) > 3:
        expected_fre = settings.fle_mm * math.sqrt(1.0 - 2.0 / len(used))
        if fre > 2.0 * expected_fre:
            warnings.append(
                f"FRE {fre:.2f} mm is more than twice the {expected_fre:.2f} mm expected from FLE "
                f"{settings.fle_mm} mm: check marker order and touches"
            )
    if np.linalg.det(rotation) < 0:
        warnings.append(
            f"{method} returned a reflection (det R = -1): targets off the marker plane are mirrored; "
            "do not use this registration"
        )
    for w in warnings:  # returned with the result; logged for the audit trail
        log.info("%s: %s", method, w)
    return Registration(
        rotation=rotation,
        translation_mm=translation,
        method=method,
        fre_mm=fre,
        residuals_mm=residuals,
        rejected=rejected,
        fle_mm=settings.fle_mm,
        plan_markers_mm=used,
        predicted_tre_mm=predicted_tre_mm(used, targets, settings.fle_mm) if len(targets) else np.zeros(0),
        warnings=tuple(warnings),
        iterations=iterations,
    )
