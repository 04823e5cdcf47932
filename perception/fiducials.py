"""Printed fiducials: ArUco / AprilTag markers found by cv2.aruco, located in 3-D by the stereo pair.

Identity solves the correspondence problem: a marker's printed ID names it in
both images and in the plan, so no nearest-neighbour or epipolar guessing
pairs left and right detections.  An ID seen twice in one image is
ambiguous and dropped (never guessed); an ID not in the plan is ignored.

Each marker's four corners are refined to sub-pixel (cv2.cornerSubPix on the
grey image), undistorted, triangulated, and the marker's 3-D position is the
mean of its triangulated corners: the centre of a printed square, exact under
perspective (the image centroid of the corners is not the centre's
projection).  The epipolar error of the corners (distance to the epipolar
line in the right image, px, undistorted) is kept per marker; a marker above
the tolerance is dropped: it was mis-detected, or the two frames do not show
the same instant.

Frames: left camera (OpenCV: x right, y down, z forward), mm; pixels px.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from perception.stereo import StereoCalibration


class FiducialError(ValueError):
    """A dictionary name or an image the detector cannot use."""


def aruco_dictionary(name: str):
    """A cv2.aruco dictionary: a predefined name (DICT_4X4_50, DICT_APRILTAG_36h11, ...) or a YAML file
    written by ``cv2.aruco.Dictionary.writeDictionary`` (nmarkers, markersize, marker_0 ...)."""
    import cv2

    if name.lower().endswith((".yml", ".yaml")):
        from pathlib import Path

        if not Path(name).is_file():
            raise FiducialError(f"ArUco dictionary file {name} does not exist")
        fs = cv2.FileStorage(name, cv2.FILE_STORAGE_READ)
        d = cv2.aruco.Dictionary()
        try:
            ok = d.readDictionary(fs.root())
        except cv2.error:
            ok = False
        finally:
            fs.release()
        if not ok or d.bytesList is None or len(d.bytesList) == 0:
            raise FiducialError(f"{name}: not an ArUco dictionary file (nmarkers, markersize, marker_N)")
        return d
    code = getattr(cv2.aruco, name, None) if name.startswith("DICT_") else None
    if not isinstance(code, int):
        known = ", ".join(sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_")))
        raise FiducialError(f"unknown ArUco dictionary {name!r}; known: {known}, or a .yml dictionary file")
    return cv2.aruco.getPredefinedDictionary(code)


def read_detector_parameters(path: str):
    """cv2.aruco.DetectorParameters from a YAML file (the OpenCV tutorials' detector_params.yml)."""
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    params = cv2.aruco.DetectorParameters()
    try:
        ok = fs.isOpened() and params.readDetectorParameters(fs.root())
    except cv2.error:
        ok = False
    finally:
        fs.release()
    if not ok:
        raise FiducialError(f"{path}: not a readable ArUco detector parameter file")
    return params


@dataclass(frozen=True)
class MarkerDetections:
    """Markers found in one image.

    Attributes
    ----------
    ids : (n,) int        printed IDs, each at most once (duplicates are dropped)
    corners_px : (n, 4, 2) sub-pixel corners, distorted image px, in cv2.aruco order
                          (top-left, top-right, bottom-right, bottom-left of the printed marker)
    duplicates : tuple     IDs seen more than once in the image (dropped as ambiguous)
    """

    ids: np.ndarray
    corners_px: np.ndarray
    duplicates: tuple = ()

    def by_id(self) -> dict[int, np.ndarray]:
        return {int(i): c for i, c in zip(self.ids, self.corners_px, strict=True)}


class ArucoMarkerDetector:
    """cv2.aruco detection plus sub-pixel corner refinement, for grey or BGR uint8 images."""

    def __init__(self, dictionary: str = "DICT_4X4_50", refinement_window_px: int = 5, parameters=None):
        import cv2

        self.dictionary_name = dictionary
        self.dictionary = aruco_dictionary(dictionary)
        params = parameters if parameters is not None else cv2.aruco.DetectorParameters()
        # the detector's own refinement is off: cornerSubPix below is applied once, with our window
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
        self.parameters = params
        self.window_px = int(refinement_window_px)
        self._detector = cv2.aruco.ArucoDetector(self.dictionary, params)

    def detect(self, image: np.ndarray, roi=None, scale: float = 1.0) -> MarkerDetections:
        """Markers in ``image``; ``roi`` (x0, y0, x1, y1) px restricts the search to that window.

        Detection time grows with the searched area: a tracker passes the window around the
        markers of the previous frame and searches the whole image when one goes missing.
        ``scale`` < 1 finds the markers on the (window's) image resized by that factor (area
        averaging) and refines their corners on the full-resolution image: the quadrilateral search
        costs about ``scale**2`` of the full one, the corners keep their full-resolution accuracy.
        """
        import cv2

        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim not in (2, 3):
            raise FiducialError(
                f"marker images must be uint8 grey (h, w) or BGR (h, w, 3), got "
                f"{getattr(image, 'dtype', type(image))} {getattr(image, 'shape', '')}"
            )
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        ox = oy = 0
        search = grey
        if roi is not None:
            h, w = grey.shape
            x0, y0, x1, y1 = (int(v) for v in roi)
            ox, oy = max(0, x0), max(0, y0)
            search = np.ascontiguousarray(grey[oy : min(h, y1), ox : min(w, x1)])
        if not 0.0 < scale <= 1.0:
            raise FiducialError(f"detection scale must be within (0, 1], got {scale}")
        if scale < 1.0:
            search = cv2.resize(search, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        corners, ids, _rejected = self._detector.detectMarkers(search)
        if ids is None or len(ids) == 0:
            return MarkerDetections(np.zeros(0, int), np.zeros((0, 4, 2)))
        ids = ids.ravel().astype(int)
        pts = np.concatenate([c.reshape(4, 2) for c in corners]).astype(np.float32)
        if scale < 1.0:
            # pixel centres: x_full + 0.5 = (x_small + 0.5) / scale (cv2.resize's mapping)
            pts = (pts + 0.5) / np.float32(scale) - 0.5
        pts += np.float32([ox, oy])
        # window no larger than a third of the smallest marker side: the refinement must not reach the
        # neighbouring corner of the same square
        sides = np.linalg.norm(pts.reshape(-1, 4, 2) - np.roll(pts.reshape(-1, 4, 2), 1, axis=1), axis=2)
        w = int(max(2, min(self.window_px, np.floor(sides.min() / 3.0))))
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3)
        pts = cv2.cornerSubPix(grey, pts.reshape(-1, 1, 2), (w, w), (-1, -1), crit).reshape(-1, 4, 2)
        uniq, counts = np.unique(ids, return_counts=True)
        dup = tuple(int(i) for i in uniq[counts > 1])
        keep = ~np.isin(ids, dup)
        return MarkerDetections(ids[keep], pts[keep].astype(np.float64), dup)


def undistort_px(camera, pts_px: np.ndarray) -> np.ndarray:
    """Undistorted pixel coordinates (n, 2) of distorted ones (n, 2), same camera matrix."""
    import cv2

    pts = np.asarray(pts_px, dtype=np.float64).reshape(-1, 1, 2)
    if len(pts) == 0:
        return np.zeros((0, 2))
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 30, 1e-9)
    return cv2.undistortPoints(
        pts, camera.matrix, camera.distortion, R=None, P=camera.matrix, criteria=crit
    ).reshape(-1, 2)


def fundamental_matrix(calib: StereoCalibration) -> np.ndarray:
    """F with x_r^T F x_l = 0 for undistorted pixel coordinates."""
    t = np.asarray(calib.translation_mm, float).ravel()
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(calib.right.matrix).T @ tx @ calib.rotation @ np.linalg.inv(calib.left.matrix)


def epipolar_errors_px(calib: StereoCalibration, left_px: np.ndarray, right_px: np.ndarray) -> np.ndarray:
    """Symmetric epipolar distance (n,) px of corresponding distorted points (n, 2) in both images.

    The mean of the right point's distance to the left point's epipolar line and
    the converse; zero for a perfect calibration and simultaneous frames.
    """
    ul, ur = undistort_px(calib.left, left_px), undistort_px(calib.right, right_px)
    if len(ul) == 0:
        return np.zeros(0)
    f = fundamental_matrix(calib)
    hl = np.column_stack([ul, np.ones(len(ul))])
    hr = np.column_stack([ur, np.ones(len(ur))])
    lr = hl @ f.T  # lines in the right image
    ll = hr @ f  # lines in the left image
    num = np.abs(np.sum(lr * hr, axis=1))
    return 0.5 * (num / np.linalg.norm(lr[:, :2], axis=1) + num / np.linalg.norm(ll[:, :2], axis=1))


def triangulate_px(calib: StereoCalibration, left_px: np.ndarray, right_px: np.ndarray) -> np.ndarray:
    """3-D points (n, 3) mm, left-camera frame, of corresponding distorted pixel points (n, 2)."""
    import cv2

    ul, ur = undistort_px(calib.left, left_px), undistort_px(calib.right, right_px)
    if len(ul) == 0:
        return np.zeros((0, 3))
    p1, p2 = calib.projection_matrices()
    x = cv2.triangulatePoints(p1, p2, ul.T, ur.T)
    return (x[:3] / x[3]).T


@dataclass(frozen=True)
class StereoMarkers:
    """Markers located by the stereo pair.

    Attributes
    ----------
    ids : (k,) int
    centres_mm : (k, 3) marker centres, left-camera frame, mm
    epipolar_error_px : (k,) RMS symmetric epipolar distance of the marker's four corners
    rejected : dict ID -> reason, for markers seen but not located
    """

    ids: np.ndarray
    centres_mm: np.ndarray
    epipolar_error_px: np.ndarray
    rejected: dict = field(default_factory=dict)


def locate_markers(
    calib: StereoCalibration,
    left: MarkerDetections,
    right: MarkerDetections,
    max_epipolar_error_px: float,
    wanted_ids=None,
) -> StereoMarkers:
    """Pair markers by ID, check them against the epipolar geometry, triangulate their centres.

    ``wanted_ids`` (optional): only these IDs are located; others are ignored.
    """
    lb, rb = left.by_id(), right.by_id()
    rejected: dict[int, str] = {i: "ID seen twice in the left image" for i in left.duplicates}
    rejected.update({i: "ID seen twice in the right image" for i in right.duplicates})
    wanted = None if wanted_ids is None else {int(i) for i in wanted_ids}
    common = sorted(i for i in lb.keys() & rb.keys() if wanted is None or i in wanted)
    for i in sorted((lb.keys() ^ rb.keys()) - set(rejected)):
        if wanted is None or i in wanted:
            rejected[i] = "seen by one camera only"
    if not common:
        return StereoMarkers(np.zeros(0, int), np.zeros((0, 3)), np.zeros(0), rejected)
    lc = np.concatenate([lb[i] for i in common])
    rc = np.concatenate([rb[i] for i in common])
    epi = epipolar_errors_px(calib, lc, rc).reshape(-1, 4)
    epi_rms = np.sqrt(np.mean(epi**2, axis=1))
    pts = triangulate_px(calib, lc, rc).reshape(-1, 4, 3)
    centres = pts.mean(axis=1)
    ok = (epi.max(axis=1) <= max_epipolar_error_px) & (centres[:, 2] > 0)
    for k, i in enumerate(common):
        if not ok[k]:
            rejected[i] = (
                f"epipolar error {epi.max(axis=1)[k]:.2f} px above {max_epipolar_error_px} px"
                if centres[k, 2] > 0
                else "behind the camera"
            )
    ids = np.asarray(common, int)
    return StereoMarkers(ids[ok], centres[ok], epi_rms[ok], rejected)


# ------------------------------------------------------------------ ChArUco
def charuco_board(squares_x: int, squares_y: int, square_mm: float, marker_mm: float, dictionary: str):
    """A cv2.aruco.CharucoBoard (squares, not inner corners; sizes in mm)."""
    import cv2

    if not 0 < marker_mm < square_mm:
        raise FiducialError(
            f"ChArUco marker side {marker_mm} mm must be below the square side {square_mm} mm"
        )
    return cv2.aruco.CharucoBoard(
        (int(squares_x), int(squares_y)), float(square_mm), float(marker_mm), aruco_dictionary(dictionary)
    )


def detect_charuco(image: np.ndarray, board, subpixel_window_px: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """ChArUco corners of ``board`` in a grey or BGR image.

    Returns
    -------
    ids (n,) int (corner indices into ``board.getChessboardCorners()``), corners (n, 2) px sub-pixel;
    empty when the board is not seen.  Partial views are fine: every corner between two found markers counts.
    """
    import cv2

    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise FiducialError(f"ChArUco images must be uint8 grey or BGR, got {getattr(image, 'dtype', image)}")
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    params = cv2.aruco.CharucoParameters()
    det = cv2.aruco.CharucoDetector(board, params)
    corners, ids, _mc, _mi = det.detectBoard(grey)
    if ids is None or len(ids) == 0:
        return np.zeros(0, int), np.zeros((0, 2))
    # the detector's corners come from the marker homographies, refined with a small window; a
    # saddle corner takes a window of a fraction of the square (no neighbouring corner inside)
    pts = corners.reshape(-1, 1, 2).astype(np.float32)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3)
    if len(pts) >= 2:
        d = np.linalg.norm(pts[:, None, 0] - pts[None, :, 0], axis=2)
        np.fill_diagonal(d, np.inf)
        w = int(np.clip(np.floor(d.min() / 4.0), 2, subpixel_window_px))
    else:
        w = 2
    pts = cv2.cornerSubPix(grey, pts, (w, w), (-1, -1), crit)
    return ids.ravel().astype(int), pts.reshape(-1, 2).astype(np.float64)
