"""The planning-image pipeline end to end: volume -> median -> labels -> surfaces."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from perception.imaging.denoise import median_denoise
from perception.imaging.io import Volume
from perception.imaging.segmentation import Segmentation, SegmentationError, segment
from perception.imaging.surfaces import OrganSurface, surfaces_from_labels
from rtctl.protocol.extras import require_extra

log = logging.getLogger(__name__)

# the stages reported to a progress callback, in order (one call per stage)
STAGES = ("denoise", "segment", "prostate", "bladder", "rectum", "femur", "pubic_bone")


@dataclass
class PipelineResult:
    segmentation: Segmentation
    surfaces: list[OrganSurface]
    stage_s: dict[str, float] = field(default_factory=dict)  # wall time per stage, s
    bias_corrected: bool = False  # N4 ran before the thresholds


def process_volume(volume: Volume, imaging, on_stage: Callable[[str], None] | None = None) -> PipelineResult:
    """Run denoising, segmentation and meshing with the [perception.imaging] settings ``imaging``.

    ``on_stage(name)`` is called as each of :data:`STAGES` finishes.
    """
    require_extra("the imaging pipeline", "imaging")
    times: dict[str, float] = {}
    t = time.perf_counter()
    denoised = volume.with_array(median_denoise(volume.array, imaging.median_size_vox, imaging.median_mode))
    mode = imaging.bias_correction
    if mode == "n4":
        denoised = _n4(denoised, times)
    times["denoise"] = time.perf_counter() - t
    if on_stage:
        on_stage("denoise")
    t = time.perf_counter()

    def run_segment(image: Volume) -> Segmentation:
        return segment(
            image, imaging.thresholds_au or None, imaging.opening_radius_vox, imaging.min_component_ml
        )

    try:
        seg = run_segment(denoised)
    except SegmentationError as exc:
        # a smeared histogram is what a coil's gain field does: correct it once and look again
        if mode != "auto" or imaging.thresholds_au:
            raise
        log.info("automatic thresholds failed (%s); retrying after N4 bias correction", exc)
        mode = "n4"
        seg = run_segment(_n4(denoised, times))
    times["segment"] = time.perf_counter() - t
    if on_stage:
        on_stage("segment")
    t = time.perf_counter()
    surfaces = surfaces_from_labels(
        seg.labels,
        on_structure=on_stage,
        smoothing_iterations=imaging.smoothing_iterations,
        taubin_lambda=imaging.taubin_lambda,
        taubin_mu=imaging.taubin_mu,
        max_faces=imaging.max_faces_per_structure,
    )
    times["surfaces"] = time.perf_counter() - t
    return PipelineResult(seg, surfaces, times, bias_corrected=mode == "n4")


def _n4(volume: Volume, times: dict[str, float]) -> Volume:
    from perception.imaging.bias import n4_correct

    t = time.perf_counter()
    corrected, _field = n4_correct(volume)
    times["n4"] = time.perf_counter() - t
    return corrected


def surfaces_of_labels(labels: Volume, imaging, on_stage: Callable[[str], None] | None = None):
    """Meshes of a label map that came from elsewhere (import, semi-automatic), same settings as above."""
    return surfaces_from_labels(
        labels,
        on_structure=on_stage,
        smoothing_iterations=imaging.smoothing_iterations,
        taubin_lambda=imaging.taubin_lambda,
        taubin_mu=imaging.taubin_mu,
        max_faces=imaging.max_faces_per_structure,
    )
