"""Organ surfaces: marching cubes per structure, Taubin smoothing, face budget, export.

Vertices are in the image's patient frame (LPS) in mm: marching cubes runs on the
voxel grid with the voxel spacing, and the volume's origin and direction
place the result.  Taubin's lambda/mu smoothing removes the voxel staircase
without the shrinkage of plain Laplacian smoothing.  A quadric decimation
(fast-simplification) keeps each mesh inside the face budget.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from perception.imaging import COLOURS, STRUCTURES
from perception.imaging.io import Volume

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class OrganSurface:
    """One structure's surface.

    Attributes
    ----------
    name : str
    vertices_mm : (n, 3) float, patient (image) frame, mm
    faces : (m, 3) int, counter-clockwise seen from outside
    watertight : bool
    volume_ml : float
        Enclosed volume of the mesh (NaN when not watertight).
    """

    name: str
    vertices_mm: np.ndarray
    faces: np.ndarray
    watertight: bool
    volume_ml: float

    @property
    def colour(self) -> tuple[int, int, int, int]:
        return COLOURS.get(self.name, (200, 200, 200, 255))

    def to_trimesh(self):
        import trimesh

        mesh = trimesh.Trimesh(self.vertices_mm, self.faces, process=False)
        mesh.visual = trimesh.visual.TextureVisuals(
            material=trimesh.visual.material.PBRMaterial(
                name=self.name,
                baseColorFactor=[c / 255.0 for c in self.colour],
                metallicFactor=0.0,
                roughnessFactor=0.8,
                alphaMode="BLEND" if self.colour[3] < 255 else "OPAQUE",
            )
        )
        return mesh


def surface_of(
    mask: np.ndarray,
    volume: Volume,
    name: str,
    smoothing_iterations: int = 10,
    taubin_lambda: float = 0.5,
    taubin_mu: float = -0.53,
    max_faces: int = 20000,
) -> OrganSurface:
    """Surface of one binary structure.

    ``smoothing_iterations`` lambda/mu pairs of Taubin smoothing, lambda > 0 and
    mu < -lambda in Taubin's notation; then decimation to ``max_faces``.

    Parameters
    ----------
    mask : (nz, ny, nx) bool
        The structure on ``volume``'s grid.
    volume : Volume
        Grid geometry (spacing, origin, direction).
    """
    import trimesh
    from skimage.measure import marching_cubes

    if mask.shape != volume.array.shape:
        raise ValueError(f"mask shape {mask.shape} does not match the volume grid {volume.array.shape}")
    idx = np.argwhere(mask)
    if idx.size == 0:
        raise ValueError(f"structure {name!r} is empty: no voxels to mesh")
    lo = idx.min(axis=0)
    hi = idx.max(axis=0) + 1
    # one empty voxel of padding on every side closes the surface where the organ meets the volume's edge
    sub = np.pad(mask[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]], 1).astype(np.float32)
    sx, sy, sz = volume.spacing_mm
    verts_zyx, faces, _n, _v = marching_cubes(sub, level=0.5, spacing=(1.0, 1.0, 1.0), allow_degenerate=False)
    ijk_xyz = verts_zyx[:, ::-1] + (lo[::-1] - 1)
    verts = volume.index_to_physical(ijk_xyz)
    faces = faces.astype(np.int64)
    # skimage orders faces by the array axes (z, y, x); reversing the axes and a left-handed
    # direction matrix each flip the winding
    if np.linalg.det(np.asarray(volume.direction)) > 0:
        faces = faces[:, ::-1]

    mesh = trimesh.Trimesh(verts, faces, process=True)
    if smoothing_iterations > 0:
        # trimesh takes nu > 0 (it subtracts nu * Laplacian) and counts a lambda and a mu step as two
        trimesh.smoothing.filter_taubin(
            mesh, lamb=taubin_lambda, nu=-taubin_mu, iterations=2 * smoothing_iterations
        )
    if len(mesh.faces) > max_faces:
        import fast_simplification

        v, f = fast_simplification.simplify(
            np.asarray(mesh.vertices, np.float64),
            np.asarray(mesh.faces, np.int64),
            1.0 - max_faces / len(mesh.faces),
        )
        mesh = trimesh.Trimesh(v, f, process=True)
    watertight = bool(mesh.is_watertight)
    if watertight and mesh.volume < 0:
        mesh.invert()
    vol_ml = float(mesh.volume) / 1000.0 if watertight else float("nan")
    if not watertight:
        log.warning("surface of %s is not watertight", name)
    return OrganSurface(name, np.asarray(mesh.vertices), np.asarray(mesh.faces), watertight, vol_ml)


def surfaces_from_labels(labels: Volume, on_structure=None, **kwargs) -> list[OrganSurface]:
    """One :class:`OrganSurface` per structure present in the label map (labels 1..5).

    ``on_structure(name)`` is called after each structure (progress display).
    """
    out = []
    for value, name in STRUCTURES.items():
        mask = labels.array == value
        if mask.any():
            out.append(surface_of(mask, labels, name, **kwargs))
        else:
            log.warning("structure %s absent from the label map; no surface", name)
        if on_structure:
            on_structure(name)
    return out


def scene_glb(surfaces: list[OrganSurface]) -> bytes:
    """A GLB scene with one named, coloured node per structure (units: mm, patient frame)."""
    import trimesh

    scene = trimesh.Scene()
    for s in surfaces:
        scene.add_geometry(s.to_trimesh(), node_name=s.name, geom_name=s.name)
    return scene.export(file_type="glb")


def write_surfaces(surfaces: list[OrganSurface], out_dir: str | Path) -> dict[str, Path]:
    """Write ``scene.glb`` and ``<name>.stl`` per structure into ``out_dir``; returns the paths by name."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    for s in surfaces:
        p = out_dir / f"{s.name}.stl"
        s.to_trimesh().export(p, file_type="stl")
        paths[s.name] = p
    glb = out_dir / "scene.glb"
    glb.write_bytes(scene_glb(surfaces))
    paths["scene"] = glb
    return paths


def surface_distances_mm(
    a_vertices_mm: np.ndarray,
    a_faces: np.ndarray,
    b_vertices_mm: np.ndarray,
    b_faces: np.ndarray,
    samples_per_mm2: float = 20.0,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Distances (mm) from points spread over surface a to surface b, and from b's points to a.

    Each surface is sampled uniformly by area (``samples_per_mm2``, 20 = points ~0.2 mm apart) and a
    point's distance is to the nearest sample of the other surface, so it overstates the true
    point-to-surface distance by at most about half that spacing.
    """
    import trimesh
    from scipy.spatial import cKDTree

    def samples(v, f, n_seed):
        mesh = trimesh.Trimesh(v, f, process=False)
        n = int(max(1000, min(2_000_000, mesh.area * samples_per_mm2)))
        pts, _ = trimesh.sample.sample_surface(mesh, n, seed=n_seed)
        return np.vstack([pts, np.asarray(v)])

    pa, pb = samples(a_vertices_mm, a_faces, seed), samples(b_vertices_mm, b_faces, seed + 1)
    return cKDTree(pb).query(pa)[0], cKDTree(pa).query(pb)[0]


def label_boundary_mesh(mask: np.ndarray, volume: Volume) -> tuple[np.ndarray, np.ndarray]:
    """The unsmoothed marching-cubes boundary of a mask, in patient mm: the label's own surface."""
    from skimage.measure import marching_cubes

    v, f, _n, _v = marching_cubes(np.pad(mask, 1).astype(np.float32), level=0.5)
    return volume.index_to_physical(v[:, ::-1] - 1.0), f.astype(np.int64)
