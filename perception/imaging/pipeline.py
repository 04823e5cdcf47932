"""The planning-image pipeline end to end: volume -> median -> labels -> surfaces."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

from perception.imaging.denoise import median_denoise
from perception.imaging.io import Volume
from perception.imaging.segmentation import Segmentation, segment
from perception.imaging.surfaces import OrganSurface, surfaces_from_labels

# the stages reported to a progress callback, in order (one call per stage)
STAGES = ("denoise", "segment", "prostate", "bladder", "rectum", "femur", "pubic_bone")


@dataclass
class PipelineResult:
    segmentation: Segmentation
    surfaces: list[OrganSurface]
    stage_s: dict[str, float] = field(default_factory=dict)  # wall time per stage, s


def process_volume(volume: Volume, imaging, on_stage: Callable[[str], None] | None = None) -> PipelineResult:
    """Run denoising, segmentation and meshing with the [perception.imaging] settings ``imaging``.

    ``on_stage(name)`` is called as each of :data:`STAGES` finishes.
    """
    times: dict[str, float] = {}
    t = time.perf_counter()
    denoised = volume.with_array(median_denoise(volume.array, imaging.median_size_vox, imaging.median_mode))
    times["denoise"] = time.perf_counter() - t
    if on_stage:
        on_stage("denoise")
    t = time.perf_counter()
    seg = segment(
        denoised, imaging.thresholds_au or None, imaging.opening_radius_vox, imaging.min_component_ml
    )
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
    return PipelineResult(seg, surfaces, times)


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
