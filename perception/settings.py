"""Config section of perception ([perception]): imaging, stereo, tracking, registration."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, model_validator

from rtctl.protocol.section import Section


class RegistrationSettings(Section):
    """Plan-to-robot marker registration ([perception.registration], perception/registration.py)."""

    method: str = Field("robust", pattern=r"^(paper-svd|paper-iterative|kabsch|robust)$")
    # RMS 3D error of one touched/tracked marker position: the prior behind predicted TRE and outlier
    # rejection
    fle_mm: float = Field(1.0, gt=0.0, le=10.0)
    # a marker whose residual exceeds outlier_k_sigma * fle_mm is an outlier (robust method)
    outlier_k_sigma: float = Field(3.0, ge=1.5, le=10.0)
    collinear_tolerance_mm: float = Field(1.0, gt=0.0, le=50.0)  # RMS spread off the marker line
    coplanar_tolerance_mm: float = Field(3.0, ge=0.0, le=50.0)  # RMS spread off the marker plane
    paper_max_iterations: int = Field(20, ge=1, le=1000)  # N_max of the paper's iterative variant
    paper_epsilon_mm: float = Field(0.5, gt=0.0, le=10.0)  # the paper's iteration accuracy
    max_accept_fre_mm: float = Field(2.0, gt=0.0, le=20.0)  # teach-mode acquisition refuses acceptance above


class BreathingSettings(Section):
    """Breathing correction from live registration ([perception.breathing], perception/breathing.py)."""

    # white-noise acceleration spectral density of the constant-velocity model
    process_noise_mm2_s3: float = Field(20.0, gt=0.0, le=1e5)
    measurement_noise_mm: float = Field(0.3, gt=0.0, le=10.0)  # per-axis std of one live sample
    gate_chi2: float = Field(21.1, ge=3.0, le=1000.0)  # innovation gate; 21.1 = p 1e-4 for 3 dof
    max_consecutive_rejections: int = Field(15, ge=1, le=1000)  # then flagged diverged, correction frozen
    latency_s: float = Field(0.06, ge=0.0, le=1.0)  # predict ahead: servoL lookahead + transport
    max_correction_mm: float = Field(5.0, gt=0.0, le=20.0)  # norm bound of the output
    max_rate_mm_s: float = Field(20.0, gt=0.0, le=200.0)  # output rate limit
    stale_after_s: float = Field(0.2, gt=0.0, le=5.0)  # no sample for this long: frozen and flagged


Vec3Field = Annotated[list[float], Field(min_length=3, max_length=3)]


class ImagingSettings(Section):
    """MRI -> labels -> meshes ([perception.imaging], perception/imaging/)."""

    # synthetic pelvic phantom (perception/imaging/phantom.py); 60 slices at 1.5 mm as in the paper
    phantom_rows: int = Field(256, ge=32, le=1024)
    phantom_columns: int = Field(256, ge=32, le=1024)
    phantom_slices: int = Field(60, ge=8, le=400)
    phantom_pixel_mm: float = Field(1.25, ge=0.2, le=5.0)
    phantom_slice_mm: float = Field(1.5, ge=0.2, le=10.0)
    phantom_noise_sigma_au: float = Field(25.0, ge=0.0, le=300.0)  # Rician sigma; bladder urine is ~1000 au
    phantom_salt_pepper_fraction: float = Field(0.01, ge=0.0, le=0.2)
    phantom_bias_fraction: float = Field(0.10, ge=0.0, le=0.4)  # peak deviation of the smooth gain field
    phantom_blur_vox: float = Field(0.5, ge=0.0, le=3.0)  # partial-volume PSF sigma
    phantom_seed: int = Field(6, ge=0, le=2**31 - 1)
    # denoising: "slice" = 2-D median per slice as in the paper, "3d" = cubic median
    median_mode: str = Field("slice", pattern=r"^(slice|3d)$")
    median_size_vox: int = Field(3, ge=1, le=11)
    # "n4": divide out the coil's gain field (SimpleITK N4) before the thresholds; "auto": only when the
    # automatic thresholds fail without it; "none": never
    bias_correction: str = Field("auto", pattern=r"^(none|auto|n4)$")
    # [body, rectum|bone, bone|soft tissue, soft tissue|prostate, prostate|bladder]; [] = automatic
    thresholds_au: list[float] = Field(default_factory=list, max_length=5)
    opening_radius_vox: int = Field(1, ge=0, le=5)
    min_component_ml: float = Field(0.5, ge=0.0, le=100.0)
    # surfaces: Taubin smoothing keeps volume (plain Laplacian shrinks)
    smoothing_iterations: int = Field(10, ge=0, le=200)
    taubin_lambda: float = Field(0.5, gt=0.0, lt=1.0)
    taubin_mu: float = Field(-0.53, gt=-1.0, lt=0.0)
    max_faces_per_structure: int = Field(20000, ge=100, le=2_000_000)
    # imported label maps: label value -> structure name ({"1" = "prostate"}); {} = a Slicer header,
    # else the project's own values (1 prostate, 2 bladder, 3 rectum, 4 femur, 5 pubic bone)
    label_structures: dict[str, str] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _thresholds(self) -> "ImagingSettings":
        t = self.thresholds_au
        if t and (len(t) != 5 or t[0] <= 0 or any(b <= a for a, b in zip(t[1:], t[2:], strict=False))):
            raise ValueError(
                "thresholds_au must be empty (automatic) or [body, then 4 ascending class boundaries], "
                f"got {t}"
            )
        if self.median_size_vox % 2 == 0:
            raise ValueError(f"median_size_vox must be odd, got {self.median_size_vox}")
        return self


class StereoSettings(Section):
    """Checkerboard stereo calibration ([perception.stereo], perception/stereo.py)."""

    board_columns: int = Field(9, ge=3, le=40)  # inner corners along a row
    board_rows: int = Field(6, ge=3, le=40)  # inner corners along a column
    square_mm: float = Field(25.0, gt=0.0, le=200.0)
    min_pairs: int = Field(20, ge=3, le=500)  # the paper used 20 pairs
    subpixel_window_px: int = Field(5, ge=2, le=30)
    max_rms_px: float = Field(1.0, gt=0.0, le=20.0)  # calibrations above this are refused
    # the synthetic rig used by the simulator, tests and benchmark
    image_width_px: int = Field(1280, ge=64, le=8192)
    image_height_px: int = Field(960, ge=64, le=8192)
    focal_px: float = Field(1500.0, gt=10.0, le=50000.0)
    baseline_mm: float = Field(120.0, gt=1.0, le=2000.0)
    radial_k1: float = Field(-0.05, ge=-1.0, le=1.0)
    # "chessboard" (board_columns x board_rows inner corners) or "charuco" (tolerates partial views)
    board: str = Field("chessboard", pattern=r"^(chessboard|charuco)$")
    charuco_squares_x: int = Field(7, ge=3, le=40)  # squares (not corners) along x
    charuco_squares_y: int = Field(5, ge=3, le=40)
    charuco_marker_mm: float = Field(15.0, gt=0.0, le=200.0)  # ArUco side inside a white square (square_mm)
    charuco_dictionary: str = Field("DICT_4X4_50", pattern=r"^(DICT_[A-Za-z0-9_]+|.+\.ya?ml)$")
    charuco_min_corners: int = Field(8, ge=6, le=1000)  # per view and camera; fewer: the view is skipped
    check_max_epipolar_px: float = Field(1.0, gt=0.0, le=50.0)  # `calibrate --check` passes below this RMS


class TrackingSettings(Section):
    """Skin-marker tracking -> live registration ([perception.tracking], perception/tracking.py)."""

    camera_rate_hz: float = Field(30.0, ge=1.0, le=240.0)
    pixel_noise_px: float = Field(0.2, ge=0.0, le=10.0)
    marker_diameter_mm: float = Field(10.0, gt=0.5, le=50.0)
    max_epipolar_error_px: float = Field(3.0, gt=0.0, le=50.0)
    breathing_amplitude_mm: float = Field(4.0, ge=0.0, le=30.0)
    breathing_period_s: float = Field(4.0, ge=0.5, le=30.0)
    breathing_axis: Vec3Field = Field(default_factory=lambda: [0.0, 0.0, 1.0])  # robot base frame
    # skin markers in the plan frame (mm) and where the plan sits for the simulated patient
    markers_plan_mm: list[Vec3Field] = Field(
        default_factory=lambda: [
            [-60.0, -70.0, -20.0],
            [55.0, -72.0, -15.0],
            [-50.0, -80.0, 30.0],
            [65.0, -78.0, 25.0],
            [5.0, -95.0, 5.0],
            [-20.0, -85.0, -40.0],
        ],
        min_length=3,
        max_length=64,
    )
    # plan -> robot base of the simulated patient, and left camera -> robot base
    sim_plan_to_base_rotvec_rad: Vec3Field = Field(
        default_factory=lambda: [-1.5708, 0.0, 0.0]
    )  # supine: anterior up
    sim_plan_to_base_translation_mm: Vec3Field = Field(default_factory=lambda: [400.0, -100.0, 200.0])
    camera_to_base_rotvec_rad: Vec3Field = Field(
        default_factory=lambda: [3.14159265, 0.0, 0.0]
    )  # looking down
    camera_to_base_translation_mm: Vec3Field = Field(
        default_factory=lambda: [340.0, -100.0, 780.0]
    )  # 0.5 m above
    # "aruco": printed markers, identity from the printed ID (default for a new rig);
    # "disc": bright discs paired by epipolar distance and matched by distance signatures
    fiducial: str = Field("aruco", pattern=r"^(aruco|disc)$")
    # cv2.aruco name (AprilTag: DICT_APRILTAG_36h11 ...) or a dictionary .yml file
    aruco_dictionary: str = Field("DICT_4X4_50", pattern=r"^(DICT_[A-Za-z0-9_]+|.+\.ya?ml)$")
    # printed ID at each plan marker, same order as markers_plan_mm; [] = 0, 1, 2, ...
    marker_ids: list[int] = Field(default_factory=list, max_length=64)
    marker_size_mm: float = Field(20.0, gt=1.0, le=200.0)  # side of the printed black square
    corner_refinement_window_px: int = Field(5, ge=2, le=30)  # cornerSubPix half window
    # markers are found on the image resized by this factor, their corners refined at full resolution
    # (1 = detect at full resolution); a marker side must stay above ~15 px in the resized image
    detection_scale: float = Field(0.5, ge=0.1, le=1.0)
    # OpenCV worker threads of the tracking process (cv2.setNumThreads; 0 = OpenCV's default, all CPUs)
    opencv_threads: int = Field(1, ge=0, le=64)
    # SCHED_FIFO of the tracking thread, the camera readers it starts and the process's Zenoh threads (needs
    # CAP_SYS_NICE); 0 = normal.  Off by default: on the service's machine a real-time tracker preempts the
    # service's normal-priority threads, and one of them holding the interpreter lock stalls its loop
    realtime_priority: int = Field(0, ge=0, le=99)
    # a live registration above this FRE is not published (a marker knocked off the skin, a bad pair)
    max_live_fre_mm: float = Field(2.0, gt=0.0, le=20.0)

    @model_validator(mode="after")
    def _marker_ids(self) -> "TrackingSettings":
        ids = self.marker_ids
        if ids and (len(ids) != len(self.markers_plan_mm) or len(set(ids)) != len(ids) or min(ids) < 0):
            raise ValueError(
                f"marker_ids must be empty or {len(self.markers_plan_mm)} distinct non-negative IDs "
                f"(one per plan marker), got {ids}"
            )
        return self

    def plan_marker_ids(self) -> list[int]:
        """Printed ID of each plan marker."""
        return list(self.marker_ids) if self.marker_ids else list(range(len(self.markers_plan_mm)))


class CameraSettings(Section):
    """Stereo camera sources ([perception.cameras], perception/cameras.py)."""

    width_px: int = Field(0, ge=0, le=8192)  # requested from the device; 0 = the device's default
    height_px: int = Field(0, ge=0, le=8192)
    fps: float = Field(30.0, ge=1.0, le=240.0)  # requested frame rate; image folders play at this rate
    exposure_us: float = Field(0.0, ge=0.0, le=1e6)  # 0 = automatic exposure; motion blur needs < ~8000
    # a left/right pair whose capture times differ by more than this is dropped, never triangulated:
    # breathing moves the skin at up to ~20 mm/s, so 5 ms is 0.1 mm of false parallax
    pair_tolerance_ms: float = Field(5.0, gt=0.0, le=100.0)
    stale_after_s: float = Field(0.5, gt=0.0, le=10.0)  # a camera silent for this long is a stale input


class ArSettings(Section):
    """AR scene on Zenoh and the browser view ([perception.ar], perception/ar/)."""

    host: str = "127.0.0.1"
    http_port: int = Field(8765, ge=0, le=65535)  # page and WebSocket on one port; 0 = any free port
    robot_state_forward_hz: float = Field(30.0, ge=1.0, le=200.0)  # browser needs no more than its frame rate
    scene_dir: str = ""  # output of `rtctl images`; "" = build the phantom at start
    plan: str = "config/plans/demo_plan.toml"  # needle paths shown in the scene; "" = none
    # image (MRI, patient LPS) frame -> plan (template) frame: puts the organs behind the template
    image_to_plan_rotvec_rad: Vec3Field = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    image_to_plan_translation_mm: Vec3Field = Field(default_factory=lambda: [30.0, 30.0, 70.0])
    max_scene_faces: int = Field(8000, ge=100, le=2_000_000)  # per structure in the scene reply
    # the headset's copy (immersive-ar redraws every organ each frame): per structure
    xr_max_scene_faces: int = Field(2000, ge=100, le=2_000_000)
    # https / wss for headsets (WebXR needs a secure context off localhost); no cert = self-signed in tls_dir
    https: bool = False
    tls_cert: str = ""
    tls_key: str = ""
    tls_dir: str = "~/.cache/rtctl/ar-tls"


class PerceptionSettings(Section):
    """Perception settings; subsections are added by the modules that use them."""

    registration: RegistrationSettings = Field(default_factory=RegistrationSettings)
    breathing: BreathingSettings = Field(default_factory=BreathingSettings)
    imaging: ImagingSettings = Field(default_factory=ImagingSettings)
    stereo: StereoSettings = Field(default_factory=StereoSettings)
    tracking: TrackingSettings = Field(default_factory=TrackingSettings)
    cameras: CameraSettings = Field(default_factory=CameraSettings)
    ar: ArSettings = Field(default_factory=ArSettings)
