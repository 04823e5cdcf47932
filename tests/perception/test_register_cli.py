"""`rtctl register --from-files` and the teach-mode MarkerAcquisition with scripted touches."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from perception.acquisition import AcquisitionError, AcquisitionState, MarkerAcquisition
from perception.settings import RegistrationSettings
from rtctl.cli.__main__ import main
from rtctl.cli.register import PointsFileError, read_points_csv
from rtctl.config import CONFIG_DIR

PLANS = CONFIG_DIR / "plans"
ROT = Rotation.from_euler("zyx", [120, -5, 178], degrees=True).as_matrix()
TRANS_MM = np.array(
    [-150.0, -420.0, 300.0]
)  # the transform config/plans/markers_robot_demo*.csv were made with


def _write(path, points, header=True):
    with open(path, "w") as fh:
        if header:
            fh.write("x_mm,y_mm,z_mm\n")
        for p in points:
            fh.write(",".join(repr(float(v)) for v in p) + "\n")
    return str(path)


def _run(capsys, *argv):
    rc = main(["register", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_json_output_on_demo_files(capsys):
    rc, out, _ = _run(
        capsys,
        "--from-files",
        str(PLANS / "markers_plan.csv"),
        str(PLANS / "markers_robot_demo.csv"),
        "--plan",
        str(PLANS / "demo_plan.toml"),
        "--json",
    )
    assert rc == 0
    result = json.loads(out)  # exactly one JSON object
    for key in ("rotation", "translation_mm", "fre_mm", "predicted_tre_mm", "method", "rejected", "warnings"):
        assert key in result
    assert result["method"] == "robust" and result["rejected"] == []
    np.testing.assert_allclose(result["rotation"], ROT, atol=2e-3)  # 0.5 mm RMS touch noise
    np.testing.assert_allclose(result["translation_mm"], TRANS_MM, atol=1.0)
    assert len(result["predicted_tre_mm"]) == len(result["targets_base_m"]) == len(result["target_names"])
    assert 0.2 < result["fre_mm"] < 1.0
    # targets in the base frame, metres: within 1 mm of where the true transform puts them
    from rtctl.config import load_config
    from rtctl.protocol.plan import load_plan

    plan = load_plan(PLANS / "demo_plan.toml", load_config().template)
    truth_m = (plan.target_points_mm() @ ROT.T + TRANS_MM) / 1000.0
    assert np.max(np.linalg.norm(np.asarray(result["targets_base_m"]) - truth_m, axis=1)) < 1e-3


def test_robust_rejects_the_demo_outlier_and_kabsch_does_not(capsys, tmp_path):
    files = [str(PLANS / "markers_plan.csv"), str(PLANS / "markers_robot_demo_outlier.csv")]
    rc, out, _ = _run(capsys, "--from-files", *files, "--method", "robust", "--fle-mm", "0.5", "--json")
    assert rc == 0
    robust = json.loads(out)
    assert robust["rejected"] == [4]
    rc, out, _ = _run(capsys, "--from-files", *files, "--method", "kabsch", "--fle-mm", "0.5", "--json")
    kabsch = json.loads(out)
    assert kabsch["rejected"] == [] and kabsch["fre_mm"] > 2 * robust["fre_mm"]
    targets = _write(tmp_path / "t.csv", [[30.0, 30.0, 60.0], [0.0, 0.0, 90.0]], header=False)
    rc, out, _ = _run(capsys, "--from-files", *files, "--targets", targets, "--json")
    assert rc == 0 and len(json.loads(out)["predicted_tre_mm"]) == 2


def test_text_output(capsys):
    rc, out, _ = _run(
        capsys, "--from-files", str(PLANS / "markers_plan.csv"), str(PLANS / "markers_robot_demo.csv")
    )
    assert rc == 0 and "FRE" in out and "rotation" in out


@pytest.mark.parametrize(
    "plan_text, robot_text, fragment",
    [
        ("x,y,z\n0,0,0\n10,0,0\n0,10,0\n", "0,0,0\n10,0,0\n", "has 3 markers but"),
        ("0,0,0\n10,0,0\n0,10,0\n", "0,0,0\n10,0,nan\n0,10,0\n", "NaN"),
        ("0,0,0\n10,0,0\n0,10,0\n", "0,0,0\n10,0\n0,10,0\n", "expected 3 values"),
        ("0,0,0\n10,0,0\n0,10,0\n", "0,0,0\nten,0,0\n0,10,0\n", "is not three numbers"),
        ("0,0,0\n10,0,0\n20,0,0\n", "0,0,0\n10,0,0\n20,0,0\n", "collinear"),
        ("x,y,z\n", "x,y,z\n", "no points"),
    ],
)
def test_bad_files_exit_2_with_a_clear_message(capsys, tmp_path, plan_text, robot_text, fragment):
    (tmp_path / "p.csv").write_text(plan_text)
    (tmp_path / "r.csv").write_text(robot_text)
    rc, out, err = _run(capsys, "--from-files", str(tmp_path / "p.csv"), str(tmp_path / "r.csv"), "--json")
    assert rc == 2
    assert out == ""
    assert fragment in err


def test_missing_file_and_teach_mode(capsys, tmp_path):
    rc, _, err = _run(capsys, "--from-files", str(tmp_path / "nope.csv"), str(tmp_path / "nope.csv"))
    assert rc == 2 and "file not found" in err
    # teach mode needs the arm: with nothing listening it says so, naming the controller
    from rtctl.sim.process import free_loopback_host

    host = free_loopback_host()
    cfg = tmp_path / "arm.toml"
    cfg.write_text(f'[arm]\nhost = "{host}"\nconnect_timeout_s = 1.0\n')
    rc, _, err = _run(capsys, "--teach", "--config", str(cfg))
    assert rc == 2 and "unreachable" in err and host in err


def test_read_points_csv_accepts_header_and_blank_lines(tmp_path):
    path = tmp_path / "p.csv"
    path.write_text("x_mm, y_mm, z_mm\n\n1, 2, 3\n4.5,5,-6e1\n\n")
    assert read_points_csv(path) == [[1.0, 2.0, 3.0], [4.5, 5.0, -60.0]]
    path.write_text("1,2,3\nx,y,z\n")
    with pytest.raises(PointsFileError, match=":2:"):
        read_points_csv(path)


# ------------------------------------------------------------------ teach-mode acquisition
def _scripted_touches(rng, plan_mm, noise_mm):
    """Where the needle tip is when the operator says "mark", base frame, metres."""
    robot_mm = plan_mm @ ROT.T + TRANS_MM + rng.normal(0, noise_mm / np.sqrt(3), plan_mm.shape)
    return robot_mm / 1000.0


def _plan_markers():
    from rtctl.cli.register import read_points_csv as read

    return np.asarray(read(PLANS / "markers_plan.csv"))


def test_acquisition_with_scripted_noisy_touches():
    rng = np.random.default_rng(3)
    plan = _plan_markers()
    target = np.array([[30.0, 30.0, 60.0]])
    acq = MarkerAcquisition(plan, RegistrationSettings(fle_mm=0.5), targets_mm=target)
    touches = _scripted_touches(rng, plan, 0.5)
    for k in range(acq.n_markers):
        assert acq.next_index == k and f"marker {k + 1} of" in acq.prompt()
        assert acq.touch_next(touches[k]) == k
    with pytest.raises(AcquisitionError) as err:
        acq.touch_next(touches[0])
    assert err.value.code == "all_touched"
    reg = acq.compute()
    assert acq.state is AcquisitionState.COMPUTED and "accept or reject" in acq.prompt()
    assert reg.fre_mm < 1.0 and reg.predicted_tre_mm.shape == (1,)
    accepted = acq.accept()
    assert acq.state is AcquisitionState.ACCEPTED
    true_target_mm = target[0] @ ROT.T + TRANS_MM
    assert np.linalg.norm(accepted.apply(target[0]) - true_target_mm) < 1.5  # mm, 0.5 mm FLE, 9 markers
    with pytest.raises(AcquisitionError):
        acq.touch(0, touches[0])


def test_acquisition_bad_touch_is_rejected_then_retouched():
    rng = np.random.default_rng(4)
    plan = _plan_markers()
    settings = RegistrationSettings(fle_mm=0.5, max_accept_fre_mm=1.0, method="kabsch")
    acq = MarkerAcquisition(plan, settings)
    touches = _scripted_touches(rng, plan, 0.5)
    touches[2] += np.array([0.0, 0.008, 0.0])  # touched 8 mm beside marker 3
    for k in range(acq.n_markers):
        acq.touch(k, touches[k])
    acq.compute()
    with pytest.raises(AcquisitionError) as err:
        acq.accept()
    assert err.value.code == "fre_too_large"
    acq.reject([2])
    assert acq.missing == [2] and acq.state is AcquisitionState.TOUCHING
    acq.touch(2, _scripted_touches(rng, plan, 0.5)[2])
    acq.compute()
    assert acq.accept().fre_mm <= 1.0


def test_acquisition_refuses_out_of_order_and_bad_positions():
    plan = _plan_markers()
    acq = MarkerAcquisition(plan)
    with pytest.raises(AcquisitionError) as err:
        acq.compute()
    assert err.value.code == "markers_missing"
    with pytest.raises(AcquisitionError) as err:
        acq.accept()
    assert err.value.code == "nothing_computed"
    with pytest.raises(AcquisitionError) as err:
        acq.touch(0, [np.nan, 0.0, 0.0])
    assert err.value.code == "not_finite"
    with pytest.raises(AcquisitionError) as err:
        acq.touch(0, [-221.0, -335.0, 263.0])  # millimetres by mistake
    assert err.value.code == "out_of_reach"
    with pytest.raises(AcquisitionError) as err:
        acq.touch(99, [0.1, 0.1, 0.1])
    assert err.value.code == "bad_index"
    assert acq.missing == list(range(len(plan)))
    for k in range(len(plan)):  # every touch on one line: degenerate
        acq.touch(k, [0.1 + 0.01 * k, 0.2, 0.3])
    with pytest.raises(AcquisitionError) as err:
        acq.compute()
    assert err.value.code == "registration_failed" and "collinear" in str(err.value)
    with pytest.raises(AcquisitionError):
        MarkerAcquisition(plan[:2])
