"""Importing segmentations: label maps, Slicer seg.nrrd, colour tables, DICOM-SEG, RTSTRUCT; geometry."""

from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk
from dicom_fixtures import ring_contours, write_rtstruct, write_seg  # a module beside this test
from scipy.spatial.transform import Rotation

from perception.imaging import BLADDER, FEMUR, PROSTATE, RECTUM
from perception.imaging.importing import (
    GeometryMismatch,
    SegmentationImportError,
    check_same_grid,
    import_segmentation,
    parse_label_table,
    read_colour_table,
)
from perception.imaging.io import Volume, write_volume
from perception.imaging.surfaces import label_boundary_mesh, surface_distances_mm, surfaces_from_labels

# oblique like a real prostate T2 (tilted 18 degrees about x), anisotropic slices
SPACING = (0.8, 0.8, 3.0)
ORIGIN = (-40.0, -35.0, -20.0)
DIRECTION = Rotation.from_euler("x", 18.5, degrees=True).as_matrix()
SHAPE = (14, 90, 100)  # z, y, x


def _image() -> Volume:
    rng = np.random.default_rng(3)
    return Volume(rng.normal(300, 30, SHAPE).astype(np.float32), SPACING, ORIGIN, DIRECTION)


def _ellipsoid(image: Volume, centre_mm, semi_mm) -> np.ndarray:
    nz, ny, nx = image.array.shape
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    p = image.index_to_physical(np.stack([i, j, k], -1).reshape(-1, 3)).reshape(nz, ny, nx, 3)
    return (((p - np.asarray(centre_mm)) / np.asarray(semi_mm)) ** 2).sum(-1) <= 1.0


def _two_structures(image: Volume) -> tuple[np.ndarray, np.ndarray]:
    gland = _ellipsoid(image, (0.0, 0.0, 0.0), (20.0, 15.0, 14.0))
    bladder = _ellipsoid(image, (0.0, -5.0, 22.0), (18.0, 14.0, 9.0)) & ~gland
    return gland, bladder


def _sitk(arr, spacing=SPACING, origin=ORIGIN, direction=DIRECTION):
    img = sitk.GetImageFromArray(arr)
    img.SetSpacing(spacing)
    img.SetOrigin(origin)
    img.SetDirection(tuple(np.asarray(direction).ravel()))
    return img


def _dice(a: np.ndarray, b: np.ndarray) -> float:
    return float(2 * (a & b).sum() / (a.sum() + b.sum()))


def test_label_map_round_trips_to_meshes_within_one_voxel(tmp_path):
    """NIfTI labels -> import -> meshes: every mesh point within one voxel of the label's boundary."""
    image = _image()
    gland, bladder = _two_structures(image)
    arr = np.zeros(SHAPE, np.uint8)
    arr[gland], arr[bladder] = 7, 9
    path = tmp_path / "labels.nii.gz"
    sitk.WriteImage(_sitk(arr), str(path))
    imp = import_segmentation(path, image, {7: "Prostate", 9: "Urinary_Bladder"})
    assert imp.source_format == "label map"
    assert imp.mapped == {"Prostate": "prostate", "Urinary_Bladder": "bladder"}
    np.testing.assert_array_equal(imp.labels.array == PROSTATE, gland)
    np.testing.assert_array_equal(imp.labels.array == BLADDER, bladder)
    assert imp.volumes_ml["prostate"] == pytest.approx(gland.sum() * np.prod(SPACING) / 1000)

    surfaces = {s.name: s for s in surfaces_from_labels(imp.labels, max_faces=20000)}
    assert set(surfaces) == {"prostate", "bladder"}
    voxel_mm = max(SPACING)
    for name, mask in (("prostate", gland), ("bladder", bladder)):
        # the label's own boundary: unsmoothed marching cubes of the mask, in patient mm
        d1, d2 = surface_distances_mm(
            *label_boundary_mesh(mask, image),
            surfaces[name].vertices_mm,
            surfaces[name].faces,
            samples_per_mm2=5,
        )
        assert max(d1.max(), d2.max()) <= voxel_mm, (name, d1.max(), d2.max())
        # and the distance measure sees a real offset: the boundary against itself moved by 2 voxels
        v, f = label_boundary_mesh(mask, image)
        d_off, _ = surface_distances_mm(
            v, f, v + 2 * voxel_mm * np.asarray(DIRECTION)[:, 2], f, samples_per_mm2=5
        )
        assert d_off.max() > voxel_mm
        assert surfaces[name].watertight


def test_slicer_seg_nrrd_cropped_extent_is_pasted_at_its_offset(tmp_path):
    image = _image()
    gland, bladder = _two_structures(image)
    arr = np.zeros(SHAPE, np.uint8)
    arr[gland], arr[bladder] = 1, 2
    idx = np.argwhere(arr > 0)  # Slicer crops a segmentation to its extent
    (z0, y0, x0), (z1, y1, x1) = idx.min(axis=0), idx.max(axis=0) + 1
    assert (z0, y0, x0) != (0, 0, 0)
    crop = arr[z0:z1, y0:y1, x0:x1]
    origin = image.index_to_physical(np.array([[x0, y0, z0]], float))[0]
    img = _sitk(crop, origin=tuple(origin))
    for key, value in {
        "Segment0_Name": "prostate", "Segment0_LabelValue": "1", "Segment0_Layer": "0",
        "Segment1_Name": "Bladder", "Segment1_LabelValue": "2", "Segment1_Layer": "0",
    }.items():  # fmt: skip
        img.SetMetaData(key, value)
    path = tmp_path / "Segmentation.seg.nrrd"
    sitk.WriteImage(img, str(path))
    imp = import_segmentation(path, image)
    assert imp.source_format == "slicer seg.nrrd"
    np.testing.assert_array_equal(imp.labels.array == PROSTATE, gland)
    np.testing.assert_array_equal(imp.labels.array == BLADDER, bladder)


def test_colour_table_and_config_table_and_skipped_names(tmp_path):
    image = _image()
    gland, bladder = _two_structures(image)
    arr = np.zeros(SHAPE, np.uint8)
    arr[gland], arr[bladder] = 3, 4
    path = tmp_path / "labels.nrrd"
    sitk.WriteImage(_sitk(arr), str(path))
    ctbl = tmp_path / "labels.ctbl"
    ctbl.write_text(
        "# Slicer colour table\n0 Background 0 0 0 0\n3 Prostate 200 100 90 255\n4 PTV 0 0 255 255\n"
    )
    imp = import_segmentation(path, image, read_colour_table(ctbl))
    assert imp.mapped == {"Prostate": "prostate"} and imp.skipped == ["PTV"]
    assert not (imp.labels.array == BLADDER).any()
    imp = import_segmentation(path, image, parse_label_table({"3": "prostate", "4": "bladder"}))
    np.testing.assert_array_equal(imp.labels.array == BLADDER, bladder)
    with pytest.raises(SegmentationImportError, match="none of its structures"):
        import_segmentation(path, image, {3: "PTV", 4: "CTV_boost"})
    with pytest.raises(SegmentationImportError, match="not a whole number"):
        parse_label_table({"one": "prostate"})
    bad = tmp_path / "bad.ctbl"
    bad.write_text("x Prostate 1 2 3 4\n")
    with pytest.raises(SegmentationImportError, match="bad.ctbl:1"):
        read_colour_table(bad)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"spacing": (0.8, 0.8, 2.5)}, "spacing"),
        ({"origin": (ORIGIN[0] + 0.3, ORIGIN[1], ORIGIN[2])}, "off the image's voxel lattice"),
        ({"direction": Rotation.from_euler("x", 16.0, degrees=True).as_matrix()}, "direction differs"),
    ],
)
def test_label_map_geometry_mismatch_names_what_differs(tmp_path, change, message):
    image = _image()
    gland, _ = _two_structures(image)
    kw = {"spacing": SPACING, "origin": ORIGIN, "direction": DIRECTION, **change}
    path = tmp_path / "labels.nii.gz"
    sitk.WriteImage(_sitk(gland.astype(np.uint8), **kw), str(path))
    with pytest.raises(GeometryMismatch, match=message):
        import_segmentation(path, image)


def test_check_same_grid_names_size_and_shift():
    image = _image()
    with pytest.raises(GeometryMismatch, match="size"):
        check_same_grid(Volume(np.zeros((3, 4, 5), np.uint8), SPACING, ORIGIN, DIRECTION), image)
    shifted = image.index_to_physical(np.array([[2.0, 0.0, 0.0]]))[0]
    with pytest.raises(GeometryMismatch, match=r"shifted by \(2, 0, 0\)"):
        check_same_grid(Volume(np.zeros(SHAPE, np.uint8), SPACING, tuple(shifted), DIRECTION), image)
    check_same_grid(image.with_array(np.zeros(SHAPE, np.uint8)), image)


def test_dicom_seg_frames_land_on_their_slices(tmp_path):
    image = _image()
    gland, bladder = _two_structures(image)
    path = write_seg(tmp_path / "seg.dcm", image, {"Prostate": gland, "Bladder": bladder, "Urethra": gland})
    imp = import_segmentation(path, image)
    assert imp.source_format == "DICOM-SEG" and imp.skipped == ["Urethra"]
    np.testing.assert_array_equal(imp.labels.array == PROSTATE, gland)
    np.testing.assert_array_equal(imp.labels.array == BLADDER, bladder)


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"orientation": np.array([1.0, 0, 0, 0, 1.0, 0])}, "column .y. direction"),
        ({"pixel_spacing_xy": (0.9, 0.8)}, "pixel spacing"),
        ({"position_shift_mm": np.array([0.0, 0.0, 1.2])}, "not on an image slice"),
    ],
)
def test_dicom_seg_geometry_mismatch(tmp_path, kw, message):
    image = _image()
    gland, _ = _two_structures(image)
    path = write_seg(tmp_path / "seg.dcm", image, {"Prostate": gland}, **kw)
    with pytest.raises(GeometryMismatch, match=message):
        import_segmentation(path, image)


def test_rtstruct_contours_are_rasterised_on_the_image_grid(tmp_path):
    image = _image()
    gland, bladder = _two_structures(image)
    # a hollow structure: the inner contour is a hole (even-odd rule)
    rectum = _ellipsoid(image, (0.0, 25.0, 0.0), (9.0, 7.0, 15.0)) & ~_ellipsoid(
        image, (0.0, 25.0, 0.0), (4.0, 3.0, 15.0)
    )
    rectum &= ~gland
    path = write_rtstruct(
        tmp_path / "rtstruct.dcm",
        {
            "PROSTATE": ring_contours(image, gland),
            "Bladder": ring_contours(image, bladder),
            "Rectum": ring_contours(image, rectum),
            "Femur_L": [],
            "PTV_70": ring_contours(image, gland),
        },
    )
    imp = import_segmentation(path, image)
    assert imp.source_format == "RTSTRUCT"
    assert imp.skipped == ["PTV_70"] and "Femur_L" not in imp.mapped
    for value, mask in ((PROSTATE, gland), (BLADDER, bladder), (RECTUM, rectum)):
        assert _dice(imp.labels.array == value, mask) >= 0.98, value
    assert not (imp.labels.array == FEMUR).any()
    # the rectum's lumen stays empty
    lumen = _ellipsoid(image, (0.0, 25.0, 0.0), (3.0, 2.0, 10.0))
    assert not (imp.labels.array[lumen] == RECTUM).any()


def test_rtstruct_contour_between_slices_is_refused(tmp_path):
    image = _image()
    gland, _ = _two_structures(image)
    cs = ring_contours(image, gland)
    normal = np.asarray(DIRECTION)[:, 2]
    moved = [(k, pts + 1.0 * normal) for k, pts in cs]  # 1 mm off its 3 mm slice
    path = write_rtstruct(tmp_path / "rtstruct.dcm", {"Prostate": moved})
    with pytest.raises(GeometryMismatch, match="off the nearest image slice"):
        import_segmentation(path, image)
    tilt = Rotation.from_euler("y", 20, degrees=True).as_matrix()
    centre = np.mean(cs[len(cs) // 2][1], axis=0)
    tilted = [(k, (pts - centre) @ tilt.T + centre) for k, pts in cs[len(cs) // 2 : len(cs) // 2 + 1]]
    path = write_rtstruct(tmp_path / "tilted.dcm", {"Prostate": tilted})
    with pytest.raises(GeometryMismatch, match="tilted"):
        import_segmentation(path, image)


def test_bad_files_are_refused_with_their_name(tmp_path):
    image = _image()
    junk = tmp_path / "junk.dcm"
    junk.write_bytes(b"not dicom at all")
    with pytest.raises(SegmentationImportError, match="junk.dcm"):
        import_segmentation(junk, image)
    with pytest.raises(SegmentationImportError, match="no such file"):
        import_segmentation(tmp_path / "missing.nii.gz", image)
    corrupt = tmp_path / "corrupt.nii.gz"
    corrupt.write_bytes(b"\x1f\x8b garbage")
    with pytest.raises(SegmentationImportError, match="corrupt.nii.gz"):
        import_segmentation(corrupt, image)
    write_volume(image, tmp_path / "float.nii.gz")
    with pytest.raises(SegmentationImportError, match="whole numbers"):
        import_segmentation(tmp_path / "float.nii.gz", image)
