"""`rtctl images`: MRI volume -> labels -> organ meshes, by one of three paths.

INPUT is a NIfTI/NRRD/MetaImage file, a DICOM series directory, or the word
``phantom`` for the synthetic pelvic MRI of [perception.imaging] (its truth is
then used for Dice).  The labels come from

  import          --segmentation FILE: a label map (NIfTI/NRRD, a Slicer .seg.nrrd), a DICOM-SEG or a
                  DICOM RTSTRUCT drawn in the planning system, checked against INPUT's geometry;
  semi-automatic  --prompts FILE.toml or --prompt STRUCTURE:box=x0,y0,z0,x1,y1,z1 (LPS mm), see
                  perception/imaging/semiauto.py;
  automatic       neither: median denoise and thresholds (fit for phantoms, not for real T2).

Output DIR gets scene.glb (one named, coloured node per structure, mm, in the
image's patient frame; `rtctl ar` maps it to the plan frame with [perception.ar]
image_to_plan_*), <structure>.stl and manifest.json (which path, volumes, Dice).

  rtctl images phantom --out out/                     # demo on the phantom
  rtctl images t2.nii.gz --segmentation rtstruct.dcm --out out/
  rtctl images t2.nii.gz --segmentation labels.nii.gz --label-table labels.ctbl --out out/
  rtctl images t2.nii.gz --prompt prostate:box=7,-2,-50,69,46,-16 --out out/ --truth gland.nii.gz
  rtctl images t2.nii.gz --out out/ --labels-out labels.nii.gz --truth truth.nii.gz
  rtctl images --write-phantom t2.nii.gz --write-phantom-truth truth.nii.gz
"""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = __doc__
    parser.add_argument("input", nargs="?", help="volume file, DICOM directory, or 'phantom'")
    parser.add_argument(
        "--out", metavar="DIR", help="output directory for scene.glb, STL files, manifest.json"
    )
    parser.add_argument("--labels-out", metavar="LABELS.nii.gz", help="write the label map (input grid)")
    parser.add_argument("--truth", metavar="TRUTH.nii.gz", help="truth label map: Dice per structure")
    parser.add_argument(
        "--write-phantom", metavar="OUT.nii.gz", help="write the synthetic phantom image and exit"
    )
    parser.add_argument(
        "--write-phantom-truth", metavar="TRUTH.nii.gz", help="with --write-phantom: its labels"
    )
    parser.add_argument(
        "--segmentation", metavar="FILE", help="import: label map, .seg.nrrd, DICOM-SEG or RTSTRUCT file"
    )
    parser.add_argument(
        "--label-table", metavar="FILE", help="with --segmentation: Slicer colour table (value name r g b a)"
    )
    parser.add_argument("--prompts", metavar="FILE.toml", help="semi-automatic: [[structure]] boxes / seeds")
    parser.add_argument(
        "--prompt",
        action="append",
        default=[],
        metavar="SPEC",
        help="semi-automatic: STRUCTURE:box=x0,y0,z0,x1,y1,z1 or STRUCTURE:seed=x,y,z[:grow] (LPS mm)",
    )
    parser.add_argument("--config", metavar="FILE", help="override file over the shipped config")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _write_phantom(args, imaging) -> int:
    from perception.imaging.io import write_volume
    from perception.imaging.phantom import phantom_from_settings

    ph = phantom_from_settings(imaging)
    write_volume(ph.image, args.write_phantom)
    sys.stdout.write(f"phantom image {ph.image.array.shape[::-1]} voxels (x, y, z) -> {args.write_phantom}\n")
    if args.write_phantom_truth:
        write_volume(ph.labels, args.write_phantom_truth)
        sys.stdout.write(f"phantom truth labels -> {args.write_phantom_truth}\n")
    return 0


def _imported(args, imaging, volume):
    """Labels from --segmentation, and what the manifest says about them."""
    from perception.imaging.importing import import_segmentation, parse_label_table, read_colour_table

    if args.label_table:
        table = read_colour_table(args.label_table)
    elif imaging.label_structures:
        table = parse_label_table(imaging.label_structures)
    else:
        table = None
    imp = import_segmentation(args.segmentation, volume, table)
    return imp.labels, {
        "segmentation": str(args.segmentation),
        "source_format": imp.source_format,
        "mapped": imp.mapped,
        "skipped": imp.skipped,
    }


def _semiauto(args, volume):
    """Labels from --prompts / --prompt, and the methods used."""
    from perception.imaging.semiauto import parse_prompt, read_prompts, segment_semiauto

    prompts = (read_prompts(args.prompts) if args.prompts else []) + [parse_prompt(p) for p in args.prompt]
    res = segment_semiauto(volume, prompts)
    return res.labels, {"methods": res.methods, "segment_s": res.elapsed_s}


def _describe(path: str, details: dict) -> str:
    if path == "import":
        skipped = f"; skipped {', '.join(details['skipped'])}" if details["skipped"] else ""
        mapped = ", ".join(f"{k} -> {v}" for k, v in details["mapped"].items())
        return f"{details['source_format']}: {mapped}{skipped}"
    if path == "semi-automatic":
        return ", ".join(f"{k} by {v}" for k, v in details["methods"].items())
    n4 = "N4 bias correction, " if details.get("bias_corrected") else ""
    return n4 + "thresholds au: " + ", ".join(f"{t:.0f}" for t in details["thresholds_au"])


def run(args: argparse.Namespace) -> int:
    import json
    import time
    from pathlib import Path

    from tqdm import tqdm

    from perception.imaging import STRUCTURES
    from perception.imaging.importing import SegmentationImportError
    from perception.imaging.io import ImageError, read_volume, write_volume
    from perception.imaging.phantom import phantom_from_settings
    from perception.imaging.pipeline import STAGES, process_volume, surfaces_of_labels
    from perception.imaging.segmentation import SegmentationError, dice
    from perception.imaging.semiauto import PromptError
    from perception.imaging.surfaces import write_surfaces
    from rtctl.bench.report import print_table
    from rtctl.config import ConfigError, load_config

    try:
        imaging = load_config(args.config).perception.imaging
    except ConfigError as exc:
        sys.stderr.write(f"{exc}\n")
        return 2
    try:
        if args.write_phantom:
            return _write_phantom(args, imaging)
        if not args.input or not args.out:
            sys.stderr.write("rtctl images: give INPUT and --out DIR (or --write-phantom FILE)\n")
            return 2
        truth = None
        if args.input == "phantom":
            ph = phantom_from_settings(imaging)
            volume, truth = ph.image, ph.labels
        else:
            volume = read_volume(args.input)
        if args.truth:
            truth = read_volume(args.truth)
            if truth.array.shape != volume.array.shape:
                raise ImageError(
                    f"{args.truth}: truth grid {truth.array.shape} differs from the input's "
                    f"{volume.array.shape}"
                )

        if args.segmentation and (args.prompts or args.prompt):
            sys.stderr.write(
                "rtctl images: give --segmentation (import) or prompts (semi-automatic), not both\n"
            )
            return 2
        t0 = time.perf_counter()
        with tqdm(
            total=len(STAGES), desc="images", unit="stage", disable=args.no_progress, file=sys.stderr
        ) as bar:

            def stage(name: str) -> None:
                bar.set_postfix_str(f"{name} done")
                bar.update(1)

            if args.segmentation:
                path, labels, details = "import", *_imported(args, imaging, volume)
            elif args.prompts or args.prompt:
                path, labels, details = "semi-automatic", *_semiauto(args, volume)
            else:
                path = "automatic"
            if path == "automatic":
                try:
                    result = process_volume(volume, imaging, on_stage=stage)
                except SegmentationError as exc:
                    raise SegmentationError(
                        f"{exc} (automatic path; for a real MRI import its contours with --segmentation "
                        "or outline it with --prompt / --prompts)"
                    ) from None
                labels, surfaces = result.segmentation.labels, result.surfaces
                volumes_ml = result.segmentation.volumes_ml
                details = {
                    "thresholds_au": list(result.segmentation.thresholds_au),
                    "bias_corrected": result.bias_corrected,
                }
            else:
                stage("denoise")
                stage("segment")
                surfaces = surfaces_of_labels(labels, imaging, on_stage=stage)
                volumes_ml = {
                    name: float((labels.array == v).sum()) * labels.voxel_ml for v, name in STRUCTURES.items()
                }
        elapsed = time.perf_counter() - t0
        out = Path(args.out)
        paths = write_surfaces(surfaces, out)
        if args.labels_out:
            write_volume(labels, args.labels_out)
    except (ImageError, SegmentationError, SegmentationImportError, PromptError, ValueError) as exc:
        sys.stderr.write(f"rtctl images: {exc}\n")
        return 1

    scores = dice(labels.array, truth.array) if truth is not None else {}
    rows, manifest = (
        [],
        {"input": str(args.input), "path": path, **details, "elapsed_s": elapsed, "structures": {}},
    )
    for s in surfaces:
        vox_ml = volumes_ml[s.name]
        d = scores.get(s.name, float("nan"))
        rows.append(
            [s.name, vox_ml, s.volume_ml, len(s.faces), "yes" if s.watertight else "NO", d if scores else "-"]
        )
        manifest["structures"][s.name] = {
            "stl": paths[s.name].name,
            "colour_rgba": list(s.colour),
            "voxel_volume_ml": vox_ml,
            "mesh_volume_ml": s.volume_ml,
            "faces": int(len(s.faces)),
            "watertight": s.watertight,
            "dice": scores.get(s.name),
        }
    manifest["scene"] = paths["scene"].name
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    print_table(
        f"rtctl images: {args.input} -> {out} in {elapsed:.2f} s, {path} path ({_describe(path, details)})",
        ["structure", "labels ml", "mesh ml", "faces", "watertight", "Dice"],
        rows,
    )
    return 0
