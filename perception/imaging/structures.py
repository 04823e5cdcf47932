"""Structure names as planning systems write them -> the project's structures.

3D Slicer segments, DICOM-SEG segment labels and RTSTRUCT ROI names are free
text ("Prostate", "Bladder_wall", "Femoral Head L", "PTV"...).  A name maps to
one of :data:`perception.imaging.STRUCTURES` by a case- and punctuation-blind
match against a short alias list; anything else (targets, PTVs, the urethra)
has no mesh in the scene and is reported as skipped, never guessed.
"""

from __future__ import annotations

import re

from perception.imaging import STRUCTURES

# normalised alias -> project structure name
ALIASES: dict[str, str] = {
    "prostate": "prostate",
    "prostate gland": "prostate",
    "whole gland": "prostate",
    "gland": "prostate",
    "ctv prostate": "prostate",
    "bladder": "bladder",
    "urinary bladder": "bladder",
    "rectum": "rectum",
    "femur": "femur",
    "femurs": "femur",
    "femoral head": "femur",
    "femoral heads": "femur",
    "femur l": "femur",
    "femur r": "femur",
    "femur left": "femur",
    "femur right": "femur",
    "left femur": "femur",
    "right femur": "femur",
    "femoral head l": "femur",
    "femoral head r": "femur",
    "femoral head left": "femur",
    "femoral head right": "femur",
    "left femoral head": "femur",
    "right femoral head": "femur",
    "pubic bone": "pubic_bone",
    "pubis": "pubic_bone",
    "pubic symphysis": "pubic_bone",
    "pubic arch": "pubic_bone",
}
VALUE_OF: dict[str, int] = {name: value for value, name in STRUCTURES.items()}


def normalise(name: str) -> str:
    """Lower case, separators (_ - . /) as spaces, single spaces."""
    return re.sub(r"\s+", " ", re.sub(r"[_\-./]+", " ", str(name).strip().lower())).strip()


def canonical_structure(name: str) -> str | None:
    """The project structure a planning-system name denotes, or None (not one we mesh)."""
    n = normalise(name)
    if n in ALIASES:
        return ALIASES[n]
    if n.replace(" ", "_") in VALUE_OF:
        return n.replace(" ", "_")
    return None
