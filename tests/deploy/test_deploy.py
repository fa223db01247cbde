"""deploy/: the Zenoh files load in zenoh itself and fit together, the access-control example does
what it says (through a real router), the units run commands that exist, install.sh --dry-run
changes nothing and is idempotent, and the script is shellcheck-clean where shellcheck exists.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import time
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path

import pytest
import zenoh

from flexserve import cli
from flexserve.bus.router import RouterSettings, router_config
from flexserve.testing import free_port

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
WEB_CONFIG = ROOT / "web_config"
UNITS = ("flexserve-daemon.service", "flexserve-router.service", "flexserve-viewer.service")
PLACEHOLDER = "192.0.2.10"


def get(config: zenoh.Config, key: str) -> object:
    return json.loads(config.get_json(key))


# ------------------------------------------------------------------------------------- zenoh files


@pytest.mark.parametrize("path", sorted(DEPLOY.glob("*.json5")), ids=lambda p: p.name)
def test_json5_files_load_in_zenoh(path: Path) -> None:
    assert isinstance(zenoh.Config.from_file(str(path)), zenoh.Config)


def test_router_listens_on_the_lan_placeholder_and_connects_to_the_daemon() -> None:
    router = zenoh.Config.from_file(str(DEPLOY / "zenoh-router.json5"))
    daemon = zenoh.Config.from_file(str(WEB_CONFIG / "zenoh-peer.json5"))
    assert get(router, "mode") == "router"
    assert get(router, "listen/endpoints") == [f"tcp/{PLACEHOLDER}:7447"]  # explicit, never a wildcard
    assert get(router, "connect/endpoints") == get(daemon, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert get(router, "scouting/multicast/enabled") is False and get(router, "scouting/gossip/enabled") is False
    effective = router_config(RouterSettings(config_file=DEPLOY / "zenoh-router.json5"))
    assert get(effective, "listen/endpoints") == [f"tcp/{PLACEHOLDER}:7447"]


def test_remote_client_connects_to_the_router_only() -> None:
    client = zenoh.Config.from_file(str(DEPLOY / "zenoh-remote-client.json5"))
    router = zenoh.Config.from_file(str(DEPLOY / "zenoh-router.json5"))
    assert get(client, "mode") == "client"
    assert get(client, "connect/endpoints") == get(router, "listen/endpoints")
    assert get(client, "listen/endpoints") == [] and get(client, "scouting/multicast/enabled") is False


def test_access_control_policies_name_defined_rules_and_subjects() -> None:
    acl = get(zenoh.Config.from_file(str(DEPLOY / "zenoh-access-control.json5")), "access_control")
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {rule["id"]: rule for rule in acl["rules"]}
    subjects = {subject["id"] for subject in acl["subjects"]}
    for policy in acl["policies"]:
        assert set(policy["rules"]) <= set(rules) and set(policy["subjects"]) <= subjects
    assert rules["call-commands"]["key_exprs"] == ["flexserve/*/cmd/**"]
    everyone = [p for p in acl["policies"] if p["subjects"] == ["anyone"]]
    assert everyone and "call-commands" not in everyone[0]["rules"]


def session_config(mode: str, zid: str, connect: str) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("id", json.dumps(zid))
    config.insert_json5("listen/endpoints", "[]")
    config.insert_json5("connect/endpoints", json.dumps([connect]))
    config.insert_json5("scouting/multicast/enabled", "false")
    return config


@pytest.fixture
def acl_network(tmp_path: Path) -> Iterator[dict[str, zenoh.Session]]:
    """Router with the shipped ACL, a daemon-like peer, an operator and a stranger (both clients).

    Every link here arrives on `lo`, so the "robot-pc" subject (interface lo) would match all of
    them; the test names the daemon and the operator by zenoh id instead and keeps the rules as shipped.
    """
    zids = {"daemon": "d1d1d1d1", "operator": "a2a2a2a2", "stranger": "b3b3b3b3"}
    acl = get(zenoh.Config.from_file(str(DEPLOY / "zenoh-access-control.json5")), "access_control")
    for subject in acl["subjects"]:
        if subject["id"] == "robot-pc":
            subject.pop("interfaces")
            subject["zids"] = [zids["daemon"]]
        elif subject["id"] == "operator-stations-zid":
            subject["zids"] = [zids["operator"]]
    acl_file = tmp_path / "acl.json5"
    acl_file.write_text(json.dumps({"access_control": acl}))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with ExitStack() as stack:
        sessions = {"router": stack.enter_context(zenoh.open(router_config(
            RouterSettings(listen=(endpoint,), access_control_file=acl_file))))}
        sessions["daemon"] = stack.enter_context(zenoh.open(session_config("peer", zids["daemon"], endpoint)))
        for name in ("operator", "stranger"):
            sessions[name] = stack.enter_context(zenoh.open(session_config("client", zids[name], endpoint)))
        yield sessions


def test_only_operators_may_call_commands_everyone_may_subscribe(acl_network: dict[str, zenoh.Session]) -> None:
    daemon = acl_network["daemon"]
    prefix = "flexserve/acl-test"
    def answer(query: zenoh.Query) -> None:  # the daemon answers whatever reaches it
        query.reply(query.key_expr, f"answer to {query.key_expr}")

    handles = [daemon.declare_queryable(f"{prefix}/{suffix}", answer) for suffix in ("cmd/tare", "config")]
    token = daemon.liveliness().declare_token(f"{prefix}/alive")
    publisher = daemon.declare_publisher(f"{prefix}/status")
    subscribers = {n: acl_network[n].declare_subscriber(f"{prefix}/status") for n in ("operator", "stranger")}
    try:
        deadline = time.monotonic() + 5.0
        while not publisher.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)  # the second subscriber's declaration
        for i in range(3):
            publisher.put(f"status {i}")
        answered: dict[tuple[str, str], list[str]] = {}
        for caller in ("operator", "stranger"):
            for suffix in ("cmd/tare", "config"):
                replies = acl_network[caller].get(f"{prefix}/{suffix}", timeout=0.6)
                answered[caller, suffix] = [r.ok.payload.to_bytes().decode() for r in replies if r.ok is not None]
        for caller in ("operator", "stranger"):
            got = [s.payload.to_bytes().decode() for s in iter(subscribers[caller].try_recv, None)]
            assert got == ["status 0", "status 1", "status 2"], caller
            alive = [str(r.ok.key_expr) for r in acl_network[caller].liveliness().get("flexserve/*/alive", timeout=0.6)
                     if r.ok is not None]
            assert alive == [f"{prefix}/alive"], caller
        assert answered["operator", "cmd/tare"] == [f"answer to {prefix}/cmd/tare"]
        assert answered["stranger", "cmd/tare"] == []  # denied at the router: never reached the daemon
        assert answered["operator", "config"] == answered["stranger", "config"] == [f"answer to {prefix}/config"]
    finally:
        for entity in (*handles, *subscribers.values(), publisher, token):  # callbacks first (exit hang)
            entity.undeclare()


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
    assert "+ systemctl enable flexserve-router.service flexserve-daemon.service\n" in out  # viewer: opt-in
    assert list(tmp_path.iterdir()) == []  # nothing was created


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


@pytest.mark.parametrize(
    ("argv", "message"),
    [(("--lan-address", "robot-pc"), "expected an IPv4 address"), (("--bogus",), "unknown option"),
     (("--prefix", "relative/dir"), "absolute"), (("--user", "Bad User"), "not a valid user name")],
)
def test_bad_options_are_refused(argv: tuple[str, ...], message: str) -> None:
    result = install("--dry-run", *argv)
    assert result.returncode == 2 and message in result.stderr


@pytest.mark.skipif(shutil.which("shellcheck") is None, reason="shellcheck not installed (apt install shellcheck)")
def test_install_script_is_shellcheck_clean() -> None:
    result = subprocess.run(["shellcheck", str(DEPLOY / "install.sh")], capture_output=True, text=True, timeout=60,
                            check=False)
    assert result.returncode == 0, result.stdout


def test_install_script_is_executable_and_strict() -> None:
    script = DEPLOY / "install.sh"
    assert os.access(script, os.X_OK)
    assert re.search(r"^set -euo pipefail$", script.read_text(), re.MULTILINE)
