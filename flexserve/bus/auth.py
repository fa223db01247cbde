"""Per-install identities for the Zenoh bus: a private CA and mutual-TLS certificates.

``deploy/install.sh`` calls ``python -m flexserve.bus.auth --pki-dir /etc/flexserve/pki ...`` once
per install (re-running keeps what exists). The deploy Zenoh files (``deploy/zenoh-daemon.json5``,
``zenoh-router.json5``, ``zenoh-operator.json5``) point at these files, and the router's access
control (``deploy/zenoh-access-control.json5``) grants by the certificate's common name:

===============  ======================  ====================================================
file             common name (CN)        who holds it
===============  ======================  ====================================================
``ca.pem``       ``flexserve-ca ...``    everyone (public): verifies the other side's certificate
``ca.key``       --                      root only: signs new certificates (never leaves the PC)
``daemon.*``     ``flexserve-daemon``    the daemon: its TLS listener, the router lets it publish
``router.*``     ``flexserve-router``    the router: its TLS listener and its link to the daemon
``operator.*``   ``flexserve-operator``  operator stations and tools: may call commands
===============  ======================  ====================================================

Why certificates and not Zenoh's user/password (``transport/auth/usrpwd``): a Zenoh instance with
usrpwd configured refuses every session that brings no credentials, on all its listeners, so an
anonymous read-only subscriber could not exist beside an authenticated operator. A TLS listener
with ``enable_mtls`` admits only holders of a certificate signed by ``ca.pem``, while a plain TCP
listener of the same router admits anonymous sessions that access control then keeps read-only.

The certificates are made by the ``openssl`` command-line tool (the standard tool for this on
every Linux distribution; the Python standard library cannot write X.509 certificates). Private
keys are written 0600; ``--owner`` hands the daemon, router and operator keys to the service user.
"""

from __future__ import annotations

import argparse
import ipaddress
import os
import secrets
import shutil
import socket
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

IDENTITIES = ("daemon", "router", "operator")
CA_NAME = "ca"
DEFAULT_ADDRESSES = ("127.0.0.1",)
DEFAULT_VALID_DAYS = 3650  # a lab robot PC; re-run with --renew to issue new ones
_OPENSSL_TIMEOUT_S = 30.0


def common_name(identity: str) -> str:
    """The certificate CN of ``identity`` (one of :data:`IDENTITIES`), as access control names it."""
    if identity not in IDENTITIES:
        raise ValueError(f"identity = {identity!r}: must be one of {', '.join(IDENTITIES)}")
    return f"flexserve-{identity}"


@dataclass(frozen=True)
class PkiSettings:
    """Where the certificates go and what they cover.

    directory: the PKI folder (created 0750). addresses: IPv4/IPv6 addresses the TLS listeners
    are reached at (subjectAltName of every certificate; a client checks the one it dials).
    owner: user that gets the identity keys (``None``: leave them to the caller). renew: issue new
    identity certificates and keys even where valid ones exist (the CA is kept).
    """

    directory: Path
    addresses: tuple[str, ...] = DEFAULT_ADDRESSES
    owner: str | None = None
    valid_days: int = DEFAULT_VALID_DAYS
    renew: bool = False

    def __post_init__(self) -> None:
        for address in self.addresses:
            try:
                ipaddress.ip_address(address)
            except ValueError:
                raise ValueError(f"address = {address!r}: must be an IPv4 or IPv6 address, e.g. 192.168.1.20") from None
        if not self.addresses:
            raise ValueError("addresses: give at least one (the default is 127.0.0.1)")
        if not (isinstance(self.valid_days, int) and 1 <= self.valid_days <= 36500):
            raise ValueError(f"valid_days = {self.valid_days!r}: must be an integer in [1, 36500]")

    def key(self, name: str) -> Path:
        return self.directory / f"{name}.key"

    def certificate(self, name: str) -> Path:
        return self.directory / f"{name}.pem"


def _openssl(*args: str) -> str:
    executable = shutil.which("openssl")
    if executable is None:
        raise RuntimeError("openssl not found: install it (Debian/Ubuntu: apt install openssl)")
    result = subprocess.run([executable, *args], capture_output=True, text=True, timeout=_OPENSSL_TIMEOUT_S, check=False)
    if result.returncode != 0:
        raise RuntimeError(f"openssl {args[0]} failed: {result.stderr.strip()}")
    return result.stdout


def _new_key(path: Path) -> None:
    """An EC P-256 private key, written 0600 from the start."""
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.close(descriptor)
    os.chmod(path, 0o600)
    _openssl("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", str(path))
    os.chmod(path, 0o600)


def _serial() -> str:
    return "0x" + secrets.token_hex(16)


def _make_ca(settings: PkiSettings) -> None:
    key, cert = settings.key(CA_NAME), settings.certificate(CA_NAME)
    _new_key(key)
    subject = f"/CN=flexserve-ca {socket.gethostname()[:32]} {secrets.token_hex(4)}"  # one per install
    _openssl("req", "-x509", "-new", "-key", str(key), "-out", str(cert), "-days", str(settings.valid_days),
             "-subj", subject, "-set_serial", _serial(),
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    os.chmod(cert, 0o644)


def _covers(cert: Path, addresses: Sequence[str]) -> bool:
    """True if ``cert`` exists and its subjectAltName lists every address."""
    if not cert.exists():
        return False
    text = _openssl("x509", "-in", str(cert), "-noout", "-ext", "subjectAltName")
    listed = {ipaddress.ip_address(part.split(":", 1)[1].strip()) for part in text.replace("\n", ",").split(",")
              if part.strip().startswith("IP Address:")}
    return {ipaddress.ip_address(a) for a in addresses} <= listed


def _issue(settings: PkiSettings, identity: str) -> None:
    key, cert = settings.key(identity), settings.certificate(identity)
    _new_key(key)
    alt_names = ",".join(["DNS:localhost", *(f"IP:{a}" for a in settings.addresses)])
    with tempfile.TemporaryDirectory() as scratch:
        request = Path(scratch) / "request.csr"
        extensions = Path(scratch) / "extensions.cnf"
        extensions.write_text(
            f"subjectAltName={alt_names}\nbasicConstraints=critical,CA:FALSE\n"
            "keyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\n"
        )
        _openssl("req", "-new", "-key", str(key), "-out", str(request), "-subj", f"/CN={common_name(identity)}")
        _openssl("x509", "-req", "-in", str(request), "-CA", str(settings.certificate(CA_NAME)),
                 "-CAkey", str(settings.key(CA_NAME)), "-set_serial", _serial(), "-days", str(settings.valid_days),
                 "-extfile", str(extensions), "-out", str(cert))
    os.chmod(cert, 0o644)


def ensure_pki(settings: PkiSettings) -> list[str]:
    """Create the CA and every identity's key and certificate that is missing; one line per action.

    An identity certificate is re-issued when ``renew`` is set or when it does not list every
    requested address (e.g. after ``install.sh --lan-address`` changed). The CA is never replaced:
    delete ``ca.key`` and ``ca.pem`` to start over (every holder then needs new files).
    """
    settings.directory.mkdir(mode=0o750, parents=True, exist_ok=True)
    actions = []
    if not (settings.key(CA_NAME).exists() and settings.certificate(CA_NAME).exists()):
        _make_ca(settings)
        actions.append(f"created {settings.certificate(CA_NAME)} (new certificate authority)")
    for identity in IDENTITIES:
        cert = settings.certificate(identity)
        if settings.renew or not settings.key(identity).exists() or not _covers(cert, settings.addresses):
            _issue(settings, identity)
            actions.append(f"issued {cert} (CN={common_name(identity)}, {', '.join(settings.addresses)})")
        else:
            actions.append(f"kept {cert}")
        if settings.owner is not None:
            shutil.chown(settings.key(identity), user=settings.owner, group=settings.owner)
    if settings.owner is not None:
        shutil.chown(settings.directory, group=settings.owner)
    return actions


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m flexserve.bus.auth", description=__doc__.split("\n\n")[0])
    parser.add_argument("--pki-dir", type=Path, required=True, help="folder of the CA and certificates")
    parser.add_argument("--address", action="append", metavar="ADDR",
                        help=f"address of a TLS listener, repeatable (default {DEFAULT_ADDRESSES[0]})")
    parser.add_argument("--owner", help="service user that gets the identity keys (needs root)")
    parser.add_argument("--days", type=int, default=DEFAULT_VALID_DAYS, help="validity [days] (default %(default)s)")
    parser.add_argument("--renew", action="store_true", help="issue new identity certificates and keys")
    args = parser.parse_args(argv)
    try:
        settings = PkiSettings(directory=args.pki_dir, addresses=tuple(args.address or DEFAULT_ADDRESSES),
                               owner=args.owner, valid_days=args.days, renew=args.renew)
        for line in ensure_pki(settings):
            print(line)
    except (ValueError, RuntimeError, OSError, LookupError, subprocess.TimeoutExpired) as error:
        print(f"flexserve.bus.auth: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
