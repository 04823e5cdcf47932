"""Real prostate MRI for `rtctl bench images --real DIR`: import round trip and semi-automatic Dice.

DIR holds one folder per study with ``t2w_tra.nii.gz`` and whole-gland
reference labels ``label_whole_gland_*.nii.gz`` on its grid (the PROSTATEx /
PI-CAI layout of /work/shared/data/realimaging/prostate_mri_prostatex).  Per study:

* the references: each label's volume, and their mutual Dice (the ceiling
  a method can be asked to reach);
* import: the first reference label imported and meshed; surface distance
  of the mesh to the label's own (unsmoothed) boundary, against one voxel;
* semi-automatic: the user's box is simulated from the references (the
  bounding box of their union, in patient mm), then perturbed by a uniform
  error of up to ``jitter_mm`` on every face over ``draws`` draws, for what
  a hand-drawn box gives; a seed at the references' centroid for the
  seed-only mode.  Dice against each reference, volume, time.

The box comes from the references being scored: it stands for a user who
draws a tight box, and the jittered draws say how much that assumption is
worth.  The methods' constants are physical or geometric (see
perception/imaging/semiauto.py); box-edge's were chosen on ProstateX-0000
with the tight box and 20 draws of seed 1.  The data holds that one study,
so the held-out check is the jittered boxes of another seed (the default 6):
other boxes, the same gland.  Every method sees the same jittered boxes.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

DEFAULT_DIR = Path("/work/shared/data/realimaging/prostate_mri_prostatex")
IMAGE_NAME = "t2w_tra.nii.gz"
REFERENCE_GLOB = "label_whole_gland_*.nii.gz"
# the whole-gland volume in each study's radiology report, mL, where the dataset's README gives it
REPORT_VOLUME_ML = {"ProstateX-0000": 52.0}


def find_studies(root: Path) -> list[Path]:
    """Study folders under ``root`` with a T2 image and at least one whole-gland reference."""
    if not root.is_dir():
        return []
    return sorted(d for d in root.iterdir() if (d / IMAGE_NAME).is_file() and list(d.glob(REFERENCE_GLOB)))


def _dice(a: np.ndarray, b: np.ndarray) -> float:
    denom = int(a.sum()) + int(b.sum())
    return float(2.0 * np.logical_and(a, b).sum() / denom) if denom else float("nan")


def study_figures(study: Path, imaging, jitter_mm: float, draws: int, seed: int) -> dict:
    from perception.imaging.importing import import_label_map
    from perception.imaging.io import read_volume
    from perception.imaging.pipeline import surfaces_of_labels
    from perception.imaging.semiauto import make_prompt, segment_semiauto
    from perception.imaging.surfaces import label_boundary_mesh, surface_distances_mm

    t = time.perf_counter()
    image = read_volume(study / IMAGE_NAME)
    read_s = time.perf_counter() - t
    refs = {
        p.name[len("label_whole_gland_") : -len(".nii.gz")]: p for p in sorted(study.glob(REFERENCE_GLOB))
    }
    masks = {}
    for name, p in refs.items():
        imp = import_label_map(p, image, {1: "prostate"})
        masks[name] = imp.labels.array == 1
    names = list(masks)
    out: dict = {
        "study": study.name,
        "shape_xyz": list(image.array.shape[::-1]),
        "spacing_mm": list(image.spacing_mm),
        "read_s": read_s,
        "references": {n: {"volume_ml": float(m.sum() * image.voxel_ml)} for n, m in masks.items()},
        "report_volume_ml": REPORT_VOLUME_ML.get(study.name),
    }
    if len(names) >= 2:
        out["reference_mutual_dice"] = _dice(masks[names[0]], masks[names[1]])

    # import round trip: label -> meshes, distance to the label's boundary
    t = time.perf_counter()
    imp = import_label_map(refs[names[0]], image, {1: "prostate"})
    surf = surfaces_of_labels(imp.labels, imaging)[0]
    import_s = time.perf_counter() - t
    d_ab, d_ba = surface_distances_mm(
        *label_boundary_mesh(masks[names[0]], image), surf.vertices_mm, surf.faces
    )
    d = np.concatenate([d_ab, d_ba])
    out["import"] = {
        "reference": names[0],
        "seconds": import_s,
        "surface_distance_mm": {
            "mean": float(d.mean()),
            "p95": float(np.percentile(d, 95)),
            "max": float(d.max()),
        },
        "voxel_mm": {"in_plane": float(min(image.spacing_mm[:2])), "largest": float(max(image.spacing_mm))},
        "mesh_volume_ml": surf.volume_ml,
        "label_volume_ml": float(masks[names[0]].sum() * image.voxel_ml),
    }

    # semi-automatic: the simulated user's box and seed
    union = np.logical_or.reduce(list(masks.values()))
    pts = image.index_to_physical(np.argwhere(union)[:, ::-1].astype(float))
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centroid = pts.mean(axis=0)

    def score(prompt) -> dict:
        res = segment_semiauto(image, [prompt])
        m = res.labels.array == 1
        return {
            "dice": {n: _dice(m, ref) for n, ref in masks.items()},
            "volume_ml": res.volumes_ml["prostate"],
            "seconds": res.elapsed_s,
        }

    semi = {
        "tight box, edge": score(make_prompt("prostate", box_mm=(lo, hi), method="box-edge")),
        "tight box, ellipsoid": score(make_prompt("prostate", box_mm=(lo, hi), method="box")),
        "tight box, snake": score(make_prompt("prostate", box_mm=(lo, hi), method="box-snake")),
        "seed at centroid": score(make_prompt("prostate", seed_mm=centroid, method="seed")),
    }
    # the same jittered boxes for every method: a paired comparison
    rng = np.random.default_rng(seed)
    errors = [rng.uniform(-jitter_mm, jitter_mm, size=(2, 3)) for _ in range(draws)]
    for method, label in (("box-edge", "edge"), ("box", "ellipsoid")):
        jd, jw, jv, js = [], [], [], []
        for e in errors:
            r = score(make_prompt("prostate", box_mm=(lo + e[0], hi + e[1]), method=method))
            jd.append(np.mean(list(r["dice"].values())))
            jw.append(min(r["dice"].values()))
            jv.append(r["volume_ml"])
            js.append(r["seconds"])
        if draws:
            semi[f"box +-{jitter_mm:g} mm, {label}"] = {
                "dice_mean_of_refs": {
                    "median": float(np.median(jd)),
                    "p5": float(np.percentile(jd, 5)),
                    "p2.5": float(np.percentile(jd, 2.5)),
                    "p97.5": float(np.percentile(jd, 97.5)),
                    "min": float(np.min(jd)),
                },
                "dice_worst_ref_median": float(np.median(jw)),
                "volume_ml_median": float(np.median(jv)),
                "seconds_median": float(np.median(js)),
                "seconds_max": float(np.max(js)),
                "draws": draws,
                "seed": seed,
            }
    out["box_mm"] = [lo.tolist(), hi.tolist()]
    out["semi_automatic"] = semi

    # the automatic path on a real T2: does it apply?
    from perception.imaging.pipeline import process_volume
    from perception.imaging.segmentation import SegmentationError

    try:
        process_volume(image, imaging)
        out["automatic"] = "ran (no reference for its other structures)"
    except SegmentationError as exc:
        out["automatic"] = f"refused: {exc}"
    return out


def run_real(root: Path, imaging, jitter_mm: float, draws: int, seed: int) -> dict:
    """All studies under ``root``; ``{"available": False, ...}`` when there are none."""
    studies = find_studies(root)
    if not studies:
        return {"available": False, "dir": str(root)}
    return {
        "available": True,
        "dir": str(root),
        "studies": [study_figures(s, imaging, jitter_mm, draws, seed) for s in studies],
    }


def print_real(real: dict, write) -> None:
    """Tables of :func:`run_real`'s figures; ``write`` prints a table (rtctl.bench.report.print_table)."""
    import sys

    if not real["available"]:
        sys.stdout.write(
            f"\nreal MRI: no study (t2w_tra.nii.gz + {REFERENCE_GLOB}) under {real['dir']}; skipped\n"
        )
        return
    for st in real["studies"]:
        refs = list(st["references"])
        imp = st["import"]
        sd = imp["surface_distance_mm"]
        write(
            f"real MRI {st['study']}: {' x '.join(map(str, st['shape_xyz']))} voxels at "
            f"{' x '.join(f'{s:g}' for s in st['spacing_mm'])} mm; references "
            + ", ".join(f"{n} {v['volume_ml']:.1f} mL" for n, v in st["references"].items()),
            ["quantity", "value", "target", "met"],
            [
                ["references' mutual Dice (ceiling)", st.get("reference_mutual_dice", float("nan")), "", ""],
                [f"import {imp['reference']} -> mesh s", imp["seconds"], "", ""],
                ["mesh to label boundary, mean mm", sd["mean"], "", ""],
                ["mesh to label boundary, p95 mm", sd["p95"], "", ""],
                [
                    "mesh to label boundary, max mm",
                    sd["max"],
                    f"<= 1 voxel ({imp['voxel_mm']['in_plane']:g} in plane, {imp['voxel_mm']['largest']:g})",
                    "yes" if sd["max"] <= imp["voxel_mm"]["largest"] else "NO",
                ],
                [
                    "mesh / label volume mL",
                    f"{imp['mesh_volume_ml']:.2f} / {imp['label_volume_ml']:.2f}",
                    "",
                    "",
                ],
                ["automatic path", st["automatic"][:90], "", ""],
            ],
        )
        rows = []
        for name, r in st["semi_automatic"].items():
            if "dice" in r:
                worst = min(r["dice"].values())
                rows.append(
                    [name, *[r["dice"][n] for n in refs], r["volume_ml"], r["seconds"],
                     "yes" if worst >= 0.85 else "NO", "yes" if r["seconds"] <= 5.0 else "NO"]
                )  # fmt: skip
            else:
                q = r["dice_mean_of_refs"]
                rows.append(
                    [f"{name} ({r['draws']} draws, seed {r['seed']}): median / p5 [95% range]",
                     f"{q['median']:.3f} / {q['p5']:.3f} [{q['p2.5']:.3f}, {q['p97.5']:.3f}]",
                     *([""] * (len(refs) - 1)),
                     r["volume_ml_median"], r["seconds_max"], "yes" if q["median"] >= 0.85 else "NO",
                     "yes" if r["seconds_max"] <= 5.0 else "NO"]
                )  # fmt: skip
        rep = st.get("report_volume_ml")
        write(
            f"semi-automatic prostate on {st['study']} (simulated user: the references' bounding box; "
            f"ceiling = references' mutual Dice {st.get('reference_mutual_dice', float('nan')):.3f}; "
            + (f"report volume {rep:g} mL)" if rep else "no report volume)"),
            ["prompt", *[f"Dice vs {n}" for n in refs], "mL", "s", "Dice >= 0.85", "<= 5 s"],
            rows,
        )
