"""Synthetic pelvic T2-weighted MRI with ground-truth labels.

Anatomy in the patient (LPS) frame, mm: x to the patient's left, y posterior,
z superior; the prostate sits at the centre of the volume.  Shapes are simple
solids of realistic size (prostate ~28 ml, bladder ~60 ml, rectum a curved
tube behind the prostate, femoral heads with necks, the pubic arch in front).

Intensities follow the T2 ordering (urine brightest, prostate intermediate-high,
muscle and fat intermediate, cortical bone and rectal gas low).  The image then
gets a partial-volume blur, a smooth multiplicative bias field, Rician noise
(magnitude of complex Gaussian noise, as in magnitude MRI) and salt-and-pepper
impulses, which the paper's median filter is there to remove.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from perception.imaging import BLADDER, FEMUR, PROSTATE, PUBIC_BONE, RECTUM
from perception.imaging.io import Volume

# T2-like tissue intensities, arbitrary units
INTENSITY_AU = {
    "air": 0.0,
    "soft_tissue": 350.0,
    PROSTATE: 600.0,
    BLADDER: 1000.0,
    RECTUM: 70.0,  # gas in the lumen
    FEMUR: 170.0,
    PUBIC_BONE: 170.0,
}
IMPULSE_HIGH_AU = 1500.0


@dataclass(frozen=True)
class Phantom:
    """The phantom image and its truth on the same grid."""

    image: Volume  # float32 intensities, au
    labels: Volume  # uint8 labels 0..5


def _grid(shape_zyx: tuple[int, int, int], spacing_xyz: tuple[float, float, float], origin_xyz: np.ndarray):
    nz, ny, nx = shape_zyx
    x = origin_xyz[0] + spacing_xyz[0] * np.arange(nx, dtype=np.float32)[None, None, :]
    y = origin_xyz[1] + spacing_xyz[1] * np.arange(ny, dtype=np.float32)[None, :, None]
    z = origin_xyz[2] + spacing_xyz[2] * np.arange(nz, dtype=np.float32)[:, None, None]
    return x, y, z


def _ellipsoid(x, y, z, centre, semi) -> np.ndarray:
    return ((x - centre[0]) / semi[0]) ** 2 + ((y - centre[1]) / semi[1]) ** 2 + (
        (z - centre[2]) / semi[2]
    ) ** 2 <= 1.0


def _capsule(x, y, z, a, b, radius_mm: float) -> np.ndarray:
    """Points within ``radius_mm`` of the segment a-b (mm)."""
    a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
    ab = b - a
    t = ((x - a[0]) * ab[0] + (y - a[1]) * ab[1] + (z - a[2]) * ab[2]) / float(ab @ ab)
    t = np.clip(t, 0.0, 1.0)
    d2 = (x - a[0] - t * ab[0]) ** 2 + (y - a[1] - t * ab[1]) ** 2 + (z - a[2] - t * ab[2]) ** 2
    return d2 <= radius_mm**2


def _polyline_tube(x, y, z, points: np.ndarray, radius_mm: float) -> np.ndarray:
    out = np.zeros(np.broadcast_shapes(x.shape, y.shape, z.shape), dtype=bool)
    for a, b in zip(points[:-1], points[1:], strict=False):
        out |= _capsule(x, y, z, a, b, radius_mm)
    return out


def truth_labels(
    shape_zyx: tuple[int, int, int], spacing_xyz: tuple[float, float, float], origin_xyz: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth label map (nz, ny, nx) uint8 and the body mask (bool)."""
    x, y, z = _grid(shape_zyx, spacing_xyz, origin_xyz)
    labels = np.zeros(shape_zyx, dtype=np.uint8)
    body = (x / 145.0) ** 2 + ((y - 5.0) / 105.0) ** 2 <= 1.0
    body = np.broadcast_to(body, shape_zyx)

    # rectum: a tube behind the prostate, bending backwards as it rises
    zs = np.linspace(-80.0, 80.0, 17, dtype=np.float32)
    rectum_axis = np.stack([np.zeros_like(zs), 34.0 + 0.002 * zs**2, zs], axis=1)
    rectum = _polyline_tube(x, y, z, rectum_axis, 12.0)
    # pubic arch in front of the prostate
    xs = np.linspace(-55.0, 55.0, 12, dtype=np.float32)
    arch = np.stack([xs, -50.0 + 0.005 * xs**2, np.full_like(xs, -14.0)], axis=1)
    pubic = _polyline_tube(x, y, z, arch, 9.0)
    femur = np.zeros(shape_zyx, dtype=bool)
    for side in (-1.0, 1.0):
        head = (side * 88.0, 0.0, 5.0)
        femur |= _ellipsoid(x, y, z, head, (23.0, 23.0, 23.0))
        femur |= _capsule(x, y, z, head, (side * 122.0, 15.0, -70.0), 14.0)
    bladder = _ellipsoid(x, y, z, (0.0, -8.0, 27.0), (32.0, 28.0, 17.0))
    prostate = _ellipsoid(x, y, z, (0.0, 0.0, -10.0), (22.0, 17.0, 18.0))

    # later assignments win where solids touch
    for value, mask in (
        (RECTUM, rectum),
        (PUBIC_BONE, pubic),
        (FEMUR, femur),
        (BLADDER, bladder),
        (PROSTATE, prostate),
    ):
        labels[mask & body] = value
    return labels, np.ascontiguousarray(body)


def make_phantom(
    rows: int = 256,
    columns: int = 256,
    slices: int = 60,
    pixel_mm: float = 1.25,
    slice_mm: float = 1.5,
    noise_sigma_au: float = 25.0,
    salt_pepper_fraction: float = 0.01,
    bias_fraction: float = 0.10,
    blur_vox: float = 0.5,
    seed: int = 6,
) -> Phantom:
    """Build the phantom; the grid is centred on the prostate region at (0, 0, 0) mm.

    Returns
    -------
    Phantom
        ``image`` (slices, rows, columns) float32 in au, ``labels`` uint8 with
        0 background, 1 prostate, 2 bladder, 3 rectum, 4 femur, 5 pubic bone.
    """
    for name, v in (("rows", rows), ("columns", columns), ("slices", slices)):
        if int(v) < 8:
            raise ValueError(f"phantom {name} must be >= 8, got {v}")
    shape = (int(slices), int(rows), int(columns))
    spacing = (float(pixel_mm), float(pixel_mm), float(slice_mm))
    origin = -0.5 * (np.array([columns, rows, slices], dtype=float) - 1.0) * np.array(spacing)
    labels, body = truth_labels(shape, spacing, origin)
    rng = np.random.default_rng(seed)

    image = np.where(body, INTENSITY_AU["soft_tissue"], INTENSITY_AU["air"]).astype(np.float32)
    for value in (PROSTATE, BLADDER, RECTUM, FEMUR, PUBIC_BONE):
        image[labels == value] = INTENSITY_AU[value]
    if blur_vox > 0:
        # the PSF is isotropic in mm; express it in voxels per axis (z, y, x)
        image = ndimage.gaussian_filter(image, sigma=(blur_vox * pixel_mm / slice_mm, blur_vox, blur_vox))

    if bias_fraction > 0:
        x, y, z = _grid(shape, spacing, origin)
        ext = np.array([columns * pixel_mm, rows * pixel_mm, slices * slice_mm], dtype=np.float32)
        ph = rng.uniform(0, 2 * np.pi, size=3)
        field = np.cos(np.pi * x / ext[0] + ph[0]) * np.cos(np.pi * y / ext[1] + ph[1]) + 0.5 * np.cos(
            np.pi * z / ext[2] + ph[2]
        )
        field /= max(float(np.abs(field).max()), 1e-6)
        image *= 1.0 + bias_fraction * field

    if noise_sigma_au > 0:
        n1 = rng.normal(0.0, noise_sigma_au, size=shape).astype(np.float32)
        n2 = rng.normal(0.0, noise_sigma_au, size=shape).astype(np.float32)
        image = np.sqrt((image + n1) ** 2 + n2**2)

    if salt_pepper_fraction > 0:
        hit = rng.random(shape) < salt_pepper_fraction
        salt = rng.random(shape) < 0.5
        image[hit & salt] = IMPULSE_HIGH_AU
        image[hit & ~salt] = 0.0

    direction = np.eye(3)
    return Phantom(
        image=Volume(image.astype(np.float32), spacing, tuple(origin), direction),
        labels=Volume(labels, spacing, tuple(origin), direction),
    )


def phantom_from_settings(imaging) -> Phantom:
    """:func:`make_phantom` with the [perception.imaging] phantom_* values."""
    return make_phantom(
        rows=imaging.phantom_rows,
        columns=imaging.phantom_columns,
        slices=imaging.phantom_slices,
        pixel_mm=imaging.phantom_pixel_mm,
        slice_mm=imaging.phantom_slice_mm,
        noise_sigma_au=imaging.phantom_noise_sigma_au,
        salt_pepper_fraction=imaging.phantom_salt_pepper_fraction,
        bias_fraction=imaging.phantom_bias_fraction,
        blur_vox=imaging.phantom_blur_vox,
        seed=imaging.phantom_seed,
    )


def make_foreign_pelvis(
    rows: int = 200,
    columns: int = 200,
    slices: int = 48,
    pixel_mm: float = 1.5,
    slice_mm: float = 3.0,
    noise_sigma_au: float = 40.0,
    bias_strength: float = 0.3,
    seed: int = 1,
) -> Phantom:
    """A pelvis as another program would make it: the same anatomy, other image physics.

    Intensities differ from :data:`INTENSITY_AU` (tissue 260, prostate 520, urine 880 au),
    femur and pubic bone share one intensity (120 au) and the rectal gas (40 au) sinks into it
    once the Rician noise (``noise_sigma_au``) lifts it, so gas and bone make one dark peak;
    the gain field is an exponential of a tilted linear-plus-saddle form (``bias_strength`` in
    log units at the volume's corners), not the cosines of :func:`make_phantom`; no impulses.
    """
    shape = (int(slices), int(rows), int(columns))
    spacing = (float(pixel_mm), float(pixel_mm), float(slice_mm))
    origin = -0.5 * (np.array([columns, rows, slices], dtype=float) - 1.0) * np.array(spacing)
    labels, body = truth_labels(shape, spacing, origin)
    levels = {PROSTATE: 520.0, BLADDER: 880.0, RECTUM: 40.0, FEMUR: 120.0, PUBIC_BONE: 120.0}
    image = np.where(body, 260.0, 0.0).astype(np.float32)
    for value, level in levels.items():
        image[labels == value] = level
    image = ndimage.gaussian_filter(image, sigma=(0.4, 0.8, 0.8))
    nz, ny, nx = shape
    z, y, x = np.meshgrid(
        np.linspace(-1, 1, nz, dtype=np.float32),
        np.linspace(-1, 1, ny, dtype=np.float32),
        np.linspace(-1, 1, nx, dtype=np.float32),
        indexing="ij",
    )
    image *= np.exp(bias_strength * (0.8 * x + 0.5 * y - 0.3 * z + 0.4 * x * y))
    rng = np.random.default_rng(seed)
    n1 = rng.normal(0.0, noise_sigma_au, size=shape).astype(np.float32)
    n2 = rng.normal(0.0, noise_sigma_au, size=shape).astype(np.float32)
    image = np.sqrt((image + n1) ** 2 + n2**2)
    direction = np.eye(3)
    return Phantom(
        image=Volume(image.astype(np.float32), spacing, tuple(origin), direction),
        labels=Volume(labels, spacing, tuple(origin), direction),
    )
