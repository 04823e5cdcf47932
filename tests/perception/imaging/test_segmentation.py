"""Phantom, median denoising and threshold segmentation against the phantom's truth."""

from __future__ import annotations

import numpy as np
import pytest

from perception.imaging import STRUCTURES
from perception.imaging.denoise import median_denoise
from perception.imaging.phantom import IMPULSE_HIGH_AU, make_phantom
from perception.imaging.segmentation import SegmentationError, automatic_thresholds, dice, segment

MIN_DICE_COARSE = 0.90  # 2 mm in-plane voxels: boundary voxels weigh more than on the 1.25 mm phantom


@pytest.fixture(scope="module")
def coarse():
    # 160 x 160 px at 2 mm covers the same 320 mm field as the benchmark's 256 x 256 at 1.25 mm
    return make_phantom(rows=160, columns=160, slices=40, pixel_mm=2.0, slice_mm=2.25, seed=3)


def test_phantom_grid_defaults_match_the_paper_series():
    labels_only = make_phantom(
        rows=64, columns=64, slices=60, pixel_mm=5.0, noise_sigma_au=0, salt_pepper_fraction=0
    )
    assert labels_only.image.array.shape == (60, 64, 64)
    assert labels_only.image.spacing_mm[2] == pytest.approx(1.5)
    assert set(np.unique(labels_only.labels.array)) == {0, 1, 2, 3, 4, 5}


def test_phantom_organ_volumes_are_anatomical(coarse):
    ml = {
        name: float((coarse.labels.array == v).sum()) * coarse.labels.voxel_ml
        for v, name in STRUCTURES.items()
    }
    assert 20.0 < ml["prostate"] < 40.0  # adult prostate, ml
    assert 40.0 < ml["bladder"] < 150.0
    # the volume is centred on the prostate (plan frame origin near the gland)
    idx = np.argwhere(coarse.labels.array == 1).mean(axis=0)[::-1]
    centre = coarse.labels.index_to_physical(idx[None])[0]
    assert np.linalg.norm(centre - np.array([0.0, 0.0, -10.0])) < 3.0  # mm


def test_phantom_has_salt_and_pepper_at_the_configured_rate():
    ph = make_phantom(rows=64, columns=64, slices=16, pixel_mm=5.0, salt_pepper_fraction=0.05, seed=1)
    salt = np.mean(ph.image.array == np.float32(IMPULSE_HIGH_AU))
    assert salt == pytest.approx(0.025, abs=0.005)  # half of the impulses are salt


def test_median_removes_impulses_and_keeps_edges():
    rng = np.random.default_rng(0)
    clean = np.zeros((4, 40, 40), np.float32)
    clean[:, :, 20:] = 100.0  # a vertical edge
    noisy = clean.copy()
    hit = rng.random(clean.shape) < 0.03
    noisy[hit] = 1000.0
    for mode in ("slice", "3d"):
        assert np.array_equal(median_denoise(clean, 3, mode), clean), mode  # an edge survives a median
        out = median_denoise(noisy, 3, mode)
        assert out.max() <= 100.0, mode  # no impulse survives
        assert np.mean(out != clean) < 0.005, mode  # only where impulses crowd the edge
    with pytest.raises(ValueError, match="odd"):
        median_denoise(noisy, 4)
    with pytest.raises(ValueError, match="mode"):
        median_denoise(noisy, 3, "2.5d")


def test_automatic_segmentation_matches_truth(coarse):
    den = coarse.image.with_array(median_denoise(coarse.image.array))
    seg = segment(den)
    assert seg.labels.array.shape == coarse.labels.array.shape
    assert seg.labels.array.dtype == np.uint8
    scores = dice(seg.labels.array, coarse.labels.array)
    for name, d in scores.items():
        assert d >= MIN_DICE_COARSE, (name, d)


def test_configured_thresholds_are_used_and_validated(coarse):
    den = coarse.image.with_array(median_denoise(coarse.image.array))
    auto = automatic_thresholds(den.array)
    assert list(auto[1:]) == sorted(auto[1:])
    assert 0.0 < auto[0]
    seg = segment(den, thresholds_au=[100.0, 120.0, 260.0, 480.0, 800.0])
    assert seg.thresholds_au == (100.0, 120.0, 260.0, 480.0, 800.0)
    assert dice(seg.labels.array, coarse.labels.array)["bladder"] >= MIN_DICE_COARSE
    with pytest.raises(SegmentationError, match="ascending"):
        segment(den, thresholds_au=[100.0, 120.0, 110.0, 480.0, 800.0])
    with pytest.raises(SegmentationError, match="NaN"):
        bad = den.array.copy()
        bad[0, 0, 0] = np.nan
        segment(den.with_array(bad))


def test_automatic_thresholds_fail_clearly_on_a_featureless_volume():
    flat = np.full((8, 32, 32), 300.0, np.float32)
    flat[:, :4] = 0.0
    with pytest.raises(SegmentationError, match="thresholds_au"):
        automatic_thresholds(flat + np.random.default_rng(0).normal(0, 1, flat.shape).astype(np.float32))


def test_dice_is_one_for_identical_maps_and_nan_when_absent(coarse):
    d = dice(coarse.labels.array, coarse.labels.array)
    assert all(v == 1.0 for v in d.values())
    empty = np.zeros_like(coarse.labels.array)
    assert np.isnan(dice(empty, empty)["prostate"])
    with pytest.raises(ValueError, match="shape"):
        dice(empty, empty[:-1])


# a pelvis from another program (perception.imaging.phantom.make_foreign_pelvis), at a small grid
FOREIGN_SMALL = dict(rows=120, columns=120, slices=30, pixel_mm=2.5, slice_mm=4.0)


def test_automatic_path_on_a_pelvis_it_did_not_generate():
    """Other intensities and noise, a different gain field, femur and pubic bone of one intensity and
    rectal gas in the same dark peak: the five structures come out by role and position."""
    from perception.imaging.phantom import make_foreign_pelvis
    from perception.imaging.pipeline import process_volume
    from perception.settings import ImagingSettings

    ph = make_foreign_pelvis(**FOREIGN_SMALL, bias_strength=0.3)
    res = process_volume(ph.image, ImagingSettings(bias_correction="none"))
    assert len(res.segmentation.thresholds_au) == 4  # the four-class path
    scores = dice(res.segmentation.labels.array, ph.labels.array)
    assert all(v >= 0.85 for v in scores.values()), scores


def test_strong_gain_field_needs_n4_and_auto_mode_applies_it():
    from perception.imaging.phantom import make_foreign_pelvis
    from perception.imaging.pipeline import process_volume
    from perception.settings import ImagingSettings

    ph = make_foreign_pelvis(**FOREIGN_SMALL, bias_strength=0.6)
    with pytest.raises(SegmentationError, match="peaks"):
        process_volume(ph.image, ImagingSettings(bias_correction="none"))
    res = process_volume(ph.image, ImagingSettings(bias_correction="auto"))
    assert res.bias_corrected and "n4" in res.stage_s
    scores = dice(res.segmentation.labels.array, ph.labels.array)
    assert all(v >= 0.9 for v in scores.values()), scores
