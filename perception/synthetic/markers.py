"""Render printed ArUco markers seen by a calibrated camera (tests, benchmark, simulated camera).

Each marker is a texture from ``cv2.aruco.generateImageMarker`` with a white
sticker border, lying in its own plane at a known pose in the camera frame.
The ideal (undistorted) image is drawn at 2x and area-averaged, then warped
through the camera's lens distortion, as :class:`perception.synthetic.board.BoardRenderer`
does for the checkerboard, so that the corners the detector finds can be
compared with the exact projections of the marker's corners.

Marker plane coordinates: mm, origin at the marker centre, x to the right
and y down in the printed image; the printed black square spans
``[-s/2, s/2]^2`` for a side ``s``.
"""

from __future__ import annotations

import numpy as np

from perception.fiducials import aruco_dictionary
from perception.stereo import CameraModel
from perception.synthetic.rig import ideal_pixel_maps

_TEXTURE_PX_PER_MM = 6.0
_BORDER_FRACTION = (
    0.25  # white sticker border each side, fraction of the marker side: the detector's quiet zone
)
_SUPERSAMPLE = 2
_NOISE_MARGIN = 256  # px: offsets of the per-frame window into the noise field


def cv2_saturate(values: np.ndarray) -> np.ndarray:
    """float -> uint8, rounded and saturated."""
    import cv2

    return cv2.convertScaleAbs(values)


def marker_corners_plane_mm(side_mm: float) -> np.ndarray:
    """(4, 3) corners of the black square in cv2.aruco order (TL, TR, BR, BL), marker plane, mm."""
    h = side_mm / 2.0
    return np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])


class PrintedMarkerRenderer:
    """Grey images of printed markers through one camera (pinhole + OpenCV distortion)."""

    def __init__(self, camera: CameraModel, dictionary: str, marker_size_mm: float):
        self.camera = camera
        self.dictionary = aruco_dictionary(dictionary)
        self.side_mm = float(marker_size_mm)
        self._textures: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._level_cache: dict = {}
        self._coverage_cache: dict = {}
        # frame buffers kept between frames (allocating 5-20 MB per frame costs page faults)
        self._ideal: np.ndarray | None = None  # undistorted 1x image, background outside _dirty
        self._ideal_bg: float | None = None
        self._dirty: list = []
        self._noise: np.ndarray | None = None  # white noise field, drawn once
        self._bg: np.ndarray | None = None  # noisy background, uint8
        self._bg_key = None
        self.map_x, self.map_y = ideal_pixel_maps(camera)

    def _texture(self, marker_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(texture uint8, 3x3 marker-plane mm -> texture pixel-centre coordinates)."""
        import cv2

        if marker_id not in self._textures:
            bits = self.dictionary.markerSize + 2  # data bits plus the black border
            cell = max(4, int(round(self.side_mm * _TEXTURE_PX_PER_MM / bits)))
            side_px = bits * cell
            img = cv2.aruco.generateImageMarker(self.dictionary, int(marker_id), side_px, borderBits=1)
            pad = int(round(side_px * _BORDER_FRACTION))
            tex = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
            s = side_px / self.side_mm  # texture px per mm
            c = tex.shape[0] / 2.0 - 0.5  # plane origin (marker centre) in pixel-centre coordinates
            self._textures[marker_id] = (tex, np.array([[s, 0, c], [0, s, c], [0, 0, 1.0]]))
        return self._textures[marker_id]

    def render(
        self,
        markers,
        background_grey: float = 110.0,
        noise_grey: float = 0.0,
        rng=None,
        contrast: tuple[float, float] = (25.0, 225.0),
    ) -> np.ndarray:
        """Grey uint8 image of ``markers``: iterable of (id, R (3, 3), t_mm (3,)) with X_cam = R X_plane + t.

        ``contrast`` is the grey level of the printed black and white under the
        rig's light.  Markers facing away from the camera are not drawn.
        """
        lo, hi = contrast
        planes = []
        for marker_id, rot, t in markers:
            tex, tex_from_plane = self._texture(int(marker_id))
            planes.append((self._levels(int(marker_id), lo, hi), tex_from_plane, rot, t))
        return self.render_planes(planes, background_grey, noise_grey, rng)

    def render_planes(self, planes, background_grey: float = 110.0, noise_grey: float = 0.0, rng=None):
        """Grey uint8 image of planar textures: iterable of (levels float32 (n, m), 3x3 plane mm -> texture
        pixel-centre coordinates, R (3, 3), t_mm (3,)) with X_cam = R X_plane + t."""
        import cv2

        w, h = self.camera.size
        ss = _SUPERSAMPLE
        # the ideal 1x image is kept between frames: only the areas drawn last time go back to background
        ideal = self._ideal
        if ideal is None or self._ideal_bg != background_grey:
            ideal = self._ideal = np.full((h, w), background_grey, np.float32)
            self._ideal_bg, self._dirty = background_grey, []
        for y0, y1, x0, x1 in self._dirty:
            ideal[y0:y1, x0:x1] = background_grey
        self._dirty = []
        up = np.array([[ss, 0, (ss - 1) / 2.0], [0, ss, (ss - 1) / 2.0], [0, 0, 1.0]])
        for levels, tex_from_plane, rot, t in planes:
            rot = np.asarray(rot, float)
            t = np.asarray(t, float).ravel()
            if rot[:, 2] @ t <= 0:  # the printed side (-z of the plane) faces away from the camera
                continue
            hom = self.camera.matrix @ np.column_stack([rot[:, 0], rot[:, 1], t])
            warp = up @ hom @ np.linalg.inv(tex_from_plane)  # texture px -> supersampled image px
            th, tw = levels.shape
            corners = np.array(
                [[-0.5, -0.5, 1], [tw - 0.5, -0.5, 1], [tw - 0.5, th - 0.5, 1], [-0.5, th - 0.5, 1]]
            )
            p = corners @ warp.T
            if (p[:, 2] <= 0).any():
                continue
            p = p[:, :2] / p[:, 2:]
            # patch bounds in 1x pixels, so that the supersampled patch averages down onto whole pixels
            x0, y0 = np.floor(p.min(axis=0) / ss).astype(int) - 1
            x1, y1 = np.ceil(p.max(axis=0) / ss).astype(int) + 2
            x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
            if x1 <= x0 or y1 <= y0:
                continue
            size = ((x1 - x0) * ss, (y1 - y0) * ss)
            shift = np.array([[1, 0, -x0 * ss], [0, 1, -y0 * ss], [0, 0, 1.0]]) @ warp
            # one warp of (level, coverage): with a zero border the level comes out premultiplied by the
            # coverage, so the sticker's anti-aliased edge blends as  under * (1 - coverage) + level
            both = cv2.warpPerspective(self._with_coverage(levels), shift, size, flags=cv2.INTER_LINEAR)
            local = ideal[y0:y1, x0:x1]
            under = cv2.resize(local, size, interpolation=cv2.INTER_NEAREST)  # what lies beneath, at 2x
            blended = under * (1.0 - both[:, :, 1]) + both[:, :, 0]
            ideal[y0:y1, x0:x1] = cv2.resize(blended, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
            self._dirty.append((y0, y1, x0, x1))
        # the lens distortion applied only where something was drawn: outside, the frame is background
        rng = rng or np.random.default_rng()
        sigma = np.float32(noise_grey)
        dy, dx = (int(v) for v in rng.integers(0, _NOISE_MARGIN, 2)) if noise_grey > 0 else (0, 0)
        img = self._background(background_grey, noise_grey, rng)[dy : dy + h, dx : dx + w].copy()
        for bx0, by0, bx1, by1 in self._distorted_boxes(self._dirty):
            if bx1 <= bx0 or by1 <= by0:
                continue
            patch = cv2.remap(
                ideal,
                self.map_x[by0:by1, bx0:bx1],
                self.map_y[by0:by1, bx0:bx1],
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_REPLICATE,
            )
            if noise_grey > 0:
                patch += self._noise[dy + by0 : dy + by1, dx + bx0 : dx + bx1] * sigma
            img[by0:by1, bx0:bx1] = cv2.convertScaleAbs(patch)  # rounds and saturates to 0..255
        return img

    def _background(self, grey: float, noise_grey: float, rng) -> np.ndarray:
        """Noisy background uint8 (h + margin, w + margin), drawn once per level; frames take a window."""
        w, h = self.camera.size
        key = (grey, noise_grey)
        if self._bg_key != key:
            if noise_grey > 0 and self._noise is None:
                self._noise = rng.standard_normal((h + _NOISE_MARGIN, w + _NOISE_MARGIN), dtype=np.float32)
            field = np.full((h + _NOISE_MARGIN, w + _NOISE_MARGIN), grey, np.float32)
            if noise_grey > 0:
                field += self._noise * np.float32(noise_grey)
            self._bg, self._bg_key = cv2_saturate(field), key
        return self._bg

    def _distorted_boxes(self, boxes) -> list[tuple[int, int, int, int]]:
        """Distorted-image pixel boxes (x0, y0, x1, y1) holding ideal-image boxes (y0, y1, x0, x1)."""
        import cv2

        if not boxes:
            return []
        b = np.asarray(boxes, float)  # (n, 4): y0, y1, x0, x1
        xs = np.stack([b[:, 2] - 1, (b[:, 2] + b[:, 3]) / 2, b[:, 3]], axis=1)  # (n, 3)
        ys = np.stack([b[:, 0] - 1, (b[:, 0] + b[:, 1]) / 2, b[:, 1]], axis=1)
        gx = np.repeat(xs, 3, axis=1).reshape(-1)  # the 3 x 3 grid of corners and edge midpoints
        gy = np.tile(ys, (1, 3)).reshape(-1)
        k = self.camera.matrix
        norm = np.stack([(gx - k[0, 2]) / k[0, 0], (gy - k[1, 2]) / k[1, 1], np.ones(gx.size)], axis=1)
        p, _ = cv2.projectPoints(norm, np.zeros(3), np.zeros(3), k, self.camera.distortion)
        p = p.reshape(len(b), 9, 2)
        w, h = self.camera.size
        lo = np.floor(p.min(axis=1)).astype(int) - 3  # margin: the distortion bulges between grid points
        hi = np.ceil(p.max(axis=1)).astype(int) + 4
        return [(max(a, 0), max(c, 0), min(bb, w), min(d, h)) for (a, c), (bb, d) in zip(lo, hi, strict=True)]

    def _with_coverage(self, levels: np.ndarray) -> np.ndarray:
        """(h, w, 2) float32: the texture's levels and a coverage of ones (cached per texture array)."""
        cache = self._coverage_cache
        key = id(levels)
        hit = cache.get(key)
        if hit is None or hit[0] is not levels:
            if len(cache) > 64:  # callers passing a fresh array per frame: keep the cache bounded
                cache.clear()
            hit = cache[key] = (levels, np.dstack([levels, np.ones_like(levels)]))
        return hit[1]

    def _levels(self, marker_id: int, lo: float, hi: float) -> np.ndarray:
        key = (marker_id, lo, hi)
        cache = self._level_cache
        if key not in cache:
            tex, _ = self._texture(marker_id)
            cache[key] = (lo + tex.astype(np.float32) * ((hi - lo) / 255.0)).astype(np.float32)
        return cache[key]


def facing_frames(centres_mm: np.ndarray, towards_mm: np.ndarray, up_hint=(1.0, 0.0, 0.0)) -> np.ndarray:
    """Rotations (n, 3, 3) of marker planes at ``centres_mm`` whose normal (-z of the plane, the printed
    side) faces the point ``towards_mm``: columns are the plane's x, y and z axes in the same frame."""
    out = []
    hint = np.asarray(up_hint, float)
    for c in np.asarray(centres_mm, float):
        front = np.asarray(towards_mm, float) - c
        z = -front / np.linalg.norm(front)  # plane +z points away from the viewer
        x = hint - (hint @ z) * z
        if np.linalg.norm(x) < 1e-6:
            x = np.array([0.0, 1.0, 0.0]) - z[1] * z
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        out.append(np.column_stack([x, y, z]))
    return np.asarray(out)
