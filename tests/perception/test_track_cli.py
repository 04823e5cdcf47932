"""`rtctl track`: record the simulated camera, replay the folder, refuse bad source arguments."""

from __future__ import annotations

import argparse
import socket

import pytest

from rtctl.cli import track
from rtctl.config_file import write_toml

SMALL_RIG = {
    "perception.stereo": {"image_width_px": 640, "image_height_px": 480, "focal_px": 750.0},
    "bus.access": {"enabled": False},  # no service to log in to here
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _args(**kw) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    track.add_arguments(p)
    argv = []
    for k, v in kw.items():
        flag = "--" + k.replace("_", "-")
        argv += [flag] if v is True else [flag, str(v)]
    return p.parse_args(argv)


@pytest.mark.integration
def test_record_then_replay_the_folder(tmp_path, capsys):
    cfg = write_toml(tmp_path / "small.toml", SMALL_RIG)
    rec = tmp_path / "rec"
    ep = f"tcp/127.0.0.1:{_free_port()}"
    assert track.run(_args(simulated=True, record=rec, frames=6, config=cfg, listen=ep)) == 0
    out = capsys.readouterr().out
    assert "6 frames published" in out and "6 pairs recorded" in out
    # the status line names each printed marker with its epipolar error, as published
    line = next(x for x in out.splitlines() if "markers (ID: epipolar px)" in x)
    shown = line.split("epipolar px) ")[1].split(",")[0].split()
    assert [int(x.split(":")[0]) for x in shown] == [0, 1, 2, 3, 4, 5]
    assert all(0.0 <= float(x.split(":")[1]) < 1.0 for x in shown)  # px, a rendered rig is near exact
    assert len(list((rec / "left").glob("*.pgm"))) == 6 and (rec / "calibration.json").is_file()  # raw frames
    assert track.run(_args(replay=rec, fast=True, config=cfg, listen=ep)) == 0
    out = capsys.readouterr().out
    assert "6 frames published, 0 pairs gave no registration" in out
    assert "6 pairs, 0 dropped out of sync" in out


def test_bad_source_arguments_are_refused(tmp_path, capsys):
    assert track.run(_args(left="0")) == 2
    assert "give both --left SRC and --right SRC" in capsys.readouterr().err
    assert track.run(_args(simulated=True, left="0", right="1")) == 2
    assert "--simulated cannot be combined" in capsys.readouterr().err
    (tmp_path / "l").mkdir()
    (tmp_path / "r").mkdir()
    assert track.run(_args(left=tmp_path / "l", right=tmp_path / "r")) == 2
    assert "real cameras need --calibration FILE" in capsys.readouterr().err


@pytest.mark.integration
def test_track_logs_in_to_the_service_peer_and_its_acl_lets_it_publish(tmp_path, capsys):
    """`rtctl track` against an enforcing service session (passwords + ACL), as `rtctl run` opens it."""
    import threading

    from rtctl.config import load_config
    from rtctl.protocol.bus import Keys
    from rtctl.protocol.messages import RegistrationLiveMessage, decode
    from safety.access import generate_credentials, load_credentials, open_service_session

    creds_path = generate_credentials(tmp_path / "credentials.toml")
    ep = f"tcp/127.0.0.1:{_free_port()}"
    sections = {
        "perception.stereo": SMALL_RIG["perception.stereo"],
        "bus": {"service_endpoints": [ep]},
        "bus.access": {"credentials_file": str(creds_path)},
    }
    cfg_path = write_toml(tmp_path / "access.toml", sections)
    cfg = load_config(cfg_path)
    got, three = [], threading.Event()

    def on_sample(s):
        got.append(decode(RegistrationLiveMessage, bytes(s.payload.to_bytes())))
        if len(got) >= 3:
            three.set()

    with open_service_session(cfg.bus, load_credentials(creds_path)) as service:
        sub = service.declare_subscriber(Keys(cfg.bus.key_prefix).registration_live, on_sample)
        assert track.run(_args(simulated=True, frames=30, config=cfg_path)) == 0
        assert three.wait(10.0), f"only {len(got)} live registrations reached the service"
        sub.undeclare()
    assert "30 frames published" in capsys.readouterr().out
    assert all(m.markers_used == 6 for m in got)
    # per-marker IDs (the plan's, config default 0..5) and epipolar errors reach the subscriber
    assert all([mk.id for mk in m.markers] == [0, 1, 2, 3, 4, 5] for m in got)
    assert all(0.0 <= mk.epipolar_error_px < 1.0 for m in got for mk in m.markers)
