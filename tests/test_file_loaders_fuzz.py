"""Property-based tests of every file loader: any content is either loaded or refused with the loader's own
error, never another exception (a traceback instead of a sentence).

Each loader gets random bytes and mutations of a valid file (the inputs that reach deep into a parser).
EXAMPLES inputs per property; they run in CI, so the number is kept modest and stated here.
"""

from __future__ import annotations

import json
import math
import string
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

EXAMPLES = 150  # inputs per property below
# derandomize: CI explores the same inputs on every run, so a failure is reproducible and never flaky
FUZZ = settings(
    max_examples=EXAMPLES, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)

REPO = Path(__file__).resolve().parents[1]

# JSON-like values, including the awkward ones: NaN / inf floats, huge integers, deep lists, odd strings.
scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(10**30), max_value=10**30),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
)
json_values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=5),
    max_leaves=20,
)


def _write(data: bytes, suffix: str) -> Path:
    """A fresh temporary file holding ``data`` (hypothesis examples cannot share pytest's tmp_path)."""
    fd, name = tempfile.mkstemp(suffix=suffix)
    with open(fd, "wb") as fh:
        fh.write(data)
    return Path(name)


def _mutate(valid: bytes, draw_positions: list[int], replacement: bytes) -> bytes:
    """``valid`` with the bytes at ``draw_positions`` replaced, one by one, from ``replacement``."""
    out = bytearray(valid)
    for i, pos in enumerate(draw_positions):
        if out:
            out[pos % len(out)] = replacement[i % len(replacement)] if replacement else 0
    return bytes(out)


mutations = st.tuples(st.lists(st.integers(min_value=0, max_value=10**6), max_size=8), st.binary(max_size=8))


# --- config -------------------------------------------------------------------------------------------


def _config_keys() -> list[tuple[str, ...]]:
    import tomllib

    from rtctl.config import SHIPPED_CONFIGS

    keys: list[tuple[str, ...]] = []

    def walk(d, prefix):
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, (*prefix, k))
            else:
                keys.append((*prefix, k))

    for path in SHIPPED_CONFIGS:
        walk(tomllib.loads(path.read_text()), ())
    return keys


CONFIG_KEYS = _config_keys()


@FUZZ
@given(key=st.sampled_from(CONFIG_KEYS), value=json_values)
def test_config_value_of_any_type_is_loaded_or_refused_with_config_error(key, value):
    from rtctl.config import ConfigError, load_config

    override: dict = {}
    node = override
    for part in key[:-1]:
        node = node.setdefault(part, {})
    node[key[-1]] = value
    try:
        load_config(overrides=override)
    except ConfigError as exc:
        assert key[-1] in str(exc) or "[limits]" in str(exc)


@FUZZ
@given(data=st.binary(max_size=400) | st.text(alphabet=string.printable, max_size=400).map(str.encode))
def test_config_file_of_any_bytes_is_loaded_or_refused_with_config_error(data):
    from rtctl.config import ConfigError, load_config

    path = _write(data, ".toml")
    try:
        load_config(path)
    except ConfigError:
        pass
    finally:
        path.unlink()


# --- plan ---------------------------------------------------------------------------------------------


@FUZZ
@given(mutation=mutations)
def test_plan_file_mutated_is_loaded_or_refused_with_plan_error(mutation):
    from rtctl.config import load_config
    from rtctl.protocol.plan import Plan, PlanError, Template

    template = Template(load_config().template)
    valid = (REPO / "config" / "plans" / "demo_plan.toml").read_bytes()
    path = _write(_mutate(valid, *mutation), ".toml")
    try:
        plan = Plan.load(path, template)
        assert all(math.isfinite(v) for t in plan.targets() for v in np.ravel(t.point_mm))
    except PlanError:
        pass
    finally:
        path.unlink()


@FUZZ
@given(paths=st.lists(st.dictionaries(st.sampled_from(["hole", "depths_mm", "x"]), json_values), max_size=4))
def test_plan_with_any_path_entries_is_loaded_or_refused_with_plan_error(paths):
    import tomllib

    from rtctl.config import load_config
    from rtctl.protocol.plan import Plan, PlanError, Template

    template = Template(load_config().template)
    # TOML cannot hold None, NaN keys or every value: write what tomllib round-trips via a JSON-free path
    body = 'name = "fuzz"\n' + "".join(
        "[[paths]]\n"
        + "".join(f"{k} = {_toml_value(v)}\n" for k, v in p.items() if _toml_value(v) is not None)
        for p in paths
    )
    try:
        tomllib.loads(body)
    except tomllib.TOMLDecodeError:
        return  # not a TOML file this generator meant to write; the byte-level test covers bad TOML
    path = _write(body.encode(), ".toml")
    try:
        Plan.load(path, template)
    except PlanError:
        pass
    finally:
        path.unlink()


def _toml_value(v) -> str | None:
    if v is None or isinstance(v, dict):
        return None
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        if isinstance(v, float) and math.isnan(v):
            return "nan"
        if isinstance(v, float) and math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        parts = [_toml_value(x) for x in v]
        return None if any(p is None for p in parts) else "[" + ", ".join(parts) + "]"
    return None


# --- credentials, audit, marker CSV -------------------------------------------------------------------


@FUZZ
@given(data=st.binary(max_size=300) | st.text(max_size=300).map(str.encode))
def test_credentials_file_of_any_bytes_is_loaded_or_refused_with_access_error(data):
    from rtctl.protocol.bus import AccessError
    from safety.access import load_credentials

    path = _write(data, ".toml")
    path.chmod(0o600)
    try:
        load_credentials(path)
    except AccessError:
        pass
    finally:
        path.unlink()


@FUZZ
@given(lines=st.lists(st.binary(max_size=60) | json_values.map(lambda v: json.dumps(v).encode()), max_size=6))
def test_audit_log_of_any_lines_verifies_or_reports_errors(lines):
    from safety.audit import verify_file

    path = _write(b"\n".join(lines) + b"\n", ".jsonl")
    try:
        report = verify_file(path)
        assert isinstance(report.ok, bool)
    finally:
        path.unlink()


@FUZZ
@given(
    data=st.binary(max_size=200)
    | st.text(alphabet="0123456789.,-+eEnaifNI \n\t#x", max_size=200).map(str.encode)
)
def test_points_csv_of_any_bytes_is_read_or_refused_with_points_file_error(data):
    from rtctl.cli.register import PointsFileError, read_points_csv

    path = _write(data, ".csv")
    try:
        points = read_points_csv(path)
        assert points and all(len(p) == 3 and all(math.isfinite(c) for c in p) for p in points)
    except PointsFileError:
        pass
    finally:
        path.unlink()


# --- registration and calibration JSON ----------------------------------------------------------------


@FUZZ
@given(
    data=st.dictionaries(
        st.sampled_from(["rotation", "translation_mm", "plan_markers_used_mm", "fre_mm", "fle_mm", "method"]),
        json_values,
    )
)
def test_registration_json_of_any_shape_is_loaded_or_refused_with_registration_error(data):
    from perception.registration import Registration, RegistrationError

    try:
        reg = Registration.from_dict(data)
        assert np.isfinite(reg.rotation).all() and np.isfinite(reg.translation_mm).all()
    except RegistrationError:
        pass


def _valid_calibration_bytes() -> bytes:
    from perception.stereo import CameraModel, StereoCalibration, save_calibration

    k = np.array([[800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]])
    cam = CameraModel(k, np.zeros(5), (640, 480))
    calib = StereoCalibration(
        left=cam,
        right=cam,
        rotation=np.eye(3),
        translation_mm=np.array([-80.0, 0.0, 0.0]),
        rms_px=0.2,
        left_errors_px=np.array([0.2]),
        right_errors_px=np.array([0.2]),
        rectification={},
    )
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "calib.json"
        save_calibration(calib, path)
        return path.read_bytes()


@pytest.fixture(scope="module")
def valid_calibration() -> bytes:
    return _valid_calibration_bytes()


@FUZZ
@given(
    mutation=mutations,
    field=st.sampled_from(["rotation", "translation_mm", "left", "right", "version"]),
    value=json_values,
)
def test_calibration_file_mutated_is_loaded_or_refused_with_calibration_error(
    valid_calibration, mutation, field, value
):
    from perception.stereo import CalibrationError, load_calibration

    document = json.loads(valid_calibration)
    document[field] = value
    for data in (_mutate(valid_calibration, *mutation), json.dumps(document).encode()):
        path = _write(data, ".json")
        try:
            load_calibration(path)
        except CalibrationError:
            pass
        finally:
            path.unlink()


# --- WAV ----------------------------------------------------------------------------------------------


def _valid_wav_bytes() -> bytes:
    import io

    import scipy.io.wavfile

    buf = io.BytesIO()
    t = np.arange(1600) / 16000.0
    scipy.io.wavfile.write(buf, 16000, (np.sin(2 * np.pi * 440 * t) * 8000).astype(np.int16))
    return buf.getvalue()


@FUZZ
@given(mutation=mutations, random_bytes=st.binary(max_size=200))
def test_wav_of_any_bytes_is_read_or_refused_with_audio_format_error(mutation, random_bytes):
    from rtctl.config import load_config
    from speech.audio import AudioFormatError, read_wav

    audio = load_config().speech.audio
    valid = _valid_wav_bytes()
    header_mutation = (list(p % 64 for p in mutation[0]), mutation[1])  # the RIFF / fmt / data headers
    for data in (_mutate(valid, *header_mutation), random_bytes, valid[: len(random_bytes)]):
        try:
            samples = read_wav(data, audio)
            assert np.isfinite(samples).all()
        except AudioFormatError:
            pass


# --- image volumes (NIfTI / NRRD / MetaImage / DICOM headers) ---------------------------------------


VOXELS = np.arange(4 * 5 * 6, dtype=np.uint16).reshape(4, 5, 6)  # uint16: GDCM writes no signed 16-bit


def _valid_volume_bytes(suffix: str) -> bytes:
    """A small volume with its geometry, written uncompressed so header bytes can be mutated."""
    import SimpleITK as sitk

    img = sitk.GetImageFromArray(VOXELS)
    img.SetSpacing((0.5, 0.5, 3.0))
    img.SetOrigin((1.0, 2.0, 3.0))
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"v{suffix}"
        sitk.WriteImage(img, str(path), useCompression=False)
        return path.read_bytes()


VOLUME_SUFFIXES = [".nii", ".nrrd", ".mha", ".dcm"]
VALID_VOLUMES = {}


@FUZZ
@given(suffix=st.sampled_from(VOLUME_SUFFIXES), mutation=mutations)
def test_volume_header_mutated_is_read_or_refused_with_image_error(suffix, mutation):
    from perception.imaging.io import ImageError, read_volume

    if suffix not in VALID_VOLUMES:
        VALID_VOLUMES[suffix] = _valid_volume_bytes(suffix)
    valid = VALID_VOLUMES[suffix]
    header_len = len(valid) - VOXELS.nbytes  # every format here: header, then the raw voxels
    data = _mutate(valid, [p % header_len for p in mutation[0]], mutation[1])
    path = _write(data, suffix)
    try:
        vol = read_volume(path)
        assert vol.array.ndim == 3
    except ImageError:
        pass
    finally:
        path.unlink()
