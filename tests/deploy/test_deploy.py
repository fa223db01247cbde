"""deploy/: the Zenoh files load in zenoh itself and fit together, the access control trusts
certificates only (what it lets through is shown live in tests/faults/test_access.py), the units
run commands that exist, install.sh --dry-run changes nothing and is idempotent, and the script is
shellcheck-clean where shellcheck exists.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import zenoh

from flexserve import cli
from flexserve.bus import keys
from flexserve.bus.auth import common_name
from flexserve.bus.router import RouterSettings, describe, router_config

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
WEB_CONFIG = ROOT / "web_config"
UNITS = ("flexserve-daemon.service", "flexserve-router.service", "flexserve-viewer.service")
PLACEHOLDER = "192.0.2.10"


def get(config: zenoh.Config, key: str) -> object:
    return json.loads(config.get_json(key))


# ------------------------------------------------------------------------------------- zenoh files


@pytest.mark.unit
@pytest.mark.parametrize("path", sorted(DEPLOY.glob("*.json5")), ids=lambda p: p.name)
def test_json5_files_load_in_zenoh(path: Path) -> None:
    assert isinstance(zenoh.Config.from_file(str(path)), zenoh.Config)


def load(name: str) -> zenoh.Config:
    return zenoh.Config.from_file(str(DEPLOY / name))


def tls(config: zenoh.Config) -> dict:
    return get(config, "transport/link/tls")


@pytest.mark.unit
def test_router_is_the_door_and_the_daemon_listens_on_loopback_tls_only() -> None:
    router, daemon = load("zenoh-router.json5"), load("zenoh-daemon.json5")
    assert get(router, "mode") == "router" and get(daemon, "mode") == "peer"
    assert get(router, "listen/endpoints") == ["tcp/127.0.0.1:7447", f"tcp/{PLACEHOLDER}:7447", f"tls/{PLACEHOLDER}:7448"]
    assert get(router, "connect/endpoints") == get(daemon, "listen/endpoints") == ["tls/127.0.0.1:7448"]
    for config in (router, daemon):
        assert get(config, "scouting/multicast/enabled") is False and get(config, "scouting/gossip/enabled") is False
        assert tls(config)["enable_mtls"] is True and tls(config)["root_ca_certificate"] == "/etc/flexserve/pki/ca.pem"
    assert tls(daemon)["listen_certificate"] == "/etc/flexserve/pki/daemon.pem"
    assert tls(router)["connect_certificate"] == tls(router)["listen_certificate"] == "/etc/flexserve/pki/router.pem"
    effective = router_config(RouterSettings(config_file=DEPLOY / "zenoh-router.json5",
                                             access_control_file=DEPLOY / "zenoh-access-control.json5"))
    assert get(effective, "listen/endpoints") == get(router, "listen/endpoints")
    assert "access control: on (default deny)" in describe(effective) and "required (mutual TLS)" in describe(effective)


@pytest.mark.unit
def test_clients_connect_to_the_router_only() -> None:
    router_listen = get(load("zenoh-router.json5"), "listen/endpoints")
    anonymous, operator = load("zenoh-remote-client.json5"), load("zenoh-operator.json5")
    assert get(anonymous, "connect/endpoints") == [f"tcp/{PLACEHOLDER}:7447"]
    assert get(operator, "connect/endpoints") == [f"tls/{PLACEHOLDER}:7448"]
    for client in (anonymous, operator):
        assert get(client, "mode") == "client" and set(get(client, "connect/endpoints")) <= set(router_listen)
        assert get(client, "listen/endpoints") == [] and get(client, "scouting/multicast/enabled") is False
    assert tls(operator)["enable_mtls"] is True
    assert tls(operator)["connect_private_key"] == "/etc/flexserve/pki/operator.key"


@pytest.mark.unit
def test_access_control_trusts_certificates_not_interfaces_or_zids() -> None:
    acl = get(load("zenoh-access-control.json5"), "access_control")
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {rule["id"]: rule for rule in acl["rules"]}
    subjects = {subject["id"]: subject for subject in acl["subjects"]}
    for policy in acl["policies"]:
        assert set(policy["rules"]) <= set(rules) and set(policy["subjects"]) <= set(subjects)
    for subject in subjects.values():  # nothing a session can claim or a local user shares
        assert not {"interfaces", "zids", "link_protocols", "usernames"} & {k for k, v in subject.items() if v}, subject
    assert subjects["authenticated"]["cert_common_names"] == [common_name("daemon"), common_name("operator")]
    (everyone,) = [p for p in acl["policies"] if p["subjects"] == ["anyone"]]
    granted = [rules[r] for r in everyone["rules"]]
    assert all(rule["permission"] == "allow" for rule in granted)
    ingress = {m for rule in granted if "ingress" in rule["flows"] for m in rule["messages"]}
    assert ingress == {"declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query"}
    # the only queries anyone may make: the config, and /tf_static's cache (ROS 2 late joiners); never
    # a command, never a ROS 2 service
    assert [rule["key_exprs"] for rule in granted if "query" in rule["messages"] and "ingress" in rule["flows"]] == [
        [keys.any_robot(keys.CONFIG)], ["*/tf_static/**"]]
    assert keys.COMMAND_WILDCARD in rules["operate"]["key_exprs"]  # "flexserve/**" never matches @cmd


@pytest.mark.unit
def test_no_secret_or_identity_in_the_repository() -> None:
    shipped = [path for path in (*DEPLOY.iterdir(), *WEB_CONFIG.iterdir()) if path.suffix in (".json5", ".toml")]
    for path in shipped:
        text = path.read_text(errors="replace")
        assert "PRIVATE KEY" not in text and "password" not in text.lower(), path
        assert not re.search(r"\bzids?\s*:", text) and not re.search(r"\bid\s*:\s*\"[0-9a-f]{8,}\"", text), path


# ------------------------------------------------------------------------------------------ units


def unit_sections(path: Path) -> dict[str, dict[str, list[str]]]:
    """systemd unit -> section -> key -> values (a key may repeat)."""
    sections: dict[str, dict[str, list[str]]] = {}
    current: dict[str, list[str]] | None = None
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            current = sections.setdefault(line.strip("[]"), {})
            continue
        key, _, value = line.partition("=")
        assert current is not None, f"{path.name}: {line!r} before any section"
        current.setdefault(key, []).append(value)
    return sections


@pytest.mark.unit
@pytest.mark.parametrize("unit", UNITS)
def test_units_run_existing_commands_as_the_service_user_hardened(unit: str) -> None:
    service = unit_sections(DEPLOY / unit)["Service"]
    (exec_start,) = service["ExecStart"]
    executable, subcommand, *arguments = exec_start.split()
    assert executable == "/opt/flexserve/venv/bin/flexserve"
    assert 'flexserve = "flexserve.cli:main"' in (ROOT / "pyproject.toml").read_text()
    assert subcommand in cli.COMMANDS
    args = cli.build_parser(subcommand).parse_args([subcommand, *arguments])  # the flags exist
    config = Path(args.config)
    assert config.parent == Path("/etc/flexserve")
    assert (WEB_CONFIG / config.name).exists() or (DEPLOY / config.name).exists()  # install.sh installs it
    for key, value in {"User": "flexserve", "Restart": "on-failure", "NoNewPrivileges": "yes",
                       "ProtectSystem": "strict", "ProtectHome": "yes", "PrivateTmp": "yes"}.items():
        assert service[key] == [value], (unit, key)
    assert unit_sections(DEPLOY / unit)["Install"]["WantedBy"] == ["multi-user.target"]


@pytest.mark.live
@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze")
@pytest.mark.parametrize("unit", UNITS)
def test_units_pass_systemd_analyze_verify(unit: str) -> None:
    result = subprocess.run(["systemd-analyze", "verify", "--man=no", str(DEPLOY / unit)],
                            capture_output=True, text=True, timeout=30, check=False)
    complaints = [line for line in (result.stdout + result.stderr).splitlines()
                  if line.strip() and "is not executable" not in line]  # /opt/flexserve is not installed here
    assert complaints == []


# ------------------------------------------------------------------------------------ install.sh


def install(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["bash", str(DEPLOY / "install.sh"), *argv], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "LC_ALL": "C"}, check=False)


def dirs(tmp_path: Path) -> tuple[Path, Path, Path, list[str]]:
    prefix, confdir, unitdir = tmp_path / "opt" / "flexserve", tmp_path / "etc" / "flexserve", tmp_path / "units"
    return prefix, confdir, unitdir, ["--prefix", str(prefix), "--confdir", str(confdir), "--unitdir", str(unitdir)]


@pytest.mark.live
def test_dry_run_prints_every_step_and_changes_nothing(tmp_path: Path) -> None:
    prefix, confdir, unitdir, flags = dirs(tmp_path)
    result = install("--dry-run", *flags, "--user", "flexserve-nosuchuser", "--lan-address", "192.168.10.5")
    assert result.returncode == 0, result.stderr
    out = result.stdout
    assert "+ useradd --system" in out and "flexserve-nosuchuser" in out
    assert f"-m venv {prefix}/venv" in out
    assert f"{prefix}/venv/bin/python -m pip install --upgrade --no-input {ROOT}" in out
    for name in [p.name for p in WEB_CONFIG.iterdir() if p.suffix in (".toml", ".json5")] + \
                [p.name for p in DEPLOY.glob("zenoh-*.json5")]:
        assert f" {confdir}/{name}\n" in out, name
    assert f"zenoh-router.json5 with 192.168.10.5 in place of {PLACEHOLDER}" in out
    for unit in UNITS:
        assert f" {unitdir}/{unit}\n" in out
    assert f"ExecStart={prefix}/venv/bin/flexserve run --config {confdir}/flexserve.toml" in out
    assert (f"ExecStart={prefix}/venv/bin/flexserve router --config {confdir}/zenoh-router.json5 "
            f"--access-control {confdir}/zenoh-access-control.json5") in out
    assert (f"+ {prefix}/venv/bin/python -m flexserve.bus.auth --pki-dir {confdir}/pki --owner flexserve-nosuchuser "
            "--address 127.0.0.1 --address 192.168.10.5\n") in out
    assert "+ systemctl enable flexserve-router.service flexserve-daemon.service\n" in out  # viewer: opt-in
    assert list(tmp_path.iterdir()) == []  # nothing was created


@pytest.mark.live
def test_rerun_keeps_edited_config_and_existing_venv(tmp_path: Path) -> None:
    prefix, confdir, _, flags = dirs(tmp_path)
    (prefix / "venv" / "bin").mkdir(parents=True)
    (prefix / "venv" / "bin" / "python").write_text("")
    (prefix / "venv" / "bin" / "python").chmod(0o755)
    confdir.mkdir(parents=True)
    shutil.copy(WEB_CONFIG / "viewer.toml", confdir / "viewer.toml")
    edited = (WEB_CONFIG / "flexserve.toml").read_text().replace('host = "127.0.0.1"', 'host = "192.168.1.1"', 1)
    (confdir / "flexserve.toml").write_text(edited)
    result = install("--dry-run", *flags, "--with-viewer")
    assert result.returncode == 0, result.stderr
    out = result.stdout
    assert f"venv exists: {prefix}/venv" in out and "-m venv" not in out
    assert f"unchanged: {confdir}/viewer.toml" in out
    assert f"{confdir}/flexserve.toml.dist\n" in out and f"kept your edited {confdir}/flexserve.toml" in out
    assert f"placeholder {PLACEHOLDER}" in out  # no --lan-address: told to set it
    assert "flexserve-viewer.service\n" in out.split("systemctl enable")[1]
    assert (confdir / "flexserve.toml").read_text() == edited and not (confdir / "flexserve.toml.dist").exists()


def render(name: str, source: Path, confdir: Path, lan_address: str) -> str:
    """install.sh's render_config of one file, run by bash from the script's own text."""
    script = (DEPLOY / "install.sh").read_text()
    settings = re.findall(r"^(?:PLACEHOLDER_ADDRESS|SHIPPED_CONFDIR|DAEMON_ZENOH)=\S+", script, re.MULTILINE)
    function = re.search(r"^render_config\(\) \{\n.*?^\}\n", script, re.MULTILINE | re.DOTALL).group(0)
    program = "\n".join([*settings, function, f'render_config "$SRC/{source.name}/{name}"'])
    result = subprocess.run(["bash", "-c", program], capture_output=True, text=True, timeout=30, check=True,
                            env={**os.environ, "SRC": str(ROOT), "CONFDIR": str(confdir), "LAN_ADDRESS": lan_address})
    return result.stdout


@pytest.mark.unit
def test_install_renders_the_daemon_onto_mtls_and_the_files_onto_this_install(tmp_path: Path) -> None:
    confdir = tmp_path / "conf"
    toml = render("flexserve.toml", WEB_CONFIG, confdir, "192.168.10.5")
    assert '\nconfig_file = "zenoh-daemon.json5"' in toml and "zenoh-peer.json5" not in toml
    for name in ("zenoh-daemon.json5", "zenoh-router.json5", "zenoh-operator.json5", "zenoh-remote-client.json5"):
        rendered = tmp_path / name
        rendered.write_text(render(name, DEPLOY, confdir, "192.168.10.5"))
        text = rendered.read_text()
        assert "/etc/flexserve" not in text and PLACEHOLDER not in text, name
        zenoh.Config.from_file(str(rendered))
    router = zenoh.Config.from_file(str(tmp_path / "zenoh-router.json5"))
    assert get(router, "listen/endpoints")[1:] == ["tcp/192.168.10.5:7447", "tls/192.168.10.5:7448"]
    assert tls(router)["root_ca_certificate"] == f"{confdir}/pki/ca.pem"
    assert render("zenoh-peer.json5", WEB_CONFIG, confdir, "192.168.10.5") == (WEB_CONFIG / "zenoh-peer.json5").read_text()


@pytest.mark.live
@pytest.mark.parametrize(
    ("argv", "message"),
    [(("--lan-address", "robot-pc"), "expected an IPv4 address"), (("--bogus",), "unknown option"),
     (("--prefix", "relative/dir"), "absolute"), (("--user", "Bad User"), "not a valid user name")],
)
def test_bad_options_are_refused(argv: tuple[str, ...], message: str) -> None:
    result = install("--dry-run", *argv)
    assert result.returncode == 2 and message in result.stderr


@pytest.mark.live
@pytest.mark.skipif(shutil.which("shellcheck") is None, reason="shellcheck not installed (apt install shellcheck)")
def test_install_script_is_shellcheck_clean() -> None:
    result = subprocess.run(["shellcheck", str(DEPLOY / "install.sh")], capture_output=True, text=True, timeout=60,
                            check=False)
    assert result.returncode == 0, result.stdout


@pytest.mark.unit
def test_install_script_is_executable_and_strict() -> None:
    script = DEPLOY / "install.sh"
    assert os.access(script, os.X_OK)
    assert re.search(r"^set -euo pipefail$", script.read_text(), re.MULTILINE)
