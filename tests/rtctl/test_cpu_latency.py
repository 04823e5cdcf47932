"""The PM QoS CPU wake-up latency request held while the loop runs (rtctl.cpu_latency)."""

import struct

import pytest

from rtctl.cpu_latency import CpuLatencyRequest


def test_request_writes_the_latency_as_int32_and_holds_it_until_closed(tmp_path):
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    req = CpuLatencyRequest(0, device=str(dev))
    assert req.open() is True and req.held
    assert struct.unpack("=i", dev.read_bytes()) == (0,)
    req.close()
    assert not req.held
    req.close()  # closing twice is harmless


def test_minus_one_makes_no_request(tmp_path):
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    with CpuLatencyRequest(-1, device=str(dev)) as req:
        assert not req.held
    assert dev.read_bytes() == b""


def test_missing_device_is_a_warning_not_an_error(tmp_path, caplog):
    req = CpuLatencyRequest(0, device=str(tmp_path / "absent"))
    assert req.open() is False and not req.held
    assert "no CPU wake-up latency request" in caplog.text


def test_negative_latency_below_minus_one_is_refused():
    with pytest.raises(ValueError, match="latency_us"):
        CpuLatencyRequest(-2)


def test_config_range_names_the_key():
    from rtctl.config import ConfigError, load_config

    with pytest.raises(ConfigError, match="cpu_wake_latency_us"):
        load_config(None, overrides={"loop": {"cpu_wake_latency_us": -5}})


def _cpu_dir(root, cpu: int, value: str):
    d = root / f"cpu{cpu}" / "power"
    d.mkdir(parents=True)
    f = d / "pm_qos_resume_latency_us"
    f.write_text(value)
    return f


def test_a_pinned_loop_requests_for_its_cpu_only_and_restores_the_value(tmp_path):
    f = _cpu_dir(tmp_path, 1, "0")  # "0" is sysfs for "no constraint"
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    with CpuLatencyRequest(0, cpu=1, device=str(dev), sysfs=str(tmp_path), state_dir=str(tmp_path)) as req:
        assert req.held and req.scope == "cpu1"
        assert f.read_text() == "n/a"  # sysfs for a 0 us limit
        assert dev.read_bytes() == b""  # no system-wide request
    assert f.read_text() == "0" and not req.held


def test_a_nonzero_limit_is_written_as_microseconds(tmp_path):
    f = _cpu_dir(tmp_path, 0, "0")
    with CpuLatencyRequest(20, cpu=0, sysfs=str(tmp_path), state_dir=str(tmp_path)):
        assert f.read_text() == "20"


def test_without_the_cpu_file_the_request_falls_back_to_system_wide(tmp_path):
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    with CpuLatencyRequest(0, cpu=3, device=str(dev), sysfs=str(tmp_path / "nowhere"),
                           state_dir=str(tmp_path)) as req:
        assert req.scope == "all"
        assert struct.unpack("=i", dev.read_bytes()) == (0,)


def test_a_run_killed_while_holding_the_request_is_undone_by_the_next(tmp_path):
    f = _cpu_dir(tmp_path, 1, "0")
    killed = CpuLatencyRequest(0, cpu=1, sysfs=str(tmp_path), state_dir=str(tmp_path))
    killed.open()  # ... and never closed (SIGKILL): sysfs says "n/a", the marker keeps "0"
    assert f.read_text() == "n/a"
    with CpuLatencyRequest(0, cpu=1, sysfs=str(tmp_path), state_dir=str(tmp_path)):
        assert f.read_text() == "n/a"
    assert f.read_text() == "0"  # the original value, not the leaked "n/a"
    assert not (tmp_path / "rtctl-pm-qos-cpu1").exists()


def test_without_fallback_a_missing_cpu_file_makes_no_request(tmp_path):
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    req = CpuLatencyRequest(0, cpu=3, device=str(dev), sysfs=str(tmp_path / "nowhere"),
                            state_dir=str(tmp_path), system_wide_fallback=False)
    assert req.open() is False and not req.held and req.scope == "none"
    assert dev.read_bytes() == b""  # the other CPUs are left alone


def test_the_simulator_holds_a_request_for_its_cpu_while_it_runs(tmp_path, monkeypatch):
    import os

    import rtctl.cpu_latency as cl
    from rtctl.config import load_config
    from rtctl.sim.controller import ControllerSimulator
    from rtctl.sim.process import free_loopback_host

    cpu = min(os.sched_getaffinity(0))
    f = _cpu_dir(tmp_path, cpu, "0")
    monkeypatch.setattr(cl, "CPU_SYSFS", str(tmp_path))
    monkeypatch.setattr(cl, "STATE_DIR", str(tmp_path))
    monkeypatch.setattr(cl, "PM_QOS_DEVICE", str(tmp_path / "no-device"))
    settings = load_config().simulator.model_copy(update={"host": free_loopback_host(), "cpu_affinity": cpu})
    caller = os.sched_getaffinity(0)
    sim = ControllerSimulator(settings)
    sim.start()
    try:
        assert f.read_text() == "n/a"  # 0 us: that CPU polls while the simulator runs
        assert os.sched_getaffinity(0) == caller  # the caller's own mask is not pinned
    finally:
        sim.stop()
    assert f.read_text() == "0"  # withdrawn
    off = ControllerSimulator(settings.model_copy(update={"cpu_wake_latency_us": -1}))
    off.start()
    try:
        assert f.read_text() == "0"  # -1: no request
    finally:
        off.stop()
