"""flexserve.bus.auth: the per-install CA and identities that install.sh creates (openssl, files 0600)."""

from __future__ import annotations

import shutil
import stat
import subprocess
from pathlib import Path

import pytest

from flexserve.bus.auth import IDENTITIES, PkiSettings, common_name, ensure_pki, main

pytestmark = [
    pytest.mark.live,  # runs the openssl command
    pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed"),
]


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def openssl(*args: str) -> str:
    return subprocess.run(["openssl", *args], capture_output=True, text=True, timeout=30, check=True).stdout


def test_identities_are_signed_by_the_install_ca_with_private_keys_0600(tmp_path: Path) -> None:
    settings = PkiSettings(directory=tmp_path / "pki", addresses=("127.0.0.1", "192.168.10.5"))
    created = ensure_pki(settings)
    assert len(created) == 1 + len(IDENTITIES) and all(line.startswith(("created", "issued")) for line in created)
    assert mode(settings.directory) == 0o750
    for name in ("ca", *IDENTITIES):
        assert mode(settings.key(name)) == 0o600 and mode(settings.certificate(name)) == 0o644, name
    for identity in IDENTITIES:
        cert = str(settings.certificate(identity))
        assert openssl("verify", "-CAfile", str(settings.certificate("ca")), cert).strip().endswith(": OK")
        assert f"CN = {common_name(identity)}" in openssl("x509", "-in", cert, "-noout", "-subject")
        san = openssl("x509", "-in", cert, "-noout", "-ext", "subjectAltName")
        assert "IP Address:127.0.0.1" in san and "IP Address:192.168.10.5" in san


def test_rerun_keeps_what_exists_and_reissues_for_a_new_address(tmp_path: Path) -> None:
    settings = PkiSettings(directory=tmp_path / "pki")
    ensure_pki(settings)
    ca, key = settings.certificate("ca").read_bytes(), settings.key("daemon").read_bytes()
    assert all(line.startswith("kept") for line in ensure_pki(settings))
    assert settings.key("daemon").read_bytes() == key
    moved = PkiSettings(directory=settings.directory, addresses=("127.0.0.1", "10.1.2.3"))
    assert [line.split()[0] for line in ensure_pki(moved)] == ["issued"] * len(IDENTITIES)
    assert settings.certificate("ca").read_bytes() == ca and settings.key("daemon").read_bytes() != key
    other = PkiSettings(directory=tmp_path / "other")
    ensure_pki(other)  # another install: its CA does not vouch for this one's certificates
    result = subprocess.run(["openssl", "verify", "-CAfile", str(other.certificate("ca")), str(settings.certificate("operator"))],
                            capture_output=True, text=True, timeout=30, check=False)
    assert result.returncode != 0


@pytest.mark.parametrize(("argv", "message"), [
    (["--address", "robot-pc"], "address = 'robot-pc': must be an IPv4 or IPv6 address"),
    (["--days", "0"], "valid_days = 0: must be an integer in [1, 36500]"),
    (["--owner", "no-such-user-here"], "no-such-user-here"),
])
def test_bad_arguments_are_one_line_errors(tmp_path: Path, argv: list[str], message: str,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--pki-dir", str(tmp_path / "pki"), *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    with pytest.raises(ValueError, match="identity = 'viewer'"):
        common_name("viewer")
