"""AR scene document: meshes in the plan frame, template, paths, registration; the Zenoh queryable."""

from __future__ import annotations

import json
import socket
import threading
import time

import numpy as np
import pytest

from perception.ar.scene import (
    SceneError,
    ScenePublisher,
    build_scene,
    decode_mesh,
    image_to_plan,
    surfaces_from_dir,
)
from perception.imaging.phantom import make_phantom
from perception.imaging.pipeline import process_volume
from perception.imaging.surfaces import write_surfaces
from perception.settings import ArSettings, ImagingSettings
from rtctl.config import CONFIG_DIR
from rtctl.protocol.plan import Plan, Template, TemplateSettings

VERTEX_ATOL_MM = 1e-3  # float32 transport of mm coordinates


@pytest.fixture(scope="module")
def surfaces():
    ph = make_phantom(rows=96, columns=96, slices=24, pixel_mm=3.3, slice_mm=3.75, seed=2)
    return process_volume(ph.image, ImagingSettings(max_faces_per_structure=3000)).surfaces


@pytest.fixture(scope="module")
def template_and_plan():
    t = Template(TemplateSettings())
    return t, Plan.load(CONFIG_DIR / "plans" / "demo_plan.toml", t)


def test_scene_meshes_are_moved_into_the_plan_frame(surfaces, template_and_plan):
    template, plan = template_and_plan
    m = image_to_plan(ArSettings())
    doc = build_scene(surfaces, template, plan, m, None, max_faces=2000)
    assert [x["name"] for x in doc["meshes"]] == [s.name for s in surfaces]
    by_name = {s.name: s for s in surfaces}
    for mesh in doc["meshes"]:
        v, f = decode_mesh(mesh)
        assert len(f) == mesh["n_faces"] <= 2000
        assert len(v) == mesh["n_vertices"]
        assert f.max() < len(v)
        src = by_name[mesh["name"]]
        if len(src.faces) <= 2000:  # not decimated: exactly the transformed vertices
            np.testing.assert_allclose(v, src.vertices_mm @ m[:3, :3].T + m[:3, 3], atol=VERTEX_ATOL_MM)
    # the prostate ends up around the planned targets (behind hole GG at 50-70 mm depth)
    v, _ = decode_mesh(doc["meshes"][0])
    targets = plan.target_points_mm()
    assert np.linalg.norm(v.mean(axis=0) - targets.mean(axis=0)) < 15.0  # mm
    assert doc["frame"] == "plan" and doc["units"] == "mm"
    json.dumps(doc)  # serialisable as it is sent


def test_scene_template_and_paths(surfaces, template_and_plan):
    template, plan = template_and_plan
    doc = build_scene(surfaces[:1], template, plan)
    assert len(doc["template"]["holes"]) == 13 * 13
    hole_gg = next(h for h in doc["template"]["holes"] if h["name"] == "GG")
    np.testing.assert_allclose(hole_gg["entry_mm"], template.hole("G", "G").entry_mm)
    fg = next(p for p in doc["paths"] if p["hole"] == "FG")
    assert [t["name"] for t in fg["targets"]] == ["FG1", "FG2", "FG3", "FG4", "FG5"]
    np.testing.assert_allclose(fg["targets"][1]["point_mm"], plan.paths["FG"].target(2).point_mm)
    assert doc["registration"] is None


def test_surfaces_from_images_output_dir(surfaces, tmp_path):
    write_surfaces(surfaces, tmp_path)
    (tmp_path / "manifest.json").write_text(
        json.dumps({"structures": {s.name: {"stl": f"{s.name}.stl"} for s in surfaces}})
    )
    back = surfaces_from_dir(tmp_path)
    assert [s.name for s in back] == [s.name for s in surfaces]
    assert back[0].watertight
    with pytest.raises(SceneError, match="manifest"):
        surfaces_from_dir(tmp_path / "nowhere")
    (tmp_path / "manifest.json").write_text("{broken")
    with pytest.raises(SceneError, match="not an images manifest"):
        surfaces_from_dir(tmp_path)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.integration
def test_scene_queryable_serves_the_scene_and_follows_live_registration(surfaces, template_and_plan):
    import zenoh

    from rtctl.protocol.bus import BusSettings, Keys, zenoh_config
    from rtctl.protocol.messages import RegistrationLiveMessage, encode

    template, plan = template_and_plan
    doc = build_scene(surfaces, template, plan, max_faces=1500)
    bus, keys = BusSettings(), Keys("seed")
    ep = f"tcp/127.0.0.1:{_free_port()}"
    with zenoh.open(zenoh_config(bus, listen=[ep])) as s1, zenoh.open(zenoh_config(bus, connect=[ep])) as s2:
        pub = ScenePublisher(s1, keys, doc)
        try:

            def query():
                for reply in s2.get(keys.ar_scene, timeout=10.0):
                    if reply.ok is not None:
                        return json.loads(bytes(reply.ok.payload.to_bytes()))
                return None

            got = None
            deadline = time.monotonic() + 10.0
            while got is None and time.monotonic() < deadline:  # the peers need a moment to find each other
                got = query()
            assert got is not None, "no reply from seed/ar/scene"
            assert [m["name"] for m in got["meshes"]] == [m["name"] for m in doc["meshes"]]
            assert got["registration"] is None

            rot = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
            s2.put(keys.registration_live, b'{"not": "a registration"}')  # refused, changes nothing
            msg = RegistrationLiveMessage(
                time_s=time.time(),
                rotation=rot,
                translation_mm=[400.0, -100.0, 200.0],
                fre_mm=0.4,
                markers_used=6,
            )
            # a put before the subscription has propagated is lost: repeat it until the scene has it
            deadline = time.monotonic() + 10.0
            retry = threading.Event()  # never set: a timed wait between retries
            while pub.scene["registration"] is None and time.monotonic() < deadline:
                s2.put(keys.registration_live, encode(msg))
                retry.wait(0.05)
            assert pub.scene["registration"]["rotation"] == rot
            after = query()
            assert after["registration"]["translation_mm"] == [400.0, -100.0, 200.0]
            assert after["meshes"][0]["vertices_b64"] == got["meshes"][0]["vertices_b64"]
        finally:
            pub.close()
