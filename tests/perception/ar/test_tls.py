"""HTTPS for the AR view: a generated (or given) certificate, the page and wss served over TLS."""

from __future__ import annotations

import json
import ssl
import urllib.error
import urllib.request

import pytest

from perception.ar.tls import TlsError, fingerprint_sha256, self_signed, server_context

pytestmark = pytest.mark.integration

zenoh = pytest.importorskip("zenoh")

from perception.ar.bridge import ArBridge  # noqa: E402
from perception.ar.scene import ScenePublisher  # noqa: E402
from rtctl.protocol.bus import (  # noqa: E402
    BusSettings,  # noqa: E402
    Keys,
    zenoh_config,
)


def test_self_signed_certificate_is_made_once_and_covers_the_names(tmp_path):
    from cryptography import x509

    cert, key = self_signed(tmp_path, ["localhost", "127.0.0.1", "headset-host.lan"])
    c = x509.load_pem_x509_certificate(cert.read_bytes())
    san = c.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {"localhost", "headset-host.lan"} <= set(san.get_values_for_type(x509.DNSName))
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    assert (key.stat().st_mode & 0o777) == 0o600
    fp = fingerprint_sha256(cert)
    assert len(fp.split(":")) == 32
    assert self_signed(tmp_path, ["localhost"]) == (cert, key) and fingerprint_sha256(cert) == fp  # reused
    self_signed(tmp_path, ["other.lan"])  # a name it does not cover: a new certificate
    assert fingerprint_sha256(cert) != fp


def test_bad_certificate_files_are_refused_by_name(tmp_path):
    with pytest.raises(TlsError, match="no such file"):
        server_context(tmp_path / "none.pem", tmp_path / "none.key")
    cert, _key = self_signed(tmp_path / "a", ["localhost"])
    _c2, other_key = self_signed(tmp_path / "b", ["localhost"])
    with pytest.raises(TlsError, match="not a matching PEM certificate and key"):
        server_context(cert, other_key)


def test_page_and_websocket_over_tls(tmp_path):
    from websockets.sync.client import connect

    cert, key = self_signed(tmp_path, ["localhost", "127.0.0.1"])
    client = ssl.create_default_context(cafile=str(cert))  # trust exactly this certificate
    keys = Keys("seed")
    with zenoh.open(zenoh_config(BusSettings(), listen=["tcp/127.0.0.1:0"])) as s1:
        pub = ScenePublisher(s1, keys, {"version": 1, "meshes": [], "paths": [], "registration": None})
        bridge = ArBridge(s1, keys, port=0, ssl_context=server_context(cert, key))
        bridge.start()
        try:
            assert bridge.url.startswith("https://127.0.0.1:")
            with urllib.request.urlopen(bridge.url, context=client, timeout=10) as r:
                assert r.status == 200 and b"Enter AR" in r.read()
            with urllib.request.urlopen(bridge.url + "xr.js", context=client, timeout=10) as r:
                assert r.headers["Content-Type"] == "text/javascript"
            with connect(f"wss://127.0.0.1:{bridge.port}/ws", ssl=client, open_timeout=10) as ws:
                env = json.loads(ws.recv(timeout=20))
                assert env["topic"] == "scene"
            # a client that does not trust the certificate is refused
            with pytest.raises(urllib.error.URLError):
                urllib.request.urlopen(bridge.url, context=ssl.create_default_context(), timeout=10)
        finally:
            bridge.stop()
            pub.close()


def test_rtctl_ar_tls_settings(tmp_path, capsys):
    from perception.settings import ArSettings
    from rtctl.cli.ar import _tls

    assert _tls(ArSettings()) is None  # http by default
    ctx = _tls(ArSettings(https=True, tls_dir=str(tmp_path)))
    assert isinstance(ctx, ssl.SSLContext)
    out = capsys.readouterr().out
    assert "self-signed certificate for" in out and "SHA-256" in out
    with pytest.raises(TlsError, match="needs its key"):
        _tls(ArSettings(https=True, tls_cert=str(tmp_path / "ar-cert.pem")))
    given = _tls(
        ArSettings(https=True, tls_cert=str(tmp_path / "ar-cert.pem"), tls_key=str(tmp_path / "ar-key.pem"))
    )
    assert isinstance(given, ssl.SSLContext)
