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
