"""A site's certificate authority and node certificates for zenoh's mutual TLS.

Files (PEM), all in one directory:

    ca.pem, ca.key          the site CA (self-signed; ca.key signs node certificates)
    NAME.pem, NAME.key      one node: certificate (subject CN = NAME, signed by the CA)
                            and its private key

Keys are ECDSA P-256, written unencrypted with mode 0600. A node certificate carries
both serverAuth and clientAuth (a node may listen or connect) and subjectAltNames
for the addresses it is reached at: zenoh checks the listener's certificate against
the host of the `tls/HOST:PORT` endpoint it connects to (`verify_name_on_connect`),
so the plugin's certificate must name its LAN address. Zenoh's access control names
a node by its certificate's common name (`[zenoh.access]`).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from adapters.zenoh_keys import check_key_name

CA_CERT = "ca.pem"
CA_KEY = "ca.key"
DEFAULT_SANS = ("localhost", "127.0.0.1", "::1")
"""subjectAltNames of a node certificate unless `sans` is given (loopback: one machine)."""
CA_DAYS = 3650
NODE_DAYS = 825


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                            serialization.NoEncryption())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(pem)


def _refuse_existing(*paths: Path) -> None:
    there = [str(p) for p in paths if p.exists()]
    if there:
        raise FileExistsError(f"{', '.join(there)}: already exists (remove it or use --force)")


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def make_ca(out: Path, name: str = "cuas-site-ca", force: bool = False) -> tuple[Path, Path]:
    """Write a new CA into `out` (ca.pem, ca.key); returns their paths.

    Raises:
        FileExistsError: ca.pem or ca.key exists and not `force`.
    """
    out.mkdir(parents=True, exist_ok=True)
    cert_p, key_p = out / CA_CERT, out / CA_KEY
    if not force:
        _refuse_existing(cert_p, key_p)
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    cert = (x509.CertificateBuilder().subject_name(_name(name)).issuer_name(_name(name))
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=CA_DAYS))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True,
                                         crl_sign=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False,
                                         decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                           critical=False)
            .sign(key, hashes.SHA256()))
    _write_key(key_p, key)
    cert_p.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return cert_p, key_p


def _san(entry: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(entry.strip("[]")))
    except ValueError:
        return x509.DNSName(entry)


def make_node_cert(out: Path, name: str, sans: tuple[str, ...] = DEFAULT_SANS,
                   ca_dir: Path | None = None, force: bool = False) -> tuple[Path, Path]:
    """Write NAME.pem and NAME.key into `out`, signed by the CA in `ca_dir` (default `out`).

    Args:
        name: the node's name = its certificate's common name (what [zenoh.access] lists).
        sans: host names and IP addresses the node is reached at (subjectAltName).

    Raises:
        ValueError: a bad name or no sans. FileNotFoundError: no CA in `ca_dir`.
        FileExistsError: the node's files exist and not `force`.
    """
    check_key_name("certificate", name)
    if name in ("ca",):
        raise ValueError(f"certificate name {name!r}: reserved for the CA's files")
    if not sans:
        raise ValueError(f"certificate {name!r}: needs at least one host name or address")
    ca_dir = out if ca_dir is None else ca_dir
    ca_cert_p, ca_key_p = ca_dir / CA_CERT, ca_dir / CA_KEY
    for p in (ca_cert_p, ca_key_p):
        if not p.is_file():
            raise FileNotFoundError(f"{p}: no CA here (make one with `cuas certs init --out "
                                    f"{ca_dir}`)")
    ca_cert = x509.load_pem_x509_certificate(ca_cert_p.read_bytes())
    ca_key = serialization.load_pem_private_key(ca_key_p.read_bytes(), password=None)
    if not isinstance(ca_key, ec.EllipticCurvePrivateKey):
        raise ValueError(f"{ca_key_p}: expected the EC key `cuas certs init` writes")
    out.mkdir(parents=True, exist_ok=True)
    cert_p, key_p = out / f"{name}.pem", out / f"{name}.key"
    if not force:
        _refuse_existing(cert_p, key_p)
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    cert = (x509.CertificateBuilder().subject_name(_name(name)).issuer_name(ca_cert.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=NODE_DAYS))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False,
                                         crl_sign=False, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False,
                                         decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                  ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.SubjectAlternativeName([_san(s) for s in sans]), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
                ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    _write_key(key_p, key)
    cert_p.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return cert_p, key_p
