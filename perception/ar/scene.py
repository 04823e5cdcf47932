"""The AR scene: organ meshes, template, needle paths, targets and registration, in the plan frame (mm).

The scene is one JSON document (:func:`build_scene`), served by
:class:`ScenePublisher` as the Zenoh queryable ``seed/ar/scene``: a headset
or the browser bridge asks for it when it starts.  Mesh arrays travel as
base64 of little-endian float32 vertices (n, 3) and uint32 faces (m, 3),
which a client turns into GPU buffers without parsing numbers one by one.
The registration part follows seed/registration/live, so a client that asks
later gets the latest transform.
"""

from __future__ import annotations

import base64
import json
import logging
import threading
import time
from pathlib import Path

import numpy as np

from perception.imaging import COLOURS, STRUCTURES
from perception.imaging.surfaces import OrganSurface
from rtctl.protocol.messages import MessageError, RegistrationLiveMessage, decode
from rtctl.protocol.plan import Plan, Template

log = logging.getLogger(__name__)

SCENE_VERSION = 1
REPO_ROOT = Path(__file__).resolve().parents[2]


class SceneError(ValueError):
    """Scene inputs that cannot be used (missing meshes, bad manifest)."""


def _b64(arr: np.ndarray, dtype: str) -> str:
    return base64.b64encode(np.ascontiguousarray(arr, dtype=dtype).tobytes()).decode("ascii")


def decode_mesh(mesh: dict) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (n, 3) float32 mm and faces (m, 3) uint32 of a scene mesh entry."""
    v = np.frombuffer(base64.b64decode(mesh["vertices_b64"]), dtype="<f4").reshape(-1, 3)
    f = np.frombuffer(base64.b64decode(mesh["faces_b64"]), dtype="<u4").reshape(-1, 3)
    return v, f


def image_to_plan(ar) -> np.ndarray:
    """4 x 4 MRI-frame -> plan-frame transform from [perception.ar] (mm)."""
    from scipy.spatial.transform import Rotation

    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec(ar.image_to_plan_rotvec_rad).as_matrix()
    m[:3, 3] = ar.image_to_plan_translation_mm
    return m


def surfaces_from_dir(out_dir: str | Path) -> list[OrganSurface]:
    """Organ surfaces from an ``rtctl images`` output directory (manifest.json + STL per structure)."""
    import trimesh

    out_dir = Path(out_dir)
    try:
        manifest = json.loads((out_dir / "manifest.json").read_text())
        entries = manifest["structures"]
    except FileNotFoundError:
        raise SceneError(
            f"{out_dir}: no manifest.json (run `rtctl images INPUT --out {out_dir}` first)"
        ) from None
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise SceneError(f"{out_dir}/manifest.json is not an images manifest ({exc})") from None
    out = []
    for name, entry in entries.items():
        path = out_dir / str(entry.get("stl", f"{name}.stl"))
        try:
            mesh = trimesh.load(path, file_type="stl", force="mesh")
        except (OSError, ValueError) as exc:
            raise SceneError(f"{path}: cannot read the mesh ({exc})") from None
        out.append(
            OrganSurface(
                name,
                np.asarray(mesh.vertices),
                np.asarray(mesh.faces),
                bool(mesh.is_watertight),
                float(mesh.volume) / 1000.0,
            )
        )
    return out


def phantom_surfaces(imaging) -> list[OrganSurface]:
    """Run the imaging pipeline on the configured phantom (the demo's default organs)."""
    from perception.imaging.phantom import phantom_from_settings
    from perception.imaging.pipeline import process_volume

    return process_volume(phantom_from_settings(imaging).image, imaging).surfaces


def _decimated(s: OrganSurface, max_faces: int) -> tuple[np.ndarray, np.ndarray]:
    if len(s.faces) <= max_faces:
        return s.vertices_mm, s.faces
    import fast_simplification

    return fast_simplification.simplify(
        np.asarray(s.vertices_mm, np.float64), np.asarray(s.faces, np.int64), 1.0 - max_faces / len(s.faces)
    )


def build_scene(
    surfaces: list[OrganSurface],
    template=None,
    plan=None,
    image_to_plan_mm: np.ndarray | None = None,
    registration: dict | None = None,
    max_faces: int = 8000,
    xr_max_faces: int | None = None,
) -> dict:
    """The scene document.

    Parameters
    ----------
    surfaces : organ surfaces in the image frame (mm)
    template : rtctl.protocol.plan.Template or None
    plan : rtctl.protocol.plan.Plan or None
    image_to_plan_mm : (4, 4) transform applied to the mesh vertices (default identity)
    registration : {"rotation": 3x3, "translation_mm": 3, ...} plan -> robot base, or None
    xr_max_faces : a lighter copy of each mesh above this many faces (``xr_vertices_b64`` /
        ``xr_faces_b64``) for the headset's immersive mode, which redraws every organ in every frame;
        None = none
    """
    m = np.eye(4) if image_to_plan_mm is None else np.asarray(image_to_plan_mm, float)
    meshes = []
    for s in surfaces:
        v, f = _decimated(s, max_faces)
        v = np.asarray(v) @ m[:3, :3].T + m[:3, 3]
        entry = {
            "name": s.name,
            "colour_rgba": list(COLOURS.get(s.name, s.colour)),
            "n_vertices": int(len(v)),
            "n_faces": int(len(f)),
            "vertices_b64": _b64(v, "<f4"),
            "faces_b64": _b64(f, "<u4"),
        }
        if xr_max_faces is not None and len(f) > xr_max_faces:
            xv, xf = _decimated(s, xr_max_faces)
            xv = np.asarray(xv) @ m[:3, :3].T + m[:3, 3]
            entry.update(
                xr_n_faces=int(len(xf)), xr_vertices_b64=_b64(xv, "<f4"), xr_faces_b64=_b64(xf, "<u4")
            )
        meshes.append(entry)
    scene: dict = {
        "version": SCENE_VERSION,
        "frame": "plan",
        "units": "mm",
        "time_s": time.time(),
        "meshes": meshes,
        "structures": list(STRUCTURES.values()),
    }
    if template is not None:
        scene["template"] = {
            "holes": [{"name": h.name, "entry_mm": h.entry_mm.tolist()} for h in template.holes()],
            "columns": template.columns,
            "rows": template.rows,
            "pitch_mm": template.pitch_mm,
            "thickness_mm": template.thickness_mm,
            "origin_mm": template.origin_mm.tolist(),
            "column_direction": template.column_direction.tolist(),
            "row_direction": template.row_direction.tolist(),
            "needle_axis": template.needle_axis.tolist(),
        }
    scene["paths"] = []
    if plan is not None:
        for hole, path in plan.paths.items():
            targets = [path.target(i) for i in range(1, len(path.depths_mm) + 1)]
            scene["paths"].append(
                {
                    "hole": hole,
                    "entry_mm": path.hole.entry_mm.tolist(),
                    "axis": path.axis.tolist(),
                    "targets": [
                        {
                            "name": t.name,
                            "depth_index": t.depth_index,
                            "depth_mm": t.depth_mm,
                            "point_mm": t.point_mm.tolist(),
                        }
                        for t in targets
                    ],
                }
            )
    scene["registration"] = registration
    return scene


def scene_from_config(cfg) -> dict:
    """The scene of a configuration: organs ([perception.ar] scene_dir, else the phantom), template, plan."""
    ar = cfg.perception.ar
    surfaces = surfaces_from_dir(ar.scene_dir) if ar.scene_dir else phantom_surfaces(cfg.perception.imaging)
    template = Template(cfg.template)
    plan = None
    if ar.plan:
        path = Path(ar.plan)
        plan = Plan.load(path if path.is_absolute() else REPO_ROOT / path, template)
    return build_scene(
        surfaces, template, plan, image_to_plan(ar), None, ar.max_scene_faces, ar.xr_max_scene_faces
    )


class ScenePublisher:
    """Serves the scene as a Zenoh queryable and keeps its registration up to date.

    Parameters
    ----------
    session : zenoh.Session
    keys : rtctl.protocol.bus.Keys
    scene : dict from :func:`build_scene`
    """

    def __init__(self, session, keys, scene: dict):
        self._lock = threading.Lock()
        self._scene = dict(scene)
        # the meshes never change: encode them once and splice the registration in as it updates
        # (re-encoding ~1 MB of mesh JSON at camera rate would cost ~10 ms a frame)
        self._head = json.dumps({k: v for k, v in self._scene.items() if k != "registration"})[:-1]
        self._payload = self._encode(self._scene.get("registration"))
        self.queries = 0
        self._queryable = session.declare_queryable(keys.ar_scene, self._on_query)
        self._sub = session.declare_subscriber(keys.registration_live, self._on_registration)

    def _on_query(self, query) -> None:
        with self._lock:
            payload = self._payload
            self.queries += 1
        query.reply(query.key_expr, payload)

    def _on_registration(self, sample) -> None:
        try:
            msg = decode(RegistrationLiveMessage, bytes(sample.payload.to_bytes()))
        except MessageError as exc:
            log.warning("registration/live refused: %s", exc)
            return
        reg = {
            "rotation": msg.rotation,
            "translation_mm": msg.translation_mm,
            "fre_mm": msg.fre_mm,
            "time_s": msg.time_s,
            "source": "live",
        }
        payload = self._encode(reg)
        with self._lock:
            self._scene["registration"] = reg
            self._payload = payload

    def _encode(self, registration: dict | None) -> bytes:
        return (self._head + ', "registration": ' + json.dumps(registration) + "}").encode()

    @property
    def scene(self) -> dict:
        with self._lock:
            return dict(self._scene)

    def close(self) -> None:
        self._queryable.undeclare()
        self._sub.undeclare()
