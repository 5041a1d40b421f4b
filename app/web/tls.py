"""`python -m app cert`: a self-signed TLS certificate and key for a console exposed beyond loopback.

An exposed console without TLS sends its token and every reading in clear. A lab rarely has a CA at
hand, so this makes an ECDSA P-256 pair (the `cryptography` package) whose subject alternative
names cover the names the operators type; the browser asks once to trust it. The key is written
0600 and never overwritten: an existing pair is the operator's.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import os
import socket
import sys
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

DAYS = 365


def _san(names: list[str]) -> x509.SubjectAlternativeName:
    entries: list[x509.GeneralName] = []
    for name in dict.fromkeys(names):  # in order, once each
        try:
            entries.append(x509.IPAddress(ipaddress.ip_address(name)))
        except ValueError:
            entries.append(x509.DNSName(name))
    return x509.SubjectAlternativeName(entries)


def self_signed(names: list[str], *, days: int = DAYS) -> tuple[bytes, bytes]:
    """(certificate PEM, private key PEM) for `names` (host names and IP addresses)."""
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, names[0])])
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=days)).add_extension(_san(names), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .sign(key, hashes.SHA256()))
    key_pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                serialization.NoEncryption())
    return cert.public_bytes(serialization.Encoding.PEM), key_pem


def _write_new(path: Path, data: bytes, mode: int) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)  # O_EXCL: never over the operator's file
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m app cert", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=".", help="folder for console-cert.pem and console-key.pem (default: here)")
    ap.add_argument("--host", action="append", default=[], metavar="NAME",
                    help="a name or address operators use to reach the console (repeatable; this machine's "
                         "host name, localhost and 127.0.0.1 are always in)")
    ap.add_argument("--days", type=int, default=DAYS, help=f"validity (default {DAYS})")
    args = ap.parse_args(argv)
    if not 1 <= args.days <= 3650:
        print(f"error: --days = {args.days}: must be in [1, 3650]", file=sys.stderr)
        return 2
    out = Path(args.out)
    cert_path, key_path = out / "console-cert.pem", out / "console-key.pem"
    for p in (cert_path, key_path):
        if p.exists():
            print(f"error: {p} exists: it is kept (move it away to make a new pair)", file=sys.stderr)
            return 2
    cert, key = self_signed([*args.host, socket.gethostname(), "localhost", "127.0.0.1"], days=args.days)
    out.mkdir(parents=True, exist_ok=True)
    _write_new(key_path, key, 0o600)
    _write_new(cert_path, cert, 0o644)
    print(f"wrote {cert_path} and {key_path} (0600). Serve with:\n"
          f"  python -m app serve --set server.host=0.0.0.0 --set server.tls_cert={cert_path.resolve()} "
          f"--set server.tls_key={key_path.resolve()}")
    return 0
