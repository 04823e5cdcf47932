"""Semi-automatic segmentation: box and seed prompts, region growing, prompt files and their errors."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from perception.imaging import BLADDER, PROSTATE
from perception.imaging.io import Volume
from perception.imaging.semiauto import (
    PromptError,
    make_prompt,
    parse_prompt,
    read_prompts,
    segment_semiauto,
)

SPACING = (0.7, 0.7, 3.0)
DIRECTION = Rotation.from_euler("x", 15.0, degrees=True).as_matrix()


def _scene():
    """An oblique T2-like volume: an ellipsoidal gland (textured) below a homogeneous bright bladder."""
    shape = (20, 110, 120)
    origin = (-42.0, -38.0, -30.0)
    vol = Volume(np.zeros(shape, np.float32), SPACING, origin, DIRECTION)
    nz, ny, nx = shape
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    p = vol.index_to_physical(np.stack([i, j, k], -1).reshape(-1, 3)).reshape(nz, ny, nx, 3)
    gland_c, gland_s = np.array([0.0, 0.0, -5.0]), np.array([20.0, 15.0, 16.0])
    bladder_c, bladder_s = np.array([0.0, -6.0, 22.0]), np.array([22.0, 16.0, 9.0])
    gland = (((p - gland_c) / gland_s) ** 2).sum(-1) <= 1.0
    bladder = ((((p - bladder_c) / bladder_s) ** 2).sum(-1) <= 1.0) & ~gland
    rng = np.random.default_rng(5)
    arr = rng.normal(350.0, 30.0, shape).astype(np.float32)  # muscle and fat
    arr[gland] = rng.normal(450.0, 120.0, int(gland.sum()))  # heterogeneous zones
    arr[bladder] = rng.normal(1000.0, 25.0, int(bladder.sum()))  # urine
    return vol.with_array(arr), gland, bladder, (gland_c, gland_s), bladder_c


def _dice(a, b) -> float:
    return float(2 * (a & b).sum() / (a.sum() + b.sum()))


def test_box_prompt_recovers_an_ellipsoidal_gland_and_reports_its_volume():
    vol, gland, _bladder, (c, s), _ = _scene()
    res = segment_semiauto(vol, [make_prompt("Prostate", box_mm=(c - s, c + s), method="box")])
    mask = res.labels.array == PROSTATE
    assert _dice(mask, gland) >= 0.97
    assert res.volumes_ml["prostate"] == pytest.approx(gland.sum() * vol.voxel_ml, rel=0.03)
    assert res.methods == {"prostate": "box"}
    # a box that is off by 5 mm on every side still overlaps, but measurably worse
    off = segment_semiauto(vol, [make_prompt("prostate", box_mm=(c - s + 5.0, c + s + 5.0), method="box")])
    assert 0.5 < _dice(off.labels.array == PROSTATE, gland) < 0.9


def test_box_edge_is_the_default_and_finds_the_gland_in_a_box_drawn_too_large():
    """The gland's edge, not the box, sets the contour in plane: a box 4 mm too wide on each side."""
    vol, gland, _bladder, (c, s), _ = _scene()
    big = (c - s - [4.0, 4.0, 0.0], c + s + [4.0, 4.0, 0.0])
    edge = segment_semiauto(vol, [make_prompt("prostate", box_mm=big)])
    ellipsoid = segment_semiauto(vol, [make_prompt("prostate", box_mm=big, method="box")])
    assert edge.methods == {"prostate": "box-edge"}
    d_edge = _dice(edge.labels.array == PROSTATE, gland)
    d_ell = _dice(ellipsoid.labels.array == PROSTATE, gland)
    assert d_edge >= 0.9
    assert d_edge > d_ell + 0.05
    assert edge.volumes_ml["prostate"] == pytest.approx(gland.sum() * vol.voxel_ml, rel=0.12)
    # the tight box: the edge stays on the gland
    tight = segment_semiauto(vol, [make_prompt("prostate", box_mm=(c - s, c + s))])
    assert _dice(tight.labels.array == PROSTATE, gland) >= 0.93


def test_seed_grows_the_homogeneous_bladder_and_the_first_prompt_keeps_shared_voxels():
    vol, gland, bladder, (c, s), bladder_c = _scene()
    res = segment_semiauto(
        vol,
        [
            make_prompt("prostate", box_mm=(c - s, c + s)),
            make_prompt("bladder", seed_mm=bladder_c, method="grow"),
        ],
    )
    assert res.methods == {"prostate": "box-edge", "bladder": "grow"}
    assert _dice(res.labels.array == BLADDER, bladder) >= 0.9
    assert not ((res.labels.array == BLADDER) & (res.labels.array == PROSTATE)).any()


def test_seed_only_gives_the_typical_gland_at_the_seed():
    vol, gland, _b, (c, _s), _ = _scene()
    res = segment_semiauto(vol, [make_prompt("prostate", seed_mm=c)])
    mask = res.labels.array == PROSTATE
    assert res.methods == {"prostate": "seed"}
    centroid = vol.index_to_physical(np.argwhere(mask)[:, ::-1].mean(axis=0)[None])[0]
    np.testing.assert_allclose(centroid, c, atol=2.0)  # mm
    assert _dice(mask, gland) > 0.6


def test_prompt_text_and_file(tmp_path):
    p = parse_prompt("prostate:box=-20,-15,-21,20,15,11")
    assert p.box_mm == ((-20.0, -15.0, -21.0), (20.0, 15.0, 11.0)) and p.chosen_method == "box-edge"
    assert parse_prompt("bladder:seed=0,-6,22:grow").chosen_method == "grow"
    f = tmp_path / "prompts.toml"
    f.write_text(
        '[[structure]]\nname = "prostate"\nbox_mm = [[20, 15, 11], [-20, -15, -21]]\n'
        '[[structure]]\nname = "Urinary Bladder"\nseed_mm = [0, -6, 22]\nmethod = "grow"\n'
    )
    ps = read_prompts(f)
    assert [q.structure for q in ps] == ["prostate", "bladder"]
    assert ps[0].box_mm[0] == (-20.0, -15.0, -21.0)  # corners sorted


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("prostate", "write STRUCTURE:box"),
        ("tumour:seed=0,0,0", "unknown structure"),
        ("prostate:box=1,2,3", "6 numbers"),
        ("prostate:box=0,0,0,1,40,40", "every side must be >= 2 mm"),
        ("prostate:seed=0,0,nan", "finite"),
        ("prostate:seed=0,0,0:snake", "method must be one of"),
        ("prostate:seed=0,0,0:box", "needs box_mm"),
        ("prostate:cube=0,0,0", "neither box nor seed"),
    ],
)
def test_bad_prompts_are_refused_with_what_was_wrong(text, message):
    with pytest.raises(PromptError, match=message):
        parse_prompt(text)


def test_bad_prompt_file_and_prompts_outside_the_image(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text('[[structure]]\nname = "prostate"\nbox = [[0, 0, 0], [1, 1, 1]]\n')
    with pytest.raises(PromptError, match="unknown keys"):
        read_prompts(f)
    f.write_text("not = [toml")
    with pytest.raises(PromptError, match="not valid TOML"):
        read_prompts(f)
    vol, *_ = _scene()
    with pytest.raises(PromptError, match="outside the image"):
        segment_semiauto(vol, [make_prompt("prostate", box_mm=((500, 500, 500), (520, 520, 520)))])
    with pytest.raises(PromptError, match="outside the image"):
        segment_semiauto(vol, [make_prompt("bladder", seed_mm=(500, 0, 0), method="grow")])
    with pytest.raises(PromptError, match="no prompts"):
        segment_semiauto(vol, [])
