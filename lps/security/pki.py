"""Credentials of the bus: a certificate authority and one certificate per identity (mTLS).

Every service instance is its own identity: the common name of its certificate is
``<service>.<instance>`` (``pose.rx0``), which the router's access control matches
(``cert_common_names``, zenoh 1.x ``access_control``). Routers get ``router.<host>``. Keys are
ECDSA P-256 (supported by zenoh's rustls); every file is written with mode 0600 and the folder
with 0700. The CA key stays in the folder so that ``lps up`` can add an identity a new deployment
needs; move it away (``lps secure init`` re-creates nothing that exists) when the set is final.
"""

from __future__ import annotations

import datetime as _dt
import ipaddress
import os
from dataclasses import dataclass
from pathlib import Path

from lps.errors import ConfigError

CA_CERT = "ca.pem"
CA_KEY = "ca.key"
VALID_DAYS = 3650


@dataclass(frozen=True)
class Identity:
    """Paths of one identity's certificate and key, and the CA that signed it."""

    name: str
    cert: Path
    key: Path
    ca: Path


def identity_name(service: str, instance: str) -> str:
    return f"{service}.{instance}"


def _write_private(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.write(fd, data)
    finally:
        os.close(fd)
    os.chmod(path, 0o600)


def _ensure_dir(folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    gi = folder / ".gitignore"
    if not gi.exists():   # never commit credentials, wherever the folder is
        _write_private(gi, b"*\n")


def _file_name(name: str) -> str:
    return name.replace("/", "_")


def paths(folder: Path, name: str) -> Identity:
    folder = Path(folder)
    return Identity(name, folder / f"{_file_name(name)}.pem", folder / f"{_file_name(name)}.key", folder / CA_CERT)


def ensure_ca(folder: Path) -> bool:
    """Create the CA in ``folder`` if absent. Returns True when it was created."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    folder = Path(folder)
    if (folder / CA_CERT).exists() and (folder / CA_KEY).exists():
        return False
    if (folder / CA_CERT).exists() != (folder / CA_KEY).exists():
        raise ConfigError("bus.credentials", f"{folder} holds only half of the CA ({CA_CERT} / {CA_KEY})")
    _ensure_dir(folder)
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "lps-ca")])
    now = _dt.datetime.now(_dt.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - _dt.timedelta(minutes=5)).not_valid_after(now + _dt.timedelta(days=VALID_DAYS))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    _write_private(folder / CA_KEY, key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                      serialization.NoEncryption()))
    _write_private(folder / CA_CERT, cert.public_bytes(serialization.Encoding.PEM))
    return True


def ensure_identity(folder: Path, name: str, hosts: tuple[str, ...] = ("localhost", "127.0.0.1")) -> tuple[Identity, bool]:
    """The certificate of ``name`` (common name), signed by the folder's CA; created if absent.

    ``hosts`` become the subject alternative names (DNS names or IP addresses): a router's
    certificate must name the address clients connect to (zenoh checks it on connect).
    Returns the identity and whether it was created.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    folder = Path(folder)
    ident = paths(folder, name)
    if ident.cert.exists() and ident.key.exists():
        return ident, False
    if not (folder / CA_KEY).exists():
        raise ConfigError("bus.credentials", f"no CA key in {folder} to sign a certificate for {name!r} "
                          f"(run `lps secure init {folder}`)")
    ensure_ca(folder)
    ca_key = serialization.load_pem_private_key((folder / CA_KEY).read_bytes(), password=None)
    ca_cert = x509.load_pem_x509_certificate((folder / CA_CERT).read_bytes())
    key = ec.generate_private_key(ec.SECP256R1())
    sans: list[x509.GeneralName] = []
    for h in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    now = _dt.datetime.now(_dt.timezone.utc)
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(ca_cert.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - _dt.timedelta(minutes=5)).not_valid_after(now + _dt.timedelta(days=VALID_DAYS))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    _write_private(ident.key, key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                serialization.NoEncryption()))
    _write_private(ident.cert, cert.public_bytes(serialization.Encoding.PEM))
    return ident, True


def common_name(cert_path: Path) -> str:
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    cert = x509.load_pem_x509_certificate(Path(cert_path).read_bytes())
    return cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
