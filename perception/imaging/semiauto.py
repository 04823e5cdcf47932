"""Semi-automatic segmentation from a few user inputs: a box or a seed point per structure (LPS mm).

A real T2 prostate is not one intensity: the peripheral zone is bright, the
transition zone dark and nodular, and the capsule often shows no edge against
the surrounding fat and muscle.  Edge- and region-driven methods started
inside the gland (geodesic active contours, random walker, morphological
snakes) follow its internal zonal edges and shrink; they are kept as
options and measured by ``rtctl bench images --real`` against the shape model.
So the methods are:

* ``box-edge`` (default with a box): the ellipsoid inscribed in the user's
  box (axis-aligned in the patient frame) is the shape prior; on each slice
  its cross-section is refined to the strongest smooth edge between 0.6 and
  1.1 times its radius (dynamic programming over rays, gradient magnitude at
  a 2 mm scale), and the contours' radii are smoothed across slices (3 mm
  slices: the gland changes little from one to the next).  The capsule's
  edge is weak but it is the strongest one near the prior, and the prior
  keeps the contour from following the zonal edges inside the gland.
* ``box``: the inscribed ellipsoid itself.  No intensity is used.
* ``box-snake``: that ellipsoid refined per slice by a morphological geodesic
  active contour (scikit-image) on the median-filtered slice, kept between
  half and 1.1 times the ellipsoid.
* ``seed`` with ``grow``: a seed point inside a homogeneous structure (the
  bladder's urine): SimpleITK confidence-connected region growing on the
  median-filtered image, holes filled, limited to ``max_radius_mm``.
* ``seed`` without growing: the ellipsoid of the structure's typical
  semi-axes (``typical_semi_axes_mm``) centred on the seed.

Prompts come from a small TOML file::

    [[structure]]
    name = "prostate"
    box_mm = [[7.0, -2.0, -50.0], [69.0, 46.0, -16.0]]   # two opposite corners, LPS mm

    [[structure]]
    name = "bladder"
    seed_mm = [35.0, 10.0, 5.0]
    method = "grow"

or from the command line (``--prompt prostate:box=7,-2,-50,69,46,-16``).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from perception.imaging import STRUCTURES
from perception.imaging.io import Volume
from perception.imaging.structures import VALUE_OF, canonical_structure

log = logging.getLogger(__name__)

METHODS = ("box", "box-edge", "box-snake", "grow", "seed")
# typical adult semi-axes (left-right, antero-posterior, cranio-caudal), mm, when only a seed is given:
# a ~30 mL gland (4.5 x 3 x 3.5 cm); the bladder half full
TYPICAL_SEMI_AXES_MM: dict[str, tuple[float, float, float]] = {
    "prostate": (22.0, 15.0, 17.0),
    "bladder": (35.0, 28.0, 25.0),
    "rectum": (15.0, 15.0, 30.0),
}
# box-edge: per-slice contour at the strongest smooth edge near the box's ellipse
EDGE_RADII = (0.6, 1.1)  # the contour may lie between these fractions of the ellipse's radius
EDGE_RADIUS_STEPS = 26  # samples along each ray (0.02 of the radius apart)
EDGE_ANGLES = 90  # rays per slice (4 degrees apart)
EDGE_SIGMA_MM = 2.0  # scale of the gradient: the capsule is a blurred 1-2 mm line on 0.5 mm pixels
EDGE_STEP_COST = 0.02  # cost of a one-sample radius change between neighbouring rays (edge strength 0..1)
EDGE_SLICE_SIGMA = 1.0  # smoothing of the contours' radii across slices, in slices (3-D consistency)
EDGE_ANGLE_SMOOTH = 5  # running mean of the radii over this many rays
SNAKE_ITERATIONS = 15  # each moves the contour by at most one pixel: 7.5 mm at 0.5 mm pixels
SNAKE_BAND = (0.5, 1.1)  # the snake may move between these fractions of the ellipsoid's radius
GROW_MULTIPLIER = 2.5  # confidence connected: mean +- 2.5 sd of the region grown so far
GROW_ITERATIONS = 4
MAX_RADIUS_MM = 60.0


class PromptError(ValueError):
    """A user input (box, seed, method, structure) that cannot be used; the message says which."""


@dataclass(frozen=True)
class Prompt:
    """One structure's user input, physical LPS mm."""

    structure: str
    box_mm: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    seed_mm: tuple[float, float, float] | None = None
    method: str = ""  # "" = box-edge if a box is given, else seed
    max_radius_mm: float = MAX_RADIUS_MM

    @property
    def chosen_method(self) -> str:
        return self.method or ("box-edge" if self.box_mm is not None else "seed")


@dataclass(frozen=True)
class SemiAutoResult:
    labels: Volume
    volumes_ml: dict[str, float]
    methods: dict[str, str]
    elapsed_s: float
    prompts: list[Prompt] = field(default_factory=list)


def _vec3(value, what: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(x) for x in value)
    except (TypeError, ValueError):
        raise PromptError(f"{what} must be 3 numbers (x, y, z LPS mm), got {value!r}") from None
    if len(v) != 3 or not all(np.isfinite(v)):
        raise PromptError(f"{what} must be 3 finite numbers (x, y, z LPS mm), got {value!r}")
    return v  # type: ignore[return-value]


def make_prompt(
    structure: str, box_mm=None, seed_mm=None, method: str = "", max_radius_mm: float = MAX_RADIUS_MM
) -> Prompt:
    """A validated :class:`Prompt`; raises :class:`PromptError` naming the bad input."""
    name = canonical_structure(structure)
    if name is None:
        raise PromptError(f"unknown structure {structure!r}; one of {', '.join(STRUCTURES.values())}")
    if method and method not in METHODS:
        raise PromptError(f"{name}: method must be one of {METHODS}, got {method!r}")
    if box_mm is None and seed_mm is None:
        raise PromptError(f"{name}: give a box (box_mm) or a seed point (seed_mm)")
    box = None
    if box_mm is not None:
        try:
            a, b = box_mm
        except (TypeError, ValueError):
            raise PromptError(
                f"{name}: box_mm must be two corners [[x, y, z], [x, y, z]], got {box_mm!r}"
            ) from None
        a, b = np.asarray(_vec3(a, f"{name} box corner")), np.asarray(_vec3(b, f"{name} box corner"))
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        if np.any(hi - lo < 2.0):
            raise PromptError(
                f"{name}: box is {np.round(hi - lo, 2).tolist()} mm; every side must be >= 2 mm"
            )
        box = (tuple(lo.tolist()), tuple(hi.tolist()))
    seed = _vec3(seed_mm, f"{name} seed_mm") if seed_mm is not None else None
    if method in ("box", "box-edge", "box-snake") and box is None:
        raise PromptError(f"{name}: method {method!r} needs box_mm")
    if method == "grow" and seed is None:
        raise PromptError(f"{name}: method 'grow' needs seed_mm")
    if not 1.0 <= float(max_radius_mm) <= 300.0:
        raise PromptError(f"{name}: max_radius_mm must be in 1..300 mm, got {max_radius_mm}")
    return Prompt(name, box, seed, method, float(max_radius_mm))


def parse_prompt(text: str) -> Prompt:
    """``prostate:box=x0,y0,z0,x1,y1,z1`` or ``bladder:seed=x,y,z[:grow]`` (LPS mm)."""
    parts = text.split(":")
    if len(parts) < 2 or "=" not in parts[1]:
        raise PromptError(
            f"prompt {text!r}: write STRUCTURE:box=x0,y0,z0,x1,y1,z1 or STRUCTURE:seed=x,y,z[:METHOD]"
        )
    kind, _, numbers = parts[1].partition("=")
    try:
        values = [float(v) for v in numbers.split(",")]
    except ValueError:
        raise PromptError(f"prompt {text!r}: {numbers!r} are not numbers") from None
    method = parts[2] if len(parts) > 2 else ""
    if kind == "box":
        if len(values) != 6:
            raise PromptError(f"prompt {text!r}: a box takes 6 numbers (two corners), got {len(values)}")
        return make_prompt(parts[0], box_mm=(values[:3], values[3:]), method=method)
    if kind == "seed":
        return make_prompt(parts[0], seed_mm=values, method=method)
    raise PromptError(f"prompt {text!r}: {kind!r} is neither box nor seed")


def read_prompts(path: str | Path) -> list[Prompt]:
    """Prompts from a TOML file with ``[[structure]]`` tables (see the module doc)."""
    import tomllib

    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise PromptError(f"{path}: cannot read ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise PromptError(f"{path}: not valid TOML ({exc})") from None
    entries = doc.get("structure")
    if not isinstance(entries, list) or not entries:
        raise PromptError(f"{path}: no [[structure]] tables")
    out = []
    for i, e in enumerate(entries, 1):
        if not isinstance(e, dict) or "name" not in e:
            raise PromptError(f"{path}: [[structure]] number {i} has no name")
        unknown = set(e) - {"name", "box_mm", "seed_mm", "method", "max_radius_mm"}
        if unknown:
            raise PromptError(f"{path}: [[structure]] {e['name']!r} has unknown keys {sorted(unknown)}")
        try:
            out.append(
                make_prompt(
                    e["name"],
                    e.get("box_mm"),
                    e.get("seed_mm"),
                    e.get("method", ""),
                    e.get("max_radius_mm", MAX_RADIUS_MM),
                )
            )
        except PromptError as exc:
            raise PromptError(f"{path}: {exc}") from None
    return out


# ------------------------------------------------------------------ geometry helpers
def _physical_grid(volume: Volume, box: tuple[slice, ...]) -> np.ndarray:
    """Physical coordinates (nz, ny, nx, 3) mm of the voxel centres in the index box ``box``."""
    k, j, i = (np.arange(s.start, s.stop, dtype=float) for s in box)
    d = np.asarray(volume.direction, float) * np.asarray(volume.spacing_mm)[None, :]
    return (
        np.asarray(volume.origin_mm)
        + i[None, None, :, None] * d[:, 0]
        + j[None, :, None, None] * d[:, 1]
        + k[:, None, None, None] * d[:, 2]
    )


def _index_box(volume: Volume, lo_mm, hi_mm) -> tuple[slice, ...]:
    """The voxel index box (z, y, x slices) covering a physical box, clipped to the grid."""
    corners = np.array(
        [[x, y, z] for x in (lo_mm[0], hi_mm[0]) for y in (lo_mm[1], hi_mm[1]) for z in (lo_mm[2], hi_mm[2])]
    )
    d = np.asarray(volume.direction, float)
    ijk = ((corners - np.asarray(volume.origin_mm)) @ d) / np.asarray(volume.spacing_mm)
    lo = np.floor(ijk.min(axis=0)).astype(int) - 1
    hi = np.ceil(ijk.max(axis=0)).astype(int) + 2
    shape_xyz = volume.array.shape[::-1]
    sl = [slice(max(0, int(a)), min(int(n), int(b))) for a, b, n in zip(lo, hi, shape_xyz, strict=True)]
    if any(s.stop <= s.start for s in sl):
        raise PromptError(
            f"box {np.round(lo_mm, 1).tolist()}..{np.round(hi_mm, 1).tolist()} mm lies outside the image"
        )
    return tuple(sl[::-1])


def _ellipsoid_radius(volume: Volume, centre, semi, box) -> np.ndarray:
    """Normalised ellipsoid radius (1 on the surface) of each voxel in ``box``."""
    p = _physical_grid(volume, box)
    return np.sqrt((((p - np.asarray(centre)) / np.asarray(semi)) ** 2).sum(axis=-1))


def _snake(arr: np.ndarray, r: np.ndarray, pixel_mm: float) -> np.ndarray:
    from scipy import ndimage
    from skimage.segmentation import inverse_gaussian_gradient, morphological_geodesic_active_contour

    out = np.zeros(r.shape, bool)
    sm = ndimage.median_filter(arr.astype(np.float32), size=(1, 3, 3))
    q = np.percentile(sm, [2.0, 98.0])
    norm = (sm - q[0]) / max(float(q[1] - q[0]), 1e-6)
    for k in range(r.shape[0]):
        init = r[k] <= 1.0
        if not init.any():
            continue
        g = inverse_gaussian_gradient(norm[k], alpha=100.0, sigma=1.0 / pixel_mm)  # 1 mm edge scale
        out[k] = morphological_geodesic_active_contour(
            g, SNAKE_ITERATIONS, init_level_set=init, smoothing=2, balloon=-1
        ).astype(bool)
    return (out & (r <= SNAKE_BAND[1])) | (r <= SNAKE_BAND[0])


def _grow(volume: Volume, seed_mm, max_radius_mm: float) -> np.ndarray:
    import SimpleITK as sitk
    from scipy import ndimage

    from perception.imaging.io import _to_sitk

    img = _to_sitk(volume.with_array(volume.array.astype(np.float32)))
    idx = img.TransformPhysicalPointToIndex(tuple(float(v) for v in seed_mm))
    if not all(0 <= i < n for i, n in zip(idx, img.GetSize(), strict=True)):
        raise PromptError(f"seed {list(seed_mm)} mm lies outside the image")
    med = sitk.Median(img, [1, 1, 0])  # in-plane 3 x 3: slices are thick
    grown = sitk.ConfidenceConnected(
        med,
        seedList=[idx],
        numberOfIterations=GROW_ITERATIONS,
        multiplier=GROW_MULTIPLIER,
        initialNeighborhoodRadius=1,
        replaceValue=1,
    )
    mask = sitk.GetArrayFromImage(grown).astype(bool)
    box = tuple(slice(0, n) for n in mask.shape)
    dist = np.linalg.norm(_physical_grid(volume, box) - np.asarray(seed_mm), axis=-1)
    mask &= dist <= max_radius_mm
    lab, _n = ndimage.label(mask)
    keep = lab == lab[idx[2], idx[1], idx[0]]
    for k in range(keep.shape[0]):
        keep[k] = ndimage.binary_fill_holes(keep[k])
    return keep


def _slice_ellipses(volume: Volume, centre, semi) -> list:
    """Per slice, the cross-section of the ellipsoid ``(centre, semi)`` with the slice plane, in pixels.

    On slice k the normalised ellipsoid coordinate is affine in the pixel
    (i, j): q = a_k + B (i, j), so |q|^2 = (x - x0)^T M (x - x0) + r0^2 with
    M = B^T B.  Returns per slice ``None`` (plane misses the ellipsoid) or
    ``(x0, L, scale)`` with M = L L^T and scale = sqrt(1 - r0^2): a pixel's
    in-plane radius is |L^T (x - x0)| / scale (1 on the cross-section).
    """
    d = np.asarray(volume.direction, float) * np.asarray(volume.spacing_mm)[None, :]
    c, s = np.asarray(centre, float), np.asarray(semi, float)
    b = d[:, :2] / s[:, None]
    m = b.T @ b
    chol = np.linalg.cholesky(m)
    out = []
    for k in range(volume.array.shape[0]):
        a = (np.asarray(volume.origin_mm) + d[:, 2] * k - c) / s
        x0 = -np.linalg.solve(m, b.T @ a)
        r0_sq = float(np.sum((a + b @ x0) ** 2))
        out.append(None if r0_sq >= 1.0 else (x0, chol, np.sqrt(1.0 - r0_sq)))
    return out


def _edge_contours(volume: Volume, centre, semi) -> np.ndarray:
    """The box-edge mask: per slice, the closed contour along the strongest smooth edge near the ellipse.

    Each slice's ellipse cross-section is sampled on ``EDGE_ANGLES`` rays at
    radii ``EDGE_RADII``; the gradient magnitude (Gaussian, ``EDGE_SIGMA_MM``)
    on the rays is normalised per slice, and dynamic programming picks one
    radius per ray maximising the edge strength minus ``EDGE_STEP_COST`` per
    radius step between neighbouring rays (at most one step: a smooth
    contour).  The radii are then smoothed across slices (3 mm slices: the
    gland changes little from one to the next) and around each contour.
    """
    from scipy import ndimage

    sp = np.asarray(volume.spacing_mm, float)
    ellipses = _slice_ellipses(volume, centre, semi)
    rs = np.linspace(EDGE_RADII[0], EDGE_RADII[1], EDGE_RADIUS_STEPS)
    th = np.linspace(0.0, 2.0 * np.pi, EDGE_ANGLES, endpoint=False)
    unit = np.stack([np.cos(th), np.sin(th)])  # (2, A)
    nz = volume.array.shape[0]
    radii = np.ones((nz, EDGE_ANGLES))
    valid = np.array([e is not None for e in ellipses])
    steps = (-1, 0, 1)
    for k in np.flatnonzero(valid):
        x0, chol, scale = ellipses[k]
        # pixel offsets of (radius, angle): L^T dx = scale * rho * unit
        offs = np.linalg.solve(chol.T, unit) * scale  # (2, A), pixels (i, j) at rho = 1
        pts = x0[:, None, None] + offs[:, :, None] * rs[None, None, :]  # (2, A, R)
        lo_ij = np.floor(pts.reshape(2, -1).min(axis=1)).astype(int) - 8
        hi_ij = np.ceil(pts.reshape(2, -1).max(axis=1)).astype(int) + 9
        ny, nx = volume.array.shape[1:]
        i0, j0 = max(0, lo_ij[0]), max(0, lo_ij[1])
        i1, j1 = min(nx, hi_ij[0]), min(ny, hi_ij[1])
        if i1 - i0 < 3 or j1 - j0 < 3:
            valid[k] = False
            continue
        sub = np.asarray(volume.array[k, j0:j1, i0:i1], np.float32)
        gm = ndimage.gaussian_gradient_magnitude(sub, EDGE_SIGMA_MM / sp[:2][::-1])
        vals = ndimage.map_coordinates(gm, [pts[1] - j0, pts[0] - i0], order=1, mode="nearest")  # (A, R)
        vals = vals / max(float(vals.max()), 1e-9)
        cost = -vals
        acc = cost[0].copy()
        back = np.zeros((EDGE_ANGLES, len(rs)), int)
        idx = np.arange(len(rs))
        for a in range(1, EDGE_ANGLES):
            best = np.full(len(rs), np.inf)
            arg = np.zeros(len(rs), int)
            for step in steps:
                src = idx - step
                ok = (src >= 0) & (src < len(rs))
                cand = np.full(len(rs), np.inf)
                cand[ok] = acc[src[ok]] + EDGE_STEP_COST * abs(step)
                better = cand < best
                best[better], arg[better] = cand[better], src[better]
            acc = best + cost[a]
            back[a] = arg
        path = np.empty(EDGE_ANGLES, int)
        path[-1] = int(np.argmin(acc))
        for a in range(EDGE_ANGLES - 1, 0, -1):
            path[a - 1] = back[a, path[a]]
        radii[k] = rs[path]
    # 3-D consistency: the radii of neighbouring slices pull each other (the ends see the ellipse's 1.0)
    radii = ndimage.gaussian_filter1d(radii, EDGE_SLICE_SIGMA, axis=0, mode="nearest")
    radii = ndimage.uniform_filter1d(radii, EDGE_ANGLE_SMOOTH, axis=1, mode="wrap")
    mask = np.zeros(volume.array.shape, bool)
    ny, nx = volume.array.shape[1:]
    for k in np.flatnonzero(valid):
        x0, chol, scale = ellipses[k]
        reach = np.linalg.solve(chol.T, np.eye(2)) * scale * EDGE_RADII[1]
        half = np.abs(reach).sum(axis=1) + 2
        i0, i1 = max(0, int(x0[0] - half[0])), min(nx, int(x0[0] + half[0]) + 2)
        j0, j1 = max(0, int(x0[1] - half[1])), min(ny, int(x0[1] + half[1]) + 2)
        if i1 <= i0 or j1 <= j0:
            continue
        jj, ii = np.mgrid[j0:j1, i0:i1]
        u = chol.T @ np.stack([ii.ravel() - x0[0], jj.ravel() - x0[1]])
        rho = np.hypot(u[0], u[1]) / scale
        ang = np.mod(np.arctan2(u[1], u[0]), 2.0 * np.pi)
        ray = np.rint(ang / (2.0 * np.pi) * EDGE_ANGLES).astype(int) % EDGE_ANGLES
        mask[k, j0:j1, i0:i1] = (rho <= radii[k][ray]).reshape(jj.shape)
    return mask


def segment_structure(volume: Volume, prompt: Prompt) -> np.ndarray:
    """One structure's mask (nz, ny, nx) on ``volume``'s grid from its prompt."""
    method = prompt.chosen_method
    if method == "box-edge":
        lo, hi = np.asarray(prompt.box_mm[0]), np.asarray(prompt.box_mm[1])
        _index_box(volume, lo, hi)  # a box outside the image is named as such
        return _edge_contours(volume, 0.5 * (lo + hi), 0.5 * (hi - lo))
    if method in ("box", "box-snake"):
        lo, hi = np.asarray(prompt.box_mm[0]), np.asarray(prompt.box_mm[1])
        box = _index_box(volume, lo, hi)
        r = _ellipsoid_radius(volume, 0.5 * (lo + hi), 0.5 * (hi - lo), box)
        sub = r <= 1.0 if method == "box" else _snake(volume.array[box], r, float(min(volume.spacing_mm[:2])))
    elif method == "seed":
        semi = np.asarray(TYPICAL_SEMI_AXES_MM.get(prompt.structure, (15.0, 15.0, 15.0)))
        c = np.asarray(prompt.seed_mm)
        box = _index_box(volume, c - semi, c + semi)
        sub = _ellipsoid_radius(volume, c, semi, box) <= 1.0
    else:  # grow
        return _grow(volume, prompt.seed_mm, prompt.max_radius_mm)
    mask = np.zeros(volume.array.shape, bool)
    mask[box] = sub
    return mask


def segment_semiauto(volume: Volume, prompts: list[Prompt]) -> SemiAutoResult:
    """Labels (project values) from the prompts; where two structures claim a voxel, the first prompt wins."""
    if not prompts:
        raise PromptError("no prompts: give at least one structure's box or seed")
    if not np.isfinite(np.asarray(volume.array, dtype=np.float32)).all():
        raise PromptError("the image holds NaN or infinite voxel values")
    t = time.perf_counter()
    labels = np.zeros(volume.array.shape, np.uint8)
    methods = {}
    for p in prompts:
        mask = segment_structure(volume, p)
        if not mask.any():
            raise PromptError(f"{p.structure}: its {p.chosen_method} prompt selects no voxel of the image")
        labels[mask & (labels == 0)] = VALUE_OF[p.structure]
        methods[p.structure] = p.chosen_method
    lv = volume.with_array(labels)
    vols = {name: float((labels == v).sum()) * volume.voxel_ml for v, name in STRUCTURES.items()}
    return SemiAutoResult(lv, vols, methods, time.perf_counter() - t, list(prompts))
