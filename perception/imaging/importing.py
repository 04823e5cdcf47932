"""Import segmentations drawn elsewhere onto the planning image's grid.

What a brachytherapy team has are contours from its planning system or from
3D Slicer, not thresholds.  Three carriers are read:

* label maps (NIfTI / NRRD / MetaImage), as Slicer's "export to label map"
  or ``rtctl images --labels-out`` write them; the label -> structure table
  comes from a Slicer ``.seg.nrrd`` header (``SegmentN_Name`` /
  ``SegmentN_LabelValue``), a Slicer colour table file (``value name r g b a``
  per line), the config's ``label_structures``, or else the project's own
  values (1 prostate, 2 bladder, 3 rectum, 4 femur, 5 pubic bone);
* DICOM-SEG (binary or fractional), placed frame by frame from each frame's
  ImagePositionPatient;
* DICOM RTSTRUCT, whose closed planar contours (patient mm) are rasterised
  onto the image's slices with the image's geometry (even-odd rule, so an
  inner contour is a hole).

The geometry is checked against the image: the same spacing and direction,
and an origin on the image's lattice (a Slicer segmentation cropped to its
extent is pasted at its offset).  A mismatch is a :class:`GeometryMismatch`
naming what differs and by how much.  Structure names map through
:mod:`perception.imaging.structures`; the rest are skipped and reported.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from perception.imaging import STRUCTURES
from perception.imaging.io import SUFFIXES, ImageError, Volume
from perception.imaging.structures import VALUE_OF, canonical_structure

log = logging.getLogger(__name__)

SPACING_RTOL = 1e-3  # relative: NIfTI stores float32 spacing
DIRECTION_ATOL = 1e-3  # cosines; ~0.06 degrees
LATTICE_ATOL_VOX = 0.05  # an origin this close to a whole voxel shift is on the lattice
CONTOUR_PLANE_ATOL_VOX = 0.1  # contour points this far (in slices) from a slice centre are off-plane

SEG_SOP_CLASS = "1.2.840.10008.5.1.4.1.1.66.4"
RTSTRUCT_SOP_CLASS = "1.2.840.10008.5.1.4.1.1.481.3"


class SegmentationImportError(ValueError):
    """A segmentation file that cannot be used (unreadable, unknown format, no known structure)."""


class GeometryMismatch(SegmentationImportError):
    """The segmentation's grid does not lie on the image's grid; the message says what differs."""


@dataclass(frozen=True)
class ImportedSegmentation:
    """Labels on the image grid with the project's values, and what became of each source structure."""

    labels: Volume
    source_format: str  # "label map", "slicer seg.nrrd", "DICOM-SEG", "RTSTRUCT"
    mapped: dict[str, str] = field(default_factory=dict)  # source name -> project structure
    skipped: list[str] = field(default_factory=list)  # source names with no project structure

    @property
    def volumes_ml(self) -> dict[str, float]:
        return {
            name: float((self.labels.array == v).sum()) * self.labels.voxel_ml
            for v, name in STRUCTURES.items()
        }


# ------------------------------------------------------------------ geometry
def _lattice_offset(
    spacing_mm, origin_mm, direction, size_xyz, image: Volume, what: str
) -> tuple[int, int, int]:
    """Whole-voxel offset (x, y, z) of a grid on ``image``'s lattice; raises GeometryMismatch otherwise."""
    sp, isp = np.asarray(spacing_mm, float), np.asarray(image.spacing_mm, float)
    if not np.allclose(sp, isp, rtol=SPACING_RTOL, atol=0.0):
        raise GeometryMismatch(
            f"{what}: spacing {np.round(sp, 4).tolist()} mm differs from the image's "
            f"{np.round(isp, 4).tolist()} mm"
        )
    d, idir = np.asarray(direction, float).reshape(3, 3), np.asarray(image.direction, float)
    if not np.allclose(d, idir, atol=DIRECTION_ATOL):
        angle = np.degrees(np.arccos(np.clip((np.trace(d.T @ idir) - 1.0) / 2.0, -1.0, 1.0)))
        raise GeometryMismatch(
            f"{what}: direction differs from the image's by {angle:.2f} degrees "
            f"(segmentation {np.round(d, 4).tolist()}, image {np.round(idir, 4).tolist()})"
        )
    shift = (idir.T @ (np.asarray(origin_mm, float) - np.asarray(image.origin_mm, float))) / isp
    whole = np.round(shift)
    if np.any(np.abs(shift - whole) > LATTICE_ATOL_VOX):
        off_mm = (shift - whole) * isp
        raise GeometryMismatch(
            f"{what}: origin {np.round(origin_mm, 3).tolist()} mm is off the image's voxel lattice by "
            f"{np.round(off_mm, 3).tolist()} mm (x, y, z; image origin "
            f"{np.round(image.origin_mm, 3).tolist()})"
        )
    off = tuple(int(v) for v in whole)
    nx, ny, nz = image.array.shape[::-1]
    if any(o + s <= 0 or o >= n for o, s, n in zip(off, size_xyz, (nx, ny, nz), strict=True)):
        raise GeometryMismatch(
            f"{what}: grid of {tuple(size_xyz)} voxels at offset {off} (x, y, z) lies outside the image's "
            f"{(nx, ny, nz)} voxels"
        )
    return off


def _paste(src_zyx: np.ndarray, off_xyz: tuple[int, int, int], shape_zyx: tuple, what: str) -> np.ndarray:
    """``src`` placed at the whole-voxel offset in a zero array of ``shape``; refuses labels cut off."""
    out = np.zeros(shape_zyx, dtype=src_zyx.dtype)
    off = off_xyz[::-1]
    dst = tuple(
        slice(max(0, o), min(n, o + s)) for o, s, n in zip(off, src_zyx.shape, shape_zyx, strict=True)
    )
    srcs = tuple(slice(d.start - o, d.stop - o) for d, o in zip(dst, off, strict=True))
    inside = src_zyx[srcs]
    if np.count_nonzero(inside) != np.count_nonzero(src_zyx):
        raise GeometryMismatch(
            f"{what}: {np.count_nonzero(src_zyx) - np.count_nonzero(inside)} labelled voxels lie outside "
            "the image's grid"
        )
    out[dst] = inside
    return out


def check_same_grid(labels: Volume, image: Volume, what: str = "labels") -> None:
    """Raise :class:`GeometryMismatch` unless ``labels`` is on exactly ``image``'s grid."""
    if labels.array.shape != image.array.shape:
        raise GeometryMismatch(
            f"{what}: size {labels.array.shape[::-1]} voxels (x, y, z) differs from the image's "
            f"{image.array.shape[::-1]}"
        )
    off = _lattice_offset(
        labels.spacing_mm, labels.origin_mm, labels.direction, labels.array.shape[::-1], image, what
    )
    if off != (0, 0, 0):
        raise GeometryMismatch(f"{what}: origin is shifted by {off} voxels (x, y, z) from the image's")


# ------------------------------------------------------------------ label tables
def read_colour_table(path: str | Path) -> dict[int, str]:
    """A 3D Slicer colour table (``.ctbl`` / ``.txt``: ``value name r g b a`` per line, # comments)."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise SegmentationImportError(f"{path}: cannot read the colour table ({exc})") from None
    table: dict[int, str] = {}
    for n, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            value = int(parts[0])
        except ValueError:
            raise SegmentationImportError(
                f"{path}:{n}: a colour table line starts with a label value, got {parts[0]!r}"
            ) from None
        if len(parts) < 2:
            raise SegmentationImportError(f"{path}:{n}: label {value} has no name")
        if value != 0:  # Slicer lists the background as label 0
            table[value] = parts[1]
    if not table:
        raise SegmentationImportError(f"{path}: the colour table lists no labels")
    return table


def _remap(
    arr: np.ndarray, table: dict[int, str], what: str, warn_empty: bool = True
) -> tuple[np.ndarray, dict[str, str], list[str]]:
    """Source label values -> project values by name; returns labels, mapped names, skipped names.

    Only structures with voxels count as mapped; ``warn_empty`` logs the table's entries that have none.
    """
    out = np.zeros(arr.shape, dtype=np.uint8)
    mapped, skipped = {}, []
    present = set(np.unique(arr).tolist()) - {0}
    for value, name in sorted(table.items()):
        structure = canonical_structure(name)
        if structure is None:
            skipped.append(name)
            continue
        if value not in present:
            if warn_empty:
                log.warning("%s: %s (label %d) has no voxels", what, name, value)
            continue
        mapped[name] = structure
        dst = out[arr == value]
        out[arr == value] = np.where(dst == 0, VALUE_OF[structure], dst)
    unknown = sorted(present - set(table))
    if unknown:
        log.warning("%s: label values %s are not in the label table; ignored", what, unknown)
    if not mapped:
        raise SegmentationImportError(
            f"{what}: none of its structures with voxels ({', '.join(map(str, table.values())) or 'none'}) "
            f"is one of {', '.join(STRUCTURES.values())} (perception/imaging/structures.py lists the names "
            "understood)"
        )
    return out, mapped, skipped


def _slicer_segments(reader) -> dict[int, str] | None:
    """Label value -> segment name from a Slicer .seg.nrrd header, or None if it is not one."""
    keys = set(reader.GetMetaDataKeys())
    names = {}
    layers = set()
    for key in keys:
        m = re.fullmatch(r"Segment(\d+)_Name", key)
        if not m:
            continue
        i = m.group(1)
        value_key, layer_key = f"Segment{i}_LabelValue", f"Segment{i}_Layer"
        value = int(reader.GetMetaData(value_key)) if value_key in keys else int(i) + 1
        layers.add(reader.GetMetaData(layer_key) if layer_key in keys else "0")
        names[value] = reader.GetMetaData(key)
    if not names:
        return None
    if len(layers) > 1:
        raise SegmentationImportError(
            f"segmentation has {len(layers)} layers (overlapping segments); export it from Slicer as a "
            "label map, or collapse it to one layer"
        )
    return names


def import_label_map(
    path: str | Path, image: Volume, table: dict[int, str] | None = None
) -> ImportedSegmentation:
    """Read a label map and place it on ``image``'s grid.

    ``table`` (label value -> name) wins over a Slicer header; without either,
    the values are the project's own (1..5).
    """
    import SimpleITK as sitk

    path = Path(path)
    what = str(path)
    reader = sitk.ImageFileReader()
    reader.SetFileName(str(path))
    try:
        reader.ReadImageInformation()
        img = reader.Execute()
    except RuntimeError as exc:
        last = str(exc).strip().splitlines()[-1] if str(exc).strip() else "unreadable"
        raise SegmentationImportError(f"{path}: cannot read the label map ({last})") from None
    if img.GetDimension() != 3 or img.GetNumberOfComponentsPerPixel() != 1:
        raise SegmentationImportError(
            f"{path}: a label map must be a 3-D scalar image, got {img.GetDimension()}-D with "
            f"{img.GetNumberOfComponentsPerPixel()} components (a multi-layer Slicer segmentation?)"
        )
    pixel = sitk.GetArrayFromImage(img)
    if not np.issubdtype(pixel.dtype, np.integer):
        if not np.all(np.isfinite(pixel)) or not np.all(pixel == np.round(pixel)):
            raise SegmentationImportError(
                f"{path}: label values must be whole numbers ({pixel.dtype} voxels)"
            )
        pixel = pixel.astype(np.int64)
    slicer = _slicer_segments(reader)
    fmt = "slicer seg.nrrd" if slicer else "label map"
    own = table is None and slicer is None
    if table is None:
        table = slicer or dict(STRUCTURES)
    off = _lattice_offset(img.GetSpacing(), img.GetOrigin(), img.GetDirection(), img.GetSize(), image, what)
    arr = _paste(pixel, off, image.array.shape, what)
    labels, mapped, skipped = _remap(arr, table, what, warn_empty=not own)
    return ImportedSegmentation(image.with_array(labels), fmt, mapped, skipped)


# ------------------------------------------------------------------ DICOM
def _dicom(path: Path):
    import pydicom
    from pydicom.errors import InvalidDicomError

    try:
        return pydicom.dcmread(str(path))
    except (InvalidDicomError, OSError, ValueError, EOFError) as exc:
        raise SegmentationImportError(f"{path}: not a readable DICOM file ({exc})") from None


def _frame_attr(ds, frame, seq: str, attr: str):
    """A functional-group attribute: the frame's own, else the shared one."""
    for groups in (frame, ds.get("SharedFunctionalGroupsSequence", [None])[0]):
        if groups is not None and seq in groups and attr in groups[seq][0]:
            return groups[seq][0][attr].value
    raise SegmentationImportError(f"DICOM-SEG lacks {seq} > {attr}")


def _physical_to_index(image: Volume, points_mm: np.ndarray) -> np.ndarray:
    """Physical points (n, 3) mm -> continuous indices (n, 3), x, y, z order."""
    d = np.asarray(image.direction, float)
    return ((np.asarray(points_mm, float) - np.asarray(image.origin_mm)) @ d) / np.asarray(image.spacing_mm)


def _check_plane(image: Volume, row_dir, col_dir, pixel_spacing, what: str) -> None:
    """In-plane orientation (DICOM row / column cosines) and pixel spacing against the image's x, y axes."""
    d = np.asarray(image.direction, float)
    for name, got, want in (
        ("row (x) direction", row_dir, d[:, 0]),
        ("column (y) direction", col_dir, d[:, 1]),
    ):
        if not np.allclose(got, want, atol=DIRECTION_ATOL):
            angle = np.degrees(np.arccos(np.clip(float(np.dot(got, want)), -1.0, 1.0)))
            raise GeometryMismatch(
                f"{what}: {name} {np.round(got, 4).tolist()} differs from the image's "
                f"{np.round(want, 4).tolist()} by {angle:.2f} degrees"
            )
    # DICOM PixelSpacing is (between rows, between columns) = (y, x)
    got = np.array([float(pixel_spacing[1]), float(pixel_spacing[0])])
    want = np.asarray(image.spacing_mm[:2], float)
    if not np.allclose(got, want, rtol=SPACING_RTOL):
        raise GeometryMismatch(
            f"{what}: pixel spacing (x, y) {got.tolist()} mm differs from the image's {want.tolist()} mm"
        )


def import_dicom_seg(path: str | Path, image: Volume) -> ImportedSegmentation:
    """A DICOM Segmentation object, frame by frame onto ``image``'s grid."""
    path = Path(path)
    what = str(path)
    ds = _dicom(path)
    if ds.get("SOPClassUID") != SEG_SOP_CLASS and ds.get("Modality") != "SEG":
        raise SegmentationImportError(f"{path}: not a DICOM-SEG (Modality {ds.get('Modality')!r})")
    segments = {
        int(s.SegmentNumber): str(s.get("SegmentLabel", f"segment {s.SegmentNumber}"))
        for s in ds.get("SegmentSequence", [])
    }
    if not segments:
        raise SegmentationImportError(f"{path}: DICOM-SEG has no SegmentSequence")
    try:
        frames = np.asarray(ds.pixel_array)
    except Exception as exc:  # pydicom raises several types for bad pixel data
        raise SegmentationImportError(f"{path}: cannot decode the segmentation frames ({exc})") from None
    if frames.ndim == 2:
        frames = frames[None]
    seg_type = str(ds.get("SegmentationType", "BINARY"))
    if seg_type == "FRACTIONAL":
        frames = frames >= 0.5 * float(ds.get("MaximumFractionalValue", 255))
    else:
        frames = frames > 0
    per_frame = ds.get("PerFrameFunctionalGroupsSequence", [])
    if len(per_frame) != len(frames):
        raise SegmentationImportError(
            f"{path}: {len(frames)} frames but {len(per_frame)} per-frame functional groups"
        )
    nz, ny, nx = image.array.shape
    if (int(ds.Rows), int(ds.Columns)) != (ny, nx):
        raise GeometryMismatch(
            f"{what}: frames of {int(ds.Columns)} x {int(ds.Rows)} pixels (x, y) differ from the image's "
            f"{nx} x {ny}"
        )
    masks: dict[int, np.ndarray] = {}
    for n, (frame, fg) in enumerate(zip(frames, per_frame, strict=True)):
        iop = np.asarray(_frame_attr(ds, fg, "PlaneOrientationSequence", "ImageOrientationPatient"), float)
        spacing = _frame_attr(ds, fg, "PixelMeasuresSequence", "PixelSpacing")
        _check_plane(image, iop[:3], iop[3:], spacing, f"{what} frame {n + 1}")
        ipp = np.asarray(_frame_attr(ds, fg, "PlanePositionSequence", "ImagePositionPatient"), float)
        ijk = _physical_to_index(image, ipp[None])[0]
        k = int(round(ijk[2]))
        if np.any(np.abs(ijk[:2]) > LATTICE_ATOL_VOX) or abs(ijk[2] - k) > LATTICE_ATOL_VOX:
            raise GeometryMismatch(
                f"{what} frame {n + 1}: position {np.round(ipp, 3).tolist()} mm is not on an image slice "
                f"(index {np.round(ijk, 3).tolist()}, x, y, z)"
            )
        if not 0 <= k < nz:
            if frame.any():
                raise GeometryMismatch(
                    f"{what} frame {n + 1}: slice {k} lies outside the image's 0..{nz - 1}"
                )
            continue
        number = int(fg.SegmentIdentificationSequence[0].ReferencedSegmentNumber)
        masks.setdefault(number, np.zeros((nz, ny, nx), bool))[k] |= frame
    arr = np.zeros((nz, ny, nx), dtype=np.int32)
    for number, mask in sorted(masks.items()):
        arr[mask & (arr == 0)] = number
    labels, mapped, skipped = _remap(arr, segments, what)
    return ImportedSegmentation(image.with_array(labels), "DICOM-SEG", mapped, skipped)


def rasterise_contours(contours_mm: list[np.ndarray], image: Volume, what: str = "contours") -> np.ndarray:
    """Closed planar contours (each (n, 3) patient mm) -> a mask on ``image``'s grid (even-odd rule)."""
    from skimage.draw import polygon2mask

    nz, ny, nx = image.array.shape
    mask = np.zeros((nz, ny, nx), bool)
    for c, pts in enumerate(contours_mm):
        pts = np.asarray(pts, float).reshape(-1, 3)
        if len(pts) < 3:
            continue
        ijk = _physical_to_index(image, pts)
        k = np.round(ijk[:, 2])
        if np.ptp(ijk[:, 2]) > 2 * CONTOUR_PLANE_ATOL_VOX:
            raise GeometryMismatch(
                f"{what} contour {c + 1}: its points span {np.ptp(ijk[:, 2]) * image.spacing_mm[2]:.2f} mm "
                "across the image's slices (contour plane tilted against the image's slices)"
            )
        if np.any(np.abs(ijk[:, 2] - k) > CONTOUR_PLANE_ATOL_VOX):
            off_mm = float(np.max(np.abs(ijk[:, 2] - k))) * image.spacing_mm[2]
            raise GeometryMismatch(
                f"{what} contour {c + 1}: lies {off_mm:.2f} mm off the nearest image slice "
                f"(slice spacing {image.spacing_mm[2]} mm)"
            )
        kk = int(k[0])
        if not 0 <= kk < nz:
            raise GeometryMismatch(f"{what} contour {c + 1}: slice {kk} lies outside the image's 0..{nz - 1}")
        # polygon2mask takes (row, column) = (y, x) vertices; a pixel is in when its centre is
        mask[kk] ^= polygon2mask((ny, nx), ijk[:, [1, 0]])
    return mask


def import_rtstruct(path: str | Path, image: Volume) -> ImportedSegmentation:
    """A DICOM RT Structure Set: each ROI's closed planar contours rasterised on ``image``'s grid."""
    path = Path(path)
    what = str(path)
    ds = _dicom(path)
    if ds.get("SOPClassUID") != RTSTRUCT_SOP_CLASS and ds.get("Modality") != "RTSTRUCT":
        raise SegmentationImportError(f"{path}: not an RTSTRUCT (Modality {ds.get('Modality')!r})")
    names = {int(r.ROINumber): str(r.ROIName) for r in ds.get("StructureSetROISequence", [])}
    if not names:
        raise SegmentationImportError(f"{path}: RTSTRUCT has no StructureSetROISequence")
    nz, ny, nx = image.array.shape
    arr = np.zeros((nz, ny, nx), dtype=np.int32)
    for roi in ds.get("ROIContourSequence", []):
        number = int(roi.ReferencedROINumber)
        name = names.get(number, f"ROI {number}")
        if canonical_structure(name) is None:
            continue  # reported as skipped by _remap; no need to rasterise it
        contours = []
        for c in roi.get("ContourSequence", []):
            kind = str(c.get("ContourGeometricType", "CLOSED_PLANAR"))
            if kind != "CLOSED_PLANAR":
                log.warning("%s: %s has a %s contour; only CLOSED_PLANAR ones are areas", what, name, kind)
                continue
            contours.append(np.asarray(c.ContourData, float).reshape(-1, 3))
        mask = rasterise_contours(contours, image, f"{what} ROI {name!r}")
        arr[mask & (arr == 0)] = number
    labels, mapped, skipped = _remap(arr, names, what)
    return ImportedSegmentation(image.with_array(labels), "RTSTRUCT", mapped, skipped)


def import_segmentation(
    path: str | Path, image: Volume, table: dict[int, str] | None = None
) -> ImportedSegmentation:
    """Any of the supported carriers, chosen by suffix (label map) or DICOM Modality (SEG / RTSTRUCT)."""
    path = Path(path)
    if not path.exists():
        raise SegmentationImportError(f"{path}: no such file")
    name = path.name.lower()
    if name.endswith(SUFFIXES):
        return import_label_map(path, image, table)
    ds = _dicom(path)
    modality = str(ds.get("Modality", ""))
    if modality == "SEG" or ds.get("SOPClassUID") == SEG_SOP_CLASS:
        return import_dicom_seg(path, image)
    if modality == "RTSTRUCT" or ds.get("SOPClassUID") == RTSTRUCT_SOP_CLASS:
        return import_rtstruct(path, image)
    raise SegmentationImportError(
        f"{path}: DICOM Modality {modality!r} is not a segmentation (SEG or RTSTRUCT expected)"
    )


def parse_label_table(entries: dict) -> dict[int, str]:
    """``{"1": "prostate", ...}`` (TOML keys are strings) -> {1: "prostate"}; refuses bad values."""
    table = {}
    for key, name in entries.items():
        try:
            value = int(key)
        except (TypeError, ValueError):
            raise SegmentationImportError(f"label table key {key!r} is not a whole number") from None
        if value <= 0:
            raise SegmentationImportError(f"label table key {value} must be > 0 (0 is background)")
        table[value] = str(name)
    return table


__all__ = [
    "GeometryMismatch",
    "ImageError",
    "ImportedSegmentation",
    "SegmentationImportError",
    "check_same_grid",
    "import_dicom_seg",
    "import_label_map",
    "import_rtstruct",
    "import_segmentation",
    "parse_label_table",
    "rasterise_contours",
    "read_colour_table",
]
