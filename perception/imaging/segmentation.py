"""Region-based threshold segmentation of a T2-weighted pelvic volume.

Five intensity thresholds split the volume (the paper picks thresholds by
hand; ours come from config or from the valleys of the body's intensity
histogram):

    t0  background | body          (Otsu over the whole volume when automatic)
    t1  rectal gas | bone
    t2  bone       | soft tissue
    t3  soft tissue| prostate
    t4  prostate   | bladder urine

On an image the phantom did not make, rectal gas and cortical bone often
share one dark peak (noise lifts the gas above zero; bone is as dark), or
show none, so the peaks are named by their role rather than counted: soft
tissue is the tallest peak, the two most prominent above it are the prostate
and the urine, the two most prominent below it gas and bone (five classes),
or the one below it is the dark class both share (four classes; with no
peak below, or one, the dark class is at least what lies under the air |
tissue threshold inside the body).  With four classes, the dark class's components are told
apart by position and shape: lateral ones are femur, midline ones in front
of the prostate pubic bone, midline ones behind it rectum.

Regions then decide what a class is: the body is the largest bright component
with its holes filled slice by slice (so rectal gas inside counts as body);
each class is opened to cut the one-voxel partial-volume rims that form where
a bright organ meets darker tissue, its components are picked by size and
position (bones near the midline are pubic bone, lateral ones femur), and a
conditional dilation gives back the boundary the opening took.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage, signal

from perception.imaging import BLADDER, FEMUR, PROSTATE, PUBIC_BONE, RECTUM, STRUCTURES
from perception.imaging.io import Volume

log = logging.getLogger(__name__)

PUBIC_MIDLINE_MM = 35.0  # bone components whose centroid is this close to the body midline are pubic bone


class SegmentationError(ValueError):
    """The volume could not be segmented (e.g. no histogram valleys for automatic thresholds)."""


@dataclass(frozen=True)
class Segmentation:
    labels: Volume  # uint8 label map on the input grid
    thresholds_au: tuple[float, ...]
    volumes_ml: dict[str, float] = field(default_factory=dict)


def automatic_thresholds(
    array: np.ndarray, n_bins: int = 128, body: np.ndarray | None = None
) -> tuple[float, ...]:
    """Five thresholds (t0..t4, au) from the volume's histogram.

    t0 is Otsu's threshold of the whole volume (air against tissue); t1..t4
    are the deepest points between the five most prominent peaks of the
    smoothed log-histogram of the body (log, so that small organs count
    beside the large soft-tissue peak).
    """
    from skimage.filters import threshold_otsu

    t0 = float(threshold_otsu(array))
    if body is None:
        body = _body_mask(array, t0)
    values = array[body]
    if values.size < 1000:
        raise SegmentationError(
            f"body region has only {values.size} voxels above the Otsu threshold {t0:.1f}"
        )
    # headroom above the 99.9th percentile so that the brightest class (urine) keeps its whole peak
    top = 1.25 * float(np.percentile(values, 99.9))
    hist, edges = np.histogram(values, bins=n_bins, range=(0.0, top))
    logh = ndimage.gaussian_filter1d(np.log1p(hist.astype(float)), 1.0)
    peaks, props = signal.find_peaks(logh, prominence=0.3)
    centres = 0.5 * (edges[:-1] + edges[1:])
    best = _role_peaks(peaks, props["prominences"], logh)
    pairs = zip(best[:-1], best[1:], strict=True)
    valleys = [float(centres[a + int(np.argmin(logh[a : b + 1]))]) for a, b in pairs]
    if len(best) == 3:
        # no dark peak: gas and bone lie below the air | tissue threshold, inside the body only because
        # its holes were filled, so that threshold is the dark class's upper edge
        return (t0, t0, *valleys)
    if len(best) == 4:
        # one dark peak, maybe only the gas with bone a shoulder above it: whatever lies inside the body
        # below the air | tissue threshold is dark structure too
        return (t0, max(t0, valleys[0]), *valleys[1:])
    return (t0, *valleys)


def _role_peaks(peaks: np.ndarray, prominences: np.ndarray, logh: np.ndarray) -> np.ndarray:
    """The histogram peaks named by their role, in ascending intensity.

    Soft tissue is the tallest peak (it fills most of the pelvis); above it the two most
    prominent peaks are the prostate and the urine; below it the two most prominent are rectal
    gas and bone (five classes), or the one is the dark class both share (four).
    """
    found = f"found {peaks.size} intensity peaks inside the body"
    if peaks.size < 3:
        raise SegmentationError(
            f"automatic thresholds need at least 3 peaks (soft tissue, prostate, urine), {found}; "
            "set [perception.imaging] thresholds_au"
        )
    soft = int(peaks[np.argmax(logh[peaks])])
    above = sorted(((pr, p) for p, pr in zip(peaks, prominences, strict=True) if p > soft), reverse=True)
    below = sorted(((pr, p) for p, pr in zip(peaks, prominences, strict=True) if p < soft), reverse=True)
    if len(above) < 2:
        raise SegmentationError(
            f"automatic thresholds: {found}, but not two (prostate, urine) above the soft tissue; "
            "set [perception.imaging] thresholds_au"
        )
    return np.array(sorted([p for _pr, p in below[:2]] + [soft] + [p for _pr, p in above[:2]]))


def _body_mask(array: np.ndarray, t0: float) -> np.ndarray:
    fg = array > t0
    lab, n = ndimage.label(fg)
    if n == 0:
        return fg
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    body = lab == int(np.argmax(sizes))
    # fill per slice: the rectum is open at the top and bottom of the slab, so a 3-D fill would miss it
    for k in range(body.shape[0]):
        body[k] = ndimage.binary_fill_holes(body[k])
    return body


def _clean(mask: np.ndarray, radius: int) -> np.ndarray:
    if radius <= 0:
        return mask
    return ndimage.binary_opening(mask, structure=ndimage.generate_binary_structure(3, 1), iterations=radius)


def _restore(
    kept: np.ndarray,
    arr: np.ndarray,
    class_mask: np.ndarray,
    soft_level: float,
    box: tuple[slice, ...],
    radius: int,
) -> tuple[tuple[slice, ...], np.ndarray]:
    """Give back the boundary the opening and the class thresholds took (conditional dilation).

    A dark organ in soft tissue has a partial-volume rim whose values fall in
    the next class up (rectal gas 70 au, tissue 350 au: the rim at ~200 au is
    "bone"), so the class threshold puts the edge too far in.  The organ may
    grow, by ``radius`` + 1 voxels, into its own class and into voxels on its
    side of the midpoint between its median level and the soft-tissue level:
    the 50 % point of the edge.  Works in the component's bounding box grown
    by the same margin (a full-volume fill costs ~10x more); returns that box
    and the mask in it.
    """
    grow = radius + 1
    big = tuple(
        slice(max(0, b.start - grow), min(n, b.stop + grow)) for b, n in zip(box, kept.shape, strict=True)
    )
    sub = kept[big]
    level = float(np.median(arr[box][kept[box]]))
    edge = 0.5 * (level + soft_level)
    side = arr[big] < edge if level < soft_level else arr[big] > edge
    sub = ndimage.binary_dilation(sub, structure=ndimage.generate_binary_structure(3, 1), iterations=grow)
    sub &= class_mask[big] | side
    return big, ndimage.binary_fill_holes(sub)


def _components(mask: np.ndarray, min_voxels: int) -> list[tuple[np.ndarray, tuple[slice, ...], int]]:
    """Components of ``mask`` (largest first) as (mask, bounding box, voxel count)."""
    lab, n = ndimage.label(mask)
    if n == 0:
        return []
    sizes = np.bincount(lab.ravel())
    boxes = ndimage.find_objects(lab)
    out = []
    for i in np.argsort(sizes[1:])[::-1] + 1:
        if sizes[i] < min_voxels:
            break
        out.append((lab == i, boxes[i - 1], int(sizes[i])))
    return out


def segment(
    volume: Volume,
    thresholds_au: tuple[float, ...] | list[float] | None = None,
    opening_radius_vox: int = 1,
    min_component_ml: float = 0.5,
) -> Segmentation:
    """Label a (denoised) volume: 0 background, 1 prostate, 2 bladder, 3 rectum, 4 femur, 5 pubic bone.

    Parameters
    ----------
    volume : Volume
        Denoised intensities (nz, ny, nx).
    thresholds_au : 5 values or None
        t0 (body) then t1 < t2 < t3 < t4 (see module doc); None or empty = :func:`automatic_thresholds`.
    opening_radius_vox : int
        Opening iterations (6-connected structuring element) against partial-volume rims.
    min_component_ml : float
        Components smaller than this are noise.
    """
    arr = np.asarray(volume.array, dtype=np.float32)
    if not np.isfinite(arr).all():
        raise SegmentationError("volume holds NaN or infinite voxel values")
    if thresholds_au:
        t = tuple(float(v) for v in thresholds_au)
        if len(t) != 5 or t[0] <= 0 or any(b <= a for a, b in zip(t[1:], t[2:], strict=False)):
            raise SegmentationError(
                f"thresholds must be 5 values (au): a positive body threshold, then 4 ascending class "
                f"boundaries; got {list(t)}"
            )
        body = _body_mask(arr, t[0])
    else:
        from skimage.filters import threshold_otsu

        body = _body_mask(arr, float(threshold_otsu(arr)))
        t = automatic_thresholds(arr, body=body)
    log.info("thresholds (au): %s", ", ".join(f"{v:.1f}" for v in t))
    min_vox = max(1, int(round(min_component_ml / volume.voxel_ml)))
    r = int(opening_radius_vox)

    if len(t) == 4:  # gas and bone share the dark class: position and shape tell them apart
        return _segment_four(volume, arr, body, t, r, min_vox)
    classes = {
        RECTUM: body & (arr <= t[1]),
        "bone": body & (arr > t[1]) & (arr <= t[2]),
        PROSTATE: body & (arr > t[3]) & (arr <= t[4]),
        BLADDER: body & (arr > t[4]),
    }
    soft = body & (arr > t[2]) & (arr <= t[3])
    soft_level = float(np.median(arr[soft])) if soft.any() else 0.5 * (t[2] + t[3])
    labels = np.zeros(arr.shape, dtype=np.uint8)
    for value in (RECTUM, PROSTATE, BLADDER):
        comps = _components(_clean(classes[value], r), min_vox)
        if not comps:
            log.warning("no %s found", STRUCTURES[value])
            continue
        comp, box, _ = comps[0]
        _paint(labels, *_restore(comp, arr, classes[value] & body, soft_level, box, r), value)

    # bones: position decides; the body's midline is the centroid of the body mask
    mid_x = volume.index_to_physical(np.array(ndimage.center_of_mass(body))[None, ::-1])[0, 0]
    for comp, box, _size in _components(_clean(classes["bone"], r), min_vox):
        centroid_zyx = np.array(ndimage.center_of_mass(comp[box])) + [b.start for b in box]
        centroid_xyz = volume.index_to_physical(centroid_zyx[None, ::-1])[0]
        value = PUBIC_BONE if abs(centroid_xyz[0] - mid_x) < PUBIC_MIDLINE_MM else FEMUR
        _paint(labels, *_restore(comp, arr, classes["bone"] & body, soft_level, box, r), value)

    vols = {name: float((labels == v).sum()) * volume.voxel_ml for v, name in STRUCTURES.items()}
    return Segmentation(labels=volume.with_array(labels), thresholds_au=t, volumes_ml=vols)


def _centroid_mm(volume: Volume, comp: np.ndarray, box: tuple[slice, ...]) -> np.ndarray:
    centroid_zyx = np.array(ndimage.center_of_mass(comp[box])) + [b.start for b in box]
    return volume.index_to_physical(centroid_zyx[None, ::-1])[0]


def _segment_four(volume: Volume, arr, body, t, r: int, min_vox: int) -> Segmentation:
    """Four thresholds: prostate and bladder by intensity, the dark class split by position.

    Femur: dark components whose centroid is more than PUBIC_MIDLINE_MM from the body's midline.
    Of the midline ones, those in front of the prostate (anterior, -y in LPS) are pubic bone and
    those behind it rectum (gas lumen with the dark wall).  Where there is no prostate, the body's
    centre stands in for it.
    """
    dark = body & (arr <= t[1])
    classes = {PROSTATE: body & (arr > t[2]) & (arr <= t[3]), BLADDER: body & (arr > t[3])}
    soft = body & (arr > t[1]) & (arr <= t[2])
    soft_level = float(np.median(arr[soft])) if soft.any() else 0.5 * (t[1] + t[2])
    labels = np.zeros(arr.shape, dtype=np.uint8)
    centre = volume.index_to_physical(np.array(ndimage.center_of_mass(body))[None, ::-1])[0]
    anchor = centre
    for value in (PROSTATE, BLADDER):
        comps = _components(_clean(classes[value], r), min_vox)
        if not comps:
            log.warning("no %s found", STRUCTURES[value])
            continue
        comp, box, _ = comps[0]
        if value == PROSTATE:
            anchor = _centroid_mm(volume, comp, box)
        _paint(labels, *_restore(comp, arr, classes[value], soft_level, box, r), value)
    # patient axes in the image: LPS x (left) and y (posterior)
    for comp, box, _size in _components(_clean(dark, r), min_vox):
        c = _centroid_mm(volume, comp, box)
        if abs(c[0] - centre[0]) >= PUBIC_MIDLINE_MM:
            value = FEMUR
        else:
            value = RECTUM if c[1] > anchor[1] else PUBIC_BONE
        _paint(labels, *_restore(comp, arr, dark, soft_level, box, r), value)
    vols = {name: float((labels == v).sum()) * volume.voxel_ml for v, name in STRUCTURES.items()}
    return Segmentation(labels=volume.with_array(labels), thresholds_au=tuple(t), volumes_ml=vols)


def _paint(labels: np.ndarray, box: tuple[slice, ...], mask: np.ndarray, value: int) -> None:
    """Write ``value`` where ``mask`` (in ``box``) is set and no structure is yet (first come keeps it)."""
    sub = labels[box]
    sub[mask & (sub == 0)] = value


def dice(labels: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Dice coefficient per structure, 2|A and B| / (|A| + |B|); NaN where both are empty."""
    if labels.shape != truth.shape:
        raise ValueError(f"label maps differ in shape: {labels.shape} vs truth {truth.shape}")
    out = {}
    for v, name in STRUCTURES.items():
        a, b = labels == v, truth == v
        denom = int(a.sum()) + int(b.sum())
        out[name] = float(2.0 * np.logical_and(a, b).sum() / denom) if denom else float("nan")
    return out
