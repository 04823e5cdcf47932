"""Surfaces: marching cubes in the plan frame, volume-preserving smoothing, face budget, GLB/STL export."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from perception.imaging.io import Volume, read_volume
from perception.imaging.surfaces import scene_glb, surface_of, surfaces_from_labels, write_surfaces

RADIUS_MM = 20.0


def _sphere(direction=None, origin=(10.0, -20.0, 30.0), spacing=(1.0, 1.0, 1.5)):
    n = (40, 60, 60)  # z, y, x
    z, y, x = np.indices(n).astype(float)
    c = np.array([30.0, 30.0, 20.0])  # x, y, z index of the centre
    d2 = ((x - c[0]) * spacing[0]) ** 2 + ((y - c[1]) * spacing[1]) ** 2 + ((z - c[2]) * spacing[2]) ** 2
    mask = d2 <= RADIUS_MM**2
    direction = np.eye(3) if direction is None else np.asarray(direction)
    vol = Volume(mask.astype(np.uint8), spacing, origin, direction)
    return mask, vol, vol.index_to_physical(c[None])[0]


def test_sphere_surface_is_watertight_with_the_right_volume_and_place():
    mask, vol, centre = _sphere(direction=Rotation.from_euler("zyx", [30, 10, -20], degrees=True).as_matrix())
    s = surface_of(mask, vol, "prostate", smoothing_iterations=10)
    assert s.watertight
    analytic_ml = 4.0 / 3.0 * math.pi * RADIUS_MM**3 / 1000.0
    assert s.volume_ml == pytest.approx(analytic_ml, rel=0.03)  # 3 % of the sphere's volume
    np.testing.assert_allclose(
        s.vertices_mm.mean(axis=0), centre, atol=0.3
    )  # mm: placed by origin + direction
    r = np.linalg.norm(s.vertices_mm - centre, axis=1)
    assert np.abs(r - RADIUS_MM).max() < 1.5  # mm: within a voxel of the true surface
    # outward normals: the mesh volume is positive, face normals point away from the centre
    m = trimesh.Trimesh(s.vertices_mm, s.faces, process=False)
    assert np.mean(np.sum(m.face_normals * (m.triangles_center - centre), axis=1) > 0) > 0.99


def test_taubin_keeps_volume_where_laplacian_shrinks():
    mask, vol, _ = _sphere()
    raw = surface_of(mask, vol, "x", smoothing_iterations=0, max_faces=10**6)
    taubin = surface_of(mask, vol, "x", smoothing_iterations=30, max_faces=10**6)
    lap = trimesh.Trimesh(raw.vertices_mm, raw.faces)
    trimesh.smoothing.filter_laplacian(lap, lamb=0.5, iterations=30, volume_constraint=False)
    assert abs(taubin.volume_ml - raw.volume_ml) / raw.volume_ml < 0.01
    assert (raw.volume_ml - lap.volume / 1000.0) / raw.volume_ml > 0.02  # the reason Laplacian is not used


def test_face_budget_is_respected_and_stays_watertight():
    mask, vol, _ = _sphere()
    s = surface_of(mask, vol, "bladder", max_faces=2000)
    assert len(s.faces) <= 2000
    assert s.watertight


def test_structure_touching_the_volume_edge_is_closed():
    mask = np.zeros((10, 20, 20), bool)
    mask[:, 5:15, 5:15] = True  # runs through every slice
    s = surface_of(mask, Volume(mask.astype(np.uint8), (1.0, 1.0, 1.0), (0, 0, 0), np.eye(3)), "rectum")
    assert s.watertight


def test_empty_structure_and_mismatched_grid_are_refused():
    vol = Volume(np.zeros((4, 4, 4), np.uint8), (1.0, 1.0, 1.0), (0, 0, 0), np.eye(3))
    with pytest.raises(ValueError, match="empty"):
        surface_of(np.zeros((4, 4, 4), bool), vol, "prostate")
    with pytest.raises(ValueError, match="shape"):
        surface_of(np.ones((3, 4, 4), bool), vol, "prostate")


def test_glb_scene_has_named_coloured_nodes_and_stl_per_structure(tmp_path):
    labels = np.zeros((30, 40, 40), np.uint8)
    labels[5:15, 5:20, 5:20] = 1
    labels[16:28, 10:30, 10:30] = 2
    vol = Volume(labels, (1.0, 1.0, 1.5), (0, 0, 0), np.eye(3))
    surfaces = surfaces_from_labels(vol)
    assert [s.name for s in surfaces] == ["prostate", "bladder"]
    paths = write_surfaces(surfaces, tmp_path)
    scene = trimesh.load(paths["scene"])
    assert set(scene.geometry) == {"prostate", "bladder"}
    assert {"prostate", "bladder"} <= set(scene.graph.nodes)
    colour = scene.geometry["prostate"].visual.material.baseColorFactor
    assert tuple(int(c) for c in colour[:3]) == surfaces[0].colour[:3]
    stl = trimesh.load(paths["prostate"])
    assert stl.is_watertight
    assert len(scene_glb(surfaces)) > 1000


def test_images_command_on_a_small_phantom(tmp_path):
    cfg = tmp_path / "small.toml"
    cfg.write_text(
        "[perception.imaging]\nphantom_rows = 128\nphantom_columns = 128\nphantom_slices = 30\n"
        "phantom_pixel_mm = 2.5\nphantom_slice_mm = 3.0\n"
    )
    out = tmp_path / "out"
    ph, truth = tmp_path / "t2.nii.gz", tmp_path / "truth.nii.gz"
    cmd = [sys.executable, "-m", "rtctl.cli", "images"]
    r = subprocess.run(
        cmd + ["--write-phantom", str(ph), "--write-phantom-truth", str(truth), "--config", str(cfg)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    r = subprocess.run(
        cmd
        + [
            str(ph),
            "--out",
            str(out),
            "--truth",
            str(truth),
            "--labels-out",
            str(tmp_path / "labels.nii.gz"),
            "--config",
            str(cfg),
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert "Dice" in r.stdout and "pubic_bone" in r.stdout
    manifest = json.loads((out / "manifest.json").read_text())
    assert set(manifest["structures"]) == {"prostate", "bladder", "rectum", "femur", "pubic_bone"}
    assert all(s["dice"] > 0.8 for s in manifest["structures"].values())  # 2.5 mm voxels: coarse
    labels = read_volume(tmp_path / "labels.nii.gz")
    src = read_volume(ph)
    assert labels.array.shape == src.array.shape
    np.testing.assert_allclose(labels.origin_mm, src.origin_mm, atol=1e-4)
    # a corrupt input is a clear error, nothing written
    bad = tmp_path / "bad.nrrd"
    bad.write_text("NRRD0004\ngarbage")
    r = subprocess.run(
        cmd + [str(bad), "--out", str(tmp_path / "none")], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 1 and "bad.nrrd" in r.stderr
    assert not (tmp_path / "none").exists()
