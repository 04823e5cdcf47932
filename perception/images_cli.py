"""`rtctl images`: MRI volume -> median denoise -> threshold segmentation -> organ meshes.

INPUT is a NIfTI/NRRD/MetaImage file, a DICOM series directory, or the word
``phantom`` for the synthetic pelvic MRI of [perception.imaging] (its truth is
then used for Dice).  Output DIR gets scene.glb (one named, coloured node per
structure, mm, in the image's patient frame; `rtctl ar` maps it to the plan frame with
[perception.ar] image_to_plan_*), <structure>.stl and manifest.json.

  rtctl images phantom --out out/                     # demo on the phantom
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
    parser.add_argument("--config", metavar="FILE", help="TOML override of config/default.toml")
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


def run(args: argparse.Namespace) -> int:
    import json
    import time
    from pathlib import Path

    from tqdm import tqdm

    from perception.imaging.io import ImageError, read_volume, write_volume
    from perception.imaging.phantom import phantom_from_settings
    from perception.imaging.pipeline import STAGES, process_volume
    from perception.imaging.segmentation import SegmentationError, dice
    from perception.imaging.surfaces import write_surfaces
    from rtctl.config import ConfigError, load_config
    from rtctl.report import print_table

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

        t0 = time.perf_counter()
        with tqdm(
            total=len(STAGES), desc="images", unit="stage", disable=args.no_progress, file=sys.stderr
        ) as bar:

            def stage(name: str) -> None:
                bar.set_postfix_str(f"{name} done")
                bar.update(1)

            result = process_volume(volume, imaging, on_stage=stage)
        elapsed = time.perf_counter() - t0
        out = Path(args.out)
        paths = write_surfaces(result.surfaces, out)
        if args.labels_out:
            write_volume(result.segmentation.labels, args.labels_out)
    except (ImageError, SegmentationError, ValueError) as exc:
        sys.stderr.write(f"rtctl images: {exc}\n")
        return 1

    scores = dice(result.segmentation.labels.array, truth.array) if truth is not None else {}
    rows, manifest = (
        [],
        {
            "input": str(args.input),
            "thresholds_au": list(result.segmentation.thresholds_au),
            "elapsed_s": elapsed,
            "structures": {},
        },
    )
    for s in result.surfaces:
        vox_ml = result.segmentation.volumes_ml[s.name]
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
        f"rtctl images: {args.input} -> {out} in {elapsed:.2f} s "
        f"(thresholds au: {', '.join(f'{t:.0f}' for t in result.segmentation.thresholds_au)})",
        ["structure", "labels ml", "mesh ml", "faces", "watertight", "Dice"],
        rows,
    )
    return 0
