"""A lab CA and one certificate per program: ``tse-fb certs DIR [--san ADDR ...]``.

Writes ``ca.pem``/``ca.key`` (keep the key off the lab PCs), and for each role of
:data:`tse_fb.access.ROLES` and the router ``<role>.pem``/``<role>.key``, the
common name being the role (the router's access control reads it). The router's
certificate names the addresses and host names the programs connect to
(``--san``): with ``verify_name_on_connect`` a client refuses a router whose
certificate does not name the address it dialled. EC P-256 keys, PKCS#8 PEM.
"""
from __future__ import annotations

import argparse
import datetime
import ipaddress
import os
from pathlib import Path

from .config import ConfigError


def _name(cn: str):
    from cryptography.x509.oid import NameOID
    from cryptography import x509
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "tse-fb lab"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _san(names):
    from cryptography import x509
    out = []
    for n in names:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(n)))
        except ValueError:
            out.append(x509.DNSName(n))
    return x509.SubjectAlternativeName(out)


def _write(path: Path, data: bytes, private: bool = False) -> None:
    path.write_bytes(data)
    if private:
        os.chmod(path, 0o600)


def _key_pem(key) -> bytes:
    from cryptography.hazmat.primitives import serialization
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def make_certs(out_dir: str | Path, roles, router_sans=("127.0.0.1", "localhost"), days: int = 825) -> dict[str, Path]:
    """Write the CA and a certificate per role (plus ``router``) into ``out_dir``; ``{name: cert path}``."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID

    if days < 1:
        raise ConfigError(f"certs: --days must be >= 1, got {days}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc) - datetime.timedelta(hours=1)  # clocks differ a little
    until = now + datetime.timedelta(days=days)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = _name("tse-fb lab CA")
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(now).not_valid_after(until)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True)
          .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
          .sign(ca_key, hashes.SHA256()))
    _write(out / "ca.pem", ca.public_bytes(serialization.Encoding.PEM))
    _write(out / "ca.key", _key_pem(ca_key), private=True)
    paths = {"ca": out / "ca.pem"}
    for name in (*roles, "router"):
        key = ec.generate_private_key(ec.SECP256R1())
        sans = tuple(router_sans) if name == "router" else (name.replace("_", "-"),)
        cert = (x509.CertificateBuilder().subject_name(_name(name)).issuer_name(ca_name)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now).not_valid_after(until)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.KeyUsage(True, False, False, False, False, False, False, False, False),
                               critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .add_extension(_san(sans), critical=False)
                .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                               critical=False)
                .sign(ca_key, hashes.SHA256()))
        _write(out / f"{name}.pem", cert.public_bytes(serialization.Encoding.PEM))
        _write(out / f"{name}.key", _key_pem(key), private=True)
        paths[name] = out / f"{name}.pem"
    return paths


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", help="folder to write ca.pem, ca.key and <role>.pem/.key into")
    p.add_argument("--san", action="append", default=None,
                   help="an IP address or host name the programs reach the router by (repeat; default 127.0.0.1, localhost)")
    p.add_argument("--roles", nargs="+", help="roles to make certificates for (default: every role of tse_fb.access)")
    p.add_argument("--days", type=int, default=825, help="validity (days)")


def main(args: argparse.Namespace) -> int:
    from .access import ROLES
    roles = args.roles or list(ROLES)
    unknown = [r for r in roles if r not in ROLES]
    if unknown:
        raise ConfigError(f"certs: unknown role(s) {unknown}; the roles are {list(ROLES)}")
    sans = args.san or ["127.0.0.1", "localhost"]
    paths = make_certs(args.dir, roles, sans, args.days)
    print(f"certs: CA and {len(paths) - 1} certificates ({', '.join(n for n in paths if n != 'ca')}) in {args.dir}; "
          f"router names {sans}. Give each PC its <role>.pem/.key and ca.pem only; keep ca.key apart.")
    return 0


__all__ = ["make_certs", "add_arguments", "main"]
