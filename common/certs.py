"""`kpam certs`: a certificate authority and one certificate per bus subject, for mutual TLS.

The router admits only peers whose certificate the CA signed, and its access-control rules
(``common/access.py``) grant each subject, by the certificate's common name, only the keys its
role needs. Files: ``ca.pem``, ``ca.key`` and, per subject, ``<subject>.pem`` and ``<subject>.key``.

    kpam certs runs/certs                 # router, the five services, runner, risk-worker
    kpam certs runs/certs --host my-host  # also valid for that name (a router on another host)
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

SUBJECTS = ("router", "simulator", "planner", "controller", "perception", "risk", "runner", "risk-worker")
VALID_DAYS = 365
LOOPBACK_NAMES = ("localhost",)
LOOPBACK_IPS = ("127.0.0.1",)


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "kpam"), x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))
    path.chmod(0o600)


def _cert(subject: x509.Name, issuer: x509.Name, key, signing_key, ca: bool, hosts: tuple[str, ...] = ()) -> x509.Certificate:
    now = datetime.datetime.now(datetime.timezone.utc)
    builder = (x509.CertificateBuilder().subject_name(subject).issuer_name(issuer).public_key(key.public_key())
               .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
               .not_valid_after(now + datetime.timedelta(days=VALID_DAYS))
               .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
    if not ca:
        names = [x509.DNSName(h) for h in (*LOOPBACK_NAMES, *hosts) if not _is_ip(h)]
        names += [x509.IPAddress(ipaddress.ip_address(h)) for h in (*LOOPBACK_IPS, *hosts) if _is_ip(h)]
        builder = builder.add_extension(x509.SubjectAlternativeName(names), critical=False)
    return builder.sign(signing_key, hashes.SHA256())


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
        return True
    except ValueError:
        return False


def make_certs(directory: Path, subjects: tuple[str, ...] = SUBJECTS, hosts: tuple[str, ...] = ()) -> Path:
    """A new CA in ``directory`` and a certificate per subject (CN = the subject), valid for loopback and ``hosts``."""
    directory.mkdir(parents=True, exist_ok=True)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = _name("kpam-ca")
    ca = _cert(ca_name, ca_name, ca_key, ca_key, ca=True)
    _write_key(directory / "ca.key", ca_key)
    (directory / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    for subject in subjects:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = _cert(_name(subject), ca_name, key, ca_key, ca=False, hosts=hosts)
        _write_key(directory / f"{subject}.key", key)
        (directory / f"{subject}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return directory


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="kpam certs", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("directory", type=Path, help="where to write the CA and the certificates (created)")
    parser.add_argument("--host", action="append", default=[], help="another DNS name or IP the certificates are valid for (repeatable)")
    args = parser.parse_args(argv)
    make_certs(args.directory, hosts=tuple(args.host))
    print(f"kpam certs: a CA and certificates for {', '.join(SUBJECTS)} in {args.directory}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
