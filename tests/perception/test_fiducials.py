"""Printed fiducials: cv2.aruco detection, sub-pixel corners, identity correspondence, stereo location."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from perception.fiducials import (
    ArucoMarkerDetector,
    FiducialError,
    MarkerDetections,
    aruco_dictionary,
    charuco_board,
    detect_charuco,
    epipolar_errors_px,
    locate_markers,
    read_detector_parameters,
)
from perception.settings import StereoSettings, TrackingSettings
from perception.stereo import StereoCalibration
from perception.synthetic.markers import PrintedMarkerRenderer, marker_corners_plane_mm
from perception.synthetic.patient import SimulatedMarkers
from perception.synthetic.rig import synthetic_rig

REAL = Path("/work/shared/data/realimaging/fiducial_aruco_opencv")
CORNER_RMS_MAX_PX = 0.25  # rendered 60 px markers with grey noise 2, with cornerSubPix's inward pull
CENTRE_RMS_MAX_PX = 0.1  # the marker centre (diagonal crossing): the pull mostly cancels (0.07 px measured)
MARKER_3D_RMS_MAX_MM = 0.3  # target at 0.5 m camera distance


@pytest.fixture(scope="module")
def calib():
    rig = synthetic_rig(StereoSettings())
    return StereoCalibration(rig.left, rig.right, rig.rotation, rig.translation_mm, float("nan"))


@pytest.fixture(scope="module")
def phantom(calib):
    return SimulatedMarkers(calib, TrackingSettings(), seed=3, sway_deg=1.5)


def _true_corners_px(calib, phantom, t_s):
    out = {}
    side = phantom.settings.marker_size_mm
    for mid, rot, t in phantom.marker_poses_camera(t_s):
        x = marker_corners_plane_mm(side) @ rot.T + t
        p, _ = cv2.projectPoints(x, np.zeros(3), np.zeros(3), calib.left.matrix, calib.left.distortion)
        out[mid] = p.reshape(4, 2)
    return out


def _diagonal_crossing(c):
    """Intersection of the diagonals of quads (n, 4, 2): the projection of a square's centre."""
    h = np.concatenate([c, np.ones(c.shape[:2] + (1,))], axis=2)
    p = np.cross(np.cross(h[:, 0], h[:, 2]), np.cross(h[:, 1], h[:, 3]))
    return p[:, :2] / p[:, 2:]


def test_rendered_markers_found_with_their_ids_at_subpixel_corners(calib, phantom):
    det = ArucoMarkerDetector("DICT_4X4_50")
    corner_errs, centre_errs = [], []
    for t in (0.0, 0.7, 1.9):
        left, _right = phantom.render(t)
        found = det.detect(left)
        truth = _true_corners_px(calib, phantom, t)
        assert sorted(found.ids.tolist()) == sorted(truth)  # every marker, no stranger
        true_c = np.array([truth[int(i)] for i in found.ids])
        corner_errs.append(np.linalg.norm(found.corners_px - true_c, axis=2).ravel())
        centre_errs.append(
            np.linalg.norm(_diagonal_crossing(found.corners_px) - _diagonal_crossing(true_c), axis=1)
        )
    corner_rms = float(np.sqrt(np.mean(np.concatenate(corner_errs) ** 2)))
    centre_rms = float(np.sqrt(np.mean(np.concatenate(centre_errs) ** 2)))
    # cornerSubPix pulls the convex corner of a blurred black square ~0.1-0.15 px inwards (measured
    # on these renders, whose edges sit exactly at their projections); the pull is symmetric, so the
    # marker centre, which tracking uses, is unbiased
    assert 0.0 < corner_rms < CORNER_RMS_MAX_PX
    assert centre_rms < CENTRE_RMS_MAX_PX


def test_roi_search_finds_the_same_corners(calib, phantom):
    det = ArucoMarkerDetector("DICT_4X4_50")
    left, _ = phantom.render(0.3)
    full = det.detect(left)
    c = full.corners_px.reshape(-1, 2)
    roi = (*(c.min(axis=0) - 80), *(c.max(axis=0) + 80))
    part = det.detect(left, roi=roi)
    assert sorted(part.ids.tolist()) == sorted(full.ids.tolist())
    for mid, cc in part.by_id().items():
        np.testing.assert_allclose(cc, full.by_id()[mid], atol=0.05)  # px


def test_markers_located_in_3d_by_identity(calib, phantom):
    det = ArucoMarkerDetector("DICT_4X4_50")
    errs = []
    for t in np.arange(0.0, 2.0, 0.25):
        left, right = phantom.render(float(t))
        found = locate_markers(calib, det.detect(left), det.detect(right), 3.0)
        truth = phantom.markers_camera_mm(float(t))
        idx = [phantom.marker_ids.index(int(i)) for i in found.ids]
        assert len(found.ids) == len(truth) and not found.rejected
        assert (found.epipolar_error_px < 0.3).all()  # px: simultaneous frames, exact calibration
        errs.append(np.linalg.norm(found.centres_mm - truth[idx], axis=1))
    rms = float(np.sqrt(np.mean(np.concatenate(errs) ** 2)))
    assert rms < MARKER_3D_RMS_MAX_MM


def test_ambiguous_one_sided_and_off_epipolar_markers_are_rejected_not_guessed(calib, phantom):
    det = ArucoMarkerDetector("DICT_4X4_50")
    left, right = phantom.render(0.0)
    dl, dr = det.detect(left), det.detect(right)
    # ID 0 twice on the left (a second sticker with the same print), ID 1 missing on the right
    dup = MarkerDetections(np.append(dl.ids, 0), np.vstack([dl.corners_px, dl.corners_px[:1] + 40.0]))
    dup = MarkerDetections(dup.ids[dup.ids != 0], dup.corners_px[dup.ids != 0], (0,))
    keep = dr.ids != 1
    found = locate_markers(calib, dup, MarkerDetections(dr.ids[keep], dr.corners_px[keep]), 3.0)
    assert 0 not in found.ids and "twice" in found.rejected[0]
    assert 1 not in found.rejected or "one camera" in found.rejected[1]
    assert 1 not in found.ids
    # a right image from another instant: the markers moved 8 px down, off their epipolar lines
    moved = MarkerDetections(dr.ids, dr.corners_px + np.array([0.0, 8.0]))
    off = locate_markers(calib, dl, moved, 3.0)
    assert len(off.ids) == 0 and all("epipolar" in r for r in off.rejected.values())
    e = epipolar_errors_px(calib, dl.corners_px.reshape(-1, 2), moved.corners_px.reshape(-1, 2))
    assert e.min() > 5.0  # px


def test_apriltag_dictionary_and_dictionary_errors(calib):
    r = PrintedMarkerRenderer(calib.left, "DICT_APRILTAG_36h11", 30.0)
    rot = np.diag([1.0, 1.0, 1.0])
    img = r.render(
        [(7, rot, np.array([0.0, 0.0, 500.0])), (12, rot, np.array([60.0, 0.0, 500.0]))], noise_grey=1.0
    )
    found = ArucoMarkerDetector("DICT_APRILTAG_36h11").detect(img)
    assert sorted(found.ids.tolist()) == [7, 12]
    with pytest.raises(FiducialError, match="unknown ArUco dictionary 'DICT_NOPE'"):
        aruco_dictionary("DICT_NOPE")
    with pytest.raises(FiducialError, match="does not exist"):
        aruco_dictionary("/no/such/dict.yml")
    with pytest.raises(FiducialError, match="uint8"):
        ArucoMarkerDetector().detect(img.astype(np.float32))


def test_charuco_partial_view_gives_identified_corners(calib):
    board = charuco_board(7, 5, 30.0, 22.0, "DICT_4X4_50")
    tex = board.generateImage((700, 500), marginSize=0)
    tex = cv2.copyMakeBorder(tex, 40, 40, 40, 40, cv2.BORDER_CONSTANT, value=255).astype(np.float32)
    s = 700 / 210.0  # px per mm
    tex_from_plane = np.array([[s, 0, 40 - 0.5], [0, s, 40 - 0.5], [0, 0, 1.0]])
    r = PrintedMarkerRenderer(calib.left, "DICT_4X4_50", 20.0)
    # the board's left part outside the image: a partial view
    rot = cv2.Rodrigues(np.array([0.2, -0.3, 0.05]))[0]
    t = np.array([-330.0, -60.0, 600.0])
    img = r.render_planes([(25 + tex * (200 / 255.0), tex_from_plane, rot, t)], noise_grey=1.0)
    ids, px = detect_charuco(img, board)
    obj = board.getChessboardCorners()[ids]
    truth, _ = cv2.projectPoints(
        obj @ rot.T + t, np.zeros(3), np.zeros(3), calib.left.matrix, calib.left.distortion
    )
    assert 4 <= len(ids) < 24  # some corners, not all
    assert np.sqrt(np.mean(np.sum((px - truth.reshape(-1, 2)) ** 2, axis=1))) < 0.1  # px


# ------------------------------------------------------------------ real OpenCV photos
needs_real = pytest.mark.skipif(not REAL.is_dir(), reason="real fiducial photos not available")


@needs_real
def test_real_grid_board_every_marker_found_with_its_identity():
    """gboriginal.png: the OpenCV tutorial's 5 x 7 grid board in its own dictionary (35 markers)."""
    dictionary = aruco_dictionary(str(REAL / "tutorial_dict.yml"))
    params = read_detector_parameters(REAL / "detector_params.yml")
    det = ArucoMarkerDetector(str(REAL / "tutorial_dict.yml"), parameters=params)
    img = cv2.imread(str(REAL / "gboriginal.png"))
    found = det.detect(img)
    assert sorted(found.ids.tolist()) == list(range(35))
    # identity check by geometry: the board layout (marker 100, gap 10, row-major from the top left)
    # fitted by one homography to all markers; a marker with a wrong ID would land elsewhere
    board = cv2.aruco.GridBoard((5, 7), 100.0, 10.0, dictionary)
    obj = np.concatenate([board.getObjPoints()[i][:, :2] for i in found.ids])
    img_pts = found.corners_px.reshape(-1, 2)
    hom, _ = cv2.findHomography(obj, img_pts, 0)
    proj = cv2.perspectiveTransform(obj.reshape(-1, 1, 2), hom).reshape(-1, 4, 2)
    per_marker = np.linalg.norm(proj - found.corners_px, axis=2).max(axis=1)
    side = np.linalg.norm(found.corners_px[:, 0] - found.corners_px[:, 1], axis=1).min()
    assert per_marker.max() < 0.25 * side  # px: each marker where its ID says (lens distortion aside)


@needs_real
def test_real_single_markers_and_charuco_photo():
    det = ArucoMarkerDetector("DICT_6X6_250")
    single = det.detect(cv2.imread(str(REAL / "singlemarkersoriginal.jpg")))
    assert len(single.ids) >= 6 and len(set(single.ids.tolist())) == len(single.ids)
    fs = cv2.FileStorage(str(REAL / "tutorial_camera_charuco.yml"), cv2.FILE_STORAGE_READ)
    k, d = fs.getNode("camera_matrix").mat(), fs.getNode("distortion_coefficients").mat()
    fs.release()
    board = charuco_board(5, 7, 0.04, 0.02, "DICT_6X6_250")  # the tutorial board: 5 x 7 squares, 4 cm / 2 cm
    ids, px = detect_charuco(cv2.imread(str(REAL / "choriginal.jpg")), board)
    assert len(ids) == 24  # every corner of the 5 x 7 board
    obj = board.getChessboardCorners()[ids]
    ok, rvec, tvec = cv2.solvePnP(obj, px, k, d)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, k, d)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - px) ** 2, axis=1))))
    assert ok and rms < 0.6  # px (0.30 measured): the corners are the board's, in their order
