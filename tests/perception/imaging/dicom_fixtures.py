"""Small DICOM-SEG and RTSTRUCT files written with pydicom, for the import tests.

Only the attributes a reader needs (and the type 1 identifiers) are written:
these are test inputs, not conformant exports.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.pixels import pack_bits
from pydicom.sequence import Sequence
from pydicom.uid import ExplicitVRLittleEndian, generate_uid

from perception.imaging.io import Volume

SEG_SOP_CLASS = "1.2.840.10008.5.1.4.1.1.66.4"
RTSTRUCT_SOP_CLASS = "1.2.840.10008.5.1.4.1.1.481.3"


def _base(sop_class: str, modality: str) -> Dataset:
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = sop_class
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = sop_class
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = modality
    ds.StudyInstanceUID = generate_uid()
    ds.SeriesInstanceUID = generate_uid()
    ds.FrameOfReferenceUID = generate_uid()
    ds.PatientID = "TEST"
    return ds


def _item(**kw) -> Dataset:
    d = Dataset()
    for k, v in kw.items():
        setattr(d, k, v)
    return d


def slice_position(image: Volume, k: int) -> np.ndarray:
    """Patient position (mm) of voxel (0, 0, k)."""
    return image.index_to_physical(np.array([[0.0, 0.0, float(k)]]))[0]


def write_seg(
    path: Path,
    image: Volume,
    masks: dict[str, np.ndarray],
    orientation: np.ndarray | None = None,
    pixel_spacing_xy: tuple[float, float] | None = None,
    position_shift_mm: np.ndarray | None = None,
) -> Path:
    """A binary DICOM-SEG of ``masks`` (name -> (nz, ny, nx) bool on ``image``'s grid), one frame per
    segment and slice with voxels; ``orientation`` / ``pixel_spacing_xy`` / ``position_shift_mm``
    override the image's geometry (mismatch tests)."""
    ds = _base(SEG_SOP_CLASS, "SEG")
    d = np.asarray(image.direction)
    iop = np.concatenate([d[:, 0], d[:, 1]]) if orientation is None else np.asarray(orientation)
    sx, sy = pixel_spacing_xy or image.spacing_mm[:2]
    ds.SegmentationType = "BINARY"
    ds.SegmentSequence = Sequence(
        [_item(SegmentNumber=i + 1, SegmentLabel=name) for i, name in enumerate(masks)]
    )
    ds.SharedFunctionalGroupsSequence = Sequence(
        [
            _item(
                PlaneOrientationSequence=Sequence([_item(ImageOrientationPatient=[float(v) for v in iop])]),
                PixelMeasuresSequence=Sequence(
                    [_item(PixelSpacing=[float(sy), float(sx)], SliceThickness=float(image.spacing_mm[2]))]
                ),
            )
        ]
    )
    frames, groups = [], []
    shift = np.zeros(3) if position_shift_mm is None else np.asarray(position_shift_mm, float)
    for i, mask in enumerate(masks.values()):
        for k in range(mask.shape[0]):
            if not mask[k].any():
                continue
            frames.append(mask[k].astype(np.uint8))
            groups.append(
                _item(
                    PlanePositionSequence=Sequence(
                        [_item(ImagePositionPatient=[float(v) for v in slice_position(image, k) + shift])]
                    ),
                    SegmentIdentificationSequence=Sequence([_item(ReferencedSegmentNumber=i + 1)]),
                )
            )
    ds.PerFrameFunctionalGroupsSequence = Sequence(groups)
    nz, ny, nx = image.array.shape
    ds.Rows, ds.Columns = ny, nx
    ds.NumberOfFrames = len(frames)
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated = 1
    ds.BitsStored = 1
    ds.HighBit = 0
    ds.PixelRepresentation = 0
    ds.PixelData = pack_bits(np.stack(frames).ravel())
    ds.save_as(path, enforce_file_format=True)
    return path


def ring_contours(image: Volume, mask: np.ndarray) -> list[np.ndarray]:
    """Closed planar contours (patient mm) of each slice's mask, through the pixel-edge midpoints."""
    import cv2

    out = []
    for k in range(mask.shape[0]):
        if not mask[k].any():
            continue
        # contours at twice the resolution run on the pixel edges' midpoints; halve back to pixels
        big = cv2.resize(mask[k].astype(np.uint8), None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
        cs, _ = cv2.findContours(big, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
        for c in cs:
            xy = (c[:, 0, :].astype(float) - 0.5) / 2.0
            ijk = np.column_stack([xy, np.full(len(xy), float(k))])
            out.append((k, image.index_to_physical(ijk)))
    return out


def write_rtstruct(path: Path, contours: dict[str, list[tuple[int, np.ndarray]]]) -> Path:
    """An RTSTRUCT with one ROI per name, each a list of (slice, (n, 3) mm) closed planar contours."""
    ds = _base(RTSTRUCT_SOP_CLASS, "RTSTRUCT")
    ds.StructureSetLabel = "test"
    ds.StructureSetROISequence = Sequence(
        [
            _item(ROINumber=i + 1, ROIName=name, ReferencedFrameOfReferenceUID=ds.FrameOfReferenceUID)
            for i, name in enumerate(contours)
        ]
    )
    rois = []
    for i, cs in enumerate(contours.values()):
        seq = []
        for _k, pts in cs:
            seq.append(
                _item(
                    ContourGeometricType="CLOSED_PLANAR",
                    NumberOfContourPoints=len(pts),
                    ContourData=[round(float(v), 4) for v in np.asarray(pts).ravel()],
                )
            )
        rois.append(_item(ReferencedROINumber=i + 1, ContourSequence=Sequence(seq)))
    ds.ROIContourSequence = Sequence(rois)
    ds.save_as(path, enforce_file_format=True)
    return path
