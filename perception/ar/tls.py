"""HTTPS for the AR view: WebXR needs a secure context, and a headset reaches the page off localhost.

``rtctl ar --https`` serves the page and its WebSocket over TLS with the
certificate the user gives (``--cert`` / ``--key``, e.g. one from the site's
CA, which headsets then trust without a prompt) or, without one, a
self-signed certificate generated here with the ``cryptography`` package:
an EC P-256 key, valid ``days`` days, with the serving host names and
addresses as subject alternative names.  It is kept in a directory and reused
while it is valid and covers the same names; its SHA-256 fingerprint is
printed so the user can check it in the headset's certificate warning.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import logging
import socket
import ssl
from pathlib import Path

log = logging.getLogger(__name__)

CERT_NAME, KEY_NAME = "ar-cert.pem", "ar-key.pem"
RENEW_BEFORE_DAYS = 1


class TlsError(ValueError):
    """A certificate or key that cannot be used; the message names the file."""


def default_names(host: str) -> list[str]:
    """Names a headset may use to reach ``host``: it, localhost, this machine's name and addresses."""
    names = {host, "localhost", "127.0.0.1", socket.gethostname()}
    if host in ("0.0.0.0", "::"):
        names.discard(host)
        try:
            names.update(info[4][0] for info in socket.getaddrinfo(socket.gethostname(), None))
        except OSError:
            pass
    return sorted(n for n in names if n)


def _san(names: list[str]):
    from cryptography import x509

    out = []
    for n in names:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(n)))
        except ValueError:
            out.append(x509.DNSName(n))
    return x509.SubjectAlternativeName(out)


def _covers(cert, names: list[str]) -> bool:
    from cryptography import x509

    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return False
    have = {str(v) for v in san.get_values_for_type(x509.DNSName)}
    have |= {str(v) for v in san.get_values_for_type(x509.IPAddress)}
    return set(names) <= have


def self_signed(directory: str | Path, names: list[str], days: int = 30) -> tuple[Path, Path]:
    """A self-signed certificate for ``names`` in ``directory`` (reused while valid); (cert, key) paths."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    directory = Path(directory)
    cert_path, key_path = directory / CERT_NAME, directory / KEY_NAME
    now = dt.datetime.now(dt.timezone.utc)
    if cert_path.is_file() and key_path.is_file():
        try:
            cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
            if cert.not_valid_after_utc - now > dt.timedelta(days=RENEW_BEFORE_DAYS) and _covers(cert, names):
                return cert_path, key_path
        except ValueError:
            log.warning("%s is not a certificate; making a new one", cert_path)
    directory.mkdir(parents=True, exist_ok=True)
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, names[0] if names else "rtctl-ar")])
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(_san(names), critical=False)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.ExtendedKeyUsage([x509.oid.ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .sign(key, hashes.SHA256())
    )
    key_path.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )
    )
    key_path.chmod(0o600)
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return cert_path, key_path


def fingerprint_sha256(cert_path: str | Path) -> str:
    """The certificate's SHA-256 fingerprint, colon-separated hex (as browsers show it)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes

    cert = x509.load_pem_x509_certificate(Path(cert_path).read_bytes())
    return ":".join(f"{b:02X}" for b in cert.fingerprint(hashes.SHA256()))


def server_context(cert_path: str | Path, key_path: str | Path) -> ssl.SSLContext:
    """A TLS server context from PEM files; raises :class:`TlsError` naming the file that is wrong."""
    for p in (cert_path, key_path):
        if not Path(p).is_file():
            raise TlsError(f"{p}: no such file")
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        ctx.load_cert_chain(str(cert_path), str(key_path))
    except ssl.SSLError as exc:
        raise TlsError(
            f"{cert_path} / {key_path}: not a matching PEM certificate and key ({exc.reason})"
        ) from None
    return ctx
