"""Planning images: MRI volume -> median denoising -> threshold segmentation -> organ meshes.

The paper's section 2.1: median filtering, region-based threshold segmentation
into prostate, bladder, rectum, femur and pubic bone, marching-cubes surfaces.
"""

# label values on the input grid
BACKGROUND, PROSTATE, BLADDER, RECTUM, FEMUR, PUBIC_BONE = 0, 1, 2, 3, 4, 5
STRUCTURES: dict[int, str] = {
    PROSTATE: "prostate",
    BLADDER: "bladder",
    RECTUM: "rectum",
    FEMUR: "femur",
    PUBIC_BONE: "pubic_bone",
}
# display colours (RGBA 0..255) used by the GLB scene and the browser view
COLOURS: dict[str, tuple[int, int, int, int]] = {
    "prostate": (222, 120, 90, 150),  # translucent: the targets inside must show
    "bladder": (235, 205, 80, 140),
    "rectum": (150, 90, 70, 255),
    "femur": (235, 230, 215, 255),
    "pubic_bone": (215, 210, 190, 255),
}
