"""Synthetic checkerboard images through a known camera (pinhole + radial distortion).

Tests, ``rtctl calibrate --synthetic`` and ``rtctl bench images`` calibrate from these views and compare
the recovered rig with the truth (:mod:`perception.synthetic.rig`).  Board frame and units as
:class:`perception.stereo.Board`: mm, inner corner (0, 0) at the origin, z = 0 on the board plane.
"""

from __future__ import annotations

import numpy as np

from perception.stereo import Board, CameraModel
from perception.synthetic.rig import SyntheticRig, ideal_pixel_maps


def _board_texture(board: Board, px_per_mm: int) -> tuple[np.ndarray, np.ndarray]:
    """Checkerboard texture (uint8) and the matrix mapping board mm -> texture px (OpenCV centres)."""
    sq = int(round(board.square_mm * px_per_mm))
    nx, ny = board.columns + 1, board.rows + 1  # squares
    margin = sq  # a white square of margin all round: findChessboardCorners needs the quiet zone
    tex = np.full((ny * sq + 2 * margin, nx * sq + 2 * margin), 255, np.uint8)
    for j in range(ny):
        for i in range(nx):
            if (i + j) % 2 == 0:
                tex[margin + j * sq : margin + (j + 1) * sq, margin + i * sq : margin + (i + 1) * sq] = 0
    # inner corner (0, 0) at board (0, 0) mm sits one square in from the pattern's edge;
    # pixel centre convention: area coordinate a = c + 0.5
    s = sq / board.square_mm
    off = margin + sq - 0.5
    a = np.array([[s, 0, off], [0, s, off], [0, 0, 1.0]])
    return tex, a


class BoardRenderer:
    """Render a checkerboard seen by a camera (pinhole, OpenCV distortion), 2x supersampled."""

    def __init__(self, camera: CameraModel, board: Board, px_per_mm: int = 8):
        self.camera, self.board = camera, board
        self.texture, self.tex_from_board = _board_texture(board, px_per_mm)
        # where each distorted pixel looks in the ideal (undistorted) image: computed once per camera
        self.map_x, self.map_y = ideal_pixel_maps(camera)

    def render(self, rvec: np.ndarray, tvec_mm: np.ndarray, noise_grey: float = 0.0, rng=None) -> np.ndarray:
        """Grey uint8 image of the board at pose (rvec, tvec): X_cam = R X_board + t (mm)."""
        import cv2

        w, h = self.camera.size
        rot, _ = cv2.Rodrigues(np.asarray(rvec, float))
        hom = self.camera.matrix @ np.column_stack([rot[:, 0], rot[:, 1], np.asarray(tvec_mm, float).ravel()])
        ss = np.array([[2.0, 0, 0.5], [0, 2.0, 0.5], [0, 0, 1.0]])  # full-res centres -> 2x centres
        warp = ss @ hom @ np.linalg.inv(self.tex_from_board)
        big = cv2.warpPerspective(
            self.texture,
            warp,
            (2 * w, 2 * h),
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=160,
        )
        ideal = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
        img = cv2.remap(ideal, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        # board is not perfectly black and white under real light
        img = 30.0 + img * (200.0 / 255.0)
        if noise_grey > 0:
            rng = rng or np.random.default_rng()
            img = img + rng.normal(0.0, noise_grey, img.shape)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def synthetic_pairs(rig: SyntheticRig, board: Board, n_pairs: int, seed: int = 0, noise_grey: float = 1.0):
    """Render ``n_pairs`` (left, right) grey images of the board at random poses visible to both cameras.

    Returns
    -------
    list of (left uint8 (h, w), right uint8 (h, w), rvec (3,), tvec_mm (3,)) with the left-camera pose.
    """
    import cv2

    rng = np.random.default_rng(seed)
    rl, rr = BoardRenderer(rig.left, board), BoardRenderer(rig.right, board)
    centre = board.object_points().mean(axis=0)
    obj = board.object_points()
    out = []
    while len(out) < n_pairs:
        ang = np.deg2rad(rng.uniform(-35, 35, 3) * np.array([1.0, 1.0, 0.5]))
        rot, _ = cv2.Rodrigues(ang)
        pos = np.array(
            [rng.uniform(-120, 120) + rig.translation_mm[0] / -2, rng.uniform(-90, 90), rng.uniform(550, 950)]
        )
        t = pos - rot @ centre
        rvec, _ = cv2.Rodrigues(rot)
        ok = True
        for cam, r_extra, t_extra in (
            (rig.left, np.eye(3), np.zeros(3)),
            (rig.right, rig.rotation, rig.translation_mm),
        ):
            r2 = r_extra @ rot
            t2 = r_extra @ t + t_extra
            p, _ = cv2.projectPoints(obj, cv2.Rodrigues(r2)[0], t2, cam.matrix, cam.distortion)
            p = p.reshape(-1, 2)
            w, h = cam.size
            if (
                (p[:, 0] < 60).any()
                or (p[:, 0] > w - 60).any()
                or (p[:, 1] < 60).any()
                or (p[:, 1] > h - 60).any()
            ):
                ok = False
        if not ok:
            continue
        r_right = rig.rotation @ rot
        t_right = rig.rotation @ t + rig.translation_mm
        left = rl.render(rvec.ravel(), t, noise_grey, rng)
        right = rr.render(cv2.Rodrigues(r_right)[0].ravel(), t_right, noise_grey, rng)
        out.append((left, right, rvec.ravel(), t))
    return out
