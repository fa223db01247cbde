#!/usr/bin/env bash
# Install flexserve on the robot PC: a venv under the prefix with the package from this checkout,
# a dedicated service user, the configuration under /etc/flexserve, this install's certificates
# under /etc/flexserve/pki (mutual TLS for the daemon, the router and operators; docs/security.md)
# and the systemd units.
#
# Idempotent: re-running upgrades the package and the units and never overwrites a configuration
# file you edited (the new shipped version is written next to it as <name>.dist).
# --dry-run prints every action (as a shell command) and changes nothing.
set -euo pipefail

PREFIX=/opt/flexserve
CONFDIR=/etc/flexserve
UNITDIR=/etc/systemd/system
SERVICE_USER=flexserve
PYTHON=python3
LAN_ADDRESS=""
PLACEHOLDER_ADDRESS=192.0.2.10   # the LAN address shipped in deploy/zenoh-*.json5
SHIPPED_CONFDIR=/etc/flexserve   # the paths written in the shipped units and Zenoh files
DAEMON_ZENOH=zenoh-daemon.json5  # the daemon's Zenoh file on the robot PC (mTLS listener)
DRY_RUN=0
ENABLE=1
WITH_VIEWER=0

usage() {
    cat <<EOF
usage: $0 [options]
  --prefix DIR         venv and documentation (default $PREFIX)
  --confdir DIR        configuration (default $CONFDIR)
  --unitdir DIR        systemd units (default $UNITDIR)
  --user NAME          service user, created if missing (default $SERVICE_USER)
  --python EXE         Python >= 3.11 for the venv (default $PYTHON)
  --lan-address ADDR   the robot PC's IPv4 address on the subscribers' LAN, written into
                       the Zenoh files and the certificates (default: leave the placeholder
                       $PLACEHOLDER_ADDRESS)
  --with-viewer        also enable flexserve-viewer.service
  --no-enable          install the units but do not enable them
  --dry-run            print what would be done, change nothing
  -h, --help           this text
EOF
}

die() { printf 'install.sh: %s\n' "$*" >&2; exit 2; }
note() { printf '%s\n' "$*"; }

while [ $# -gt 0 ]; do
    case "$1" in
        --prefix) [ $# -ge 2 ] || die "--prefix needs a value"; PREFIX=$2; shift 2 ;;
        --confdir) [ $# -ge 2 ] || die "--confdir needs a value"; CONFDIR=$2; shift 2 ;;
        --unitdir) [ $# -ge 2 ] || die "--unitdir needs a value"; UNITDIR=$2; shift 2 ;;
        --user) [ $# -ge 2 ] || die "--user needs a value"; SERVICE_USER=$2; shift 2 ;;
        --python) [ $# -ge 2 ] || die "--python needs a value"; PYTHON=$2; shift 2 ;;
        --lan-address) [ $# -ge 2 ] || die "--lan-address needs a value"; LAN_ADDRESS=$2; shift 2 ;;
        --with-viewer) WITH_VIEWER=1; shift ;;
        --no-enable) ENABLE=0; shift ;;
        --dry-run) DRY_RUN=1; shift ;;
        -h|--help) usage; exit 0 ;;
        *) usage >&2; die "unknown option: $1" ;;
    esac
done

SRC=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
[ -f "$SRC/pyproject.toml" ] || die "$SRC is not a flexserve checkout (no pyproject.toml)"
if [ -n "$LAN_ADDRESS" ]; then
    [[ $LAN_ADDRESS =~ ^([0-9]{1,3}\.){3}[0-9]{1,3}$ ]] || die "--lan-address $LAN_ADDRESS: expected an IPv4 address like 192.168.1.20"
fi
for dir in "$PREFIX" "$CONFDIR" "$UNITDIR"; do
    case "$dir" in /*) ;; *) die "$dir: directories must be absolute paths" ;; esac
done
[[ $SERVICE_USER =~ ^[a-z_][a-z0-9_-]*$ ]] || die "--user $SERVICE_USER: not a valid user name"
command -v "$PYTHON" >/dev/null 2>&1 || die "$PYTHON not found (use --python)"
"$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' || die "$PYTHON is older than 3.11"
if [ "$DRY_RUN" -eq 0 ] && [ "$(id -u)" -ne 0 ]; then
    die "run as root (sudo $0 ...), or with --dry-run to see what it would do"
fi

# run CMD ARGS...: execute, or print it (shell-quoted) under --dry-run
run() {
    if [ "$DRY_RUN" -eq 1 ]; then
        printf '+'
        printf ' %q' "$@"
        printf '\n'
    else
        "$@"
    fi
}

# render_unit NAME: the shipped unit with this installation's paths and user, on stdout
render_unit() {
    sed -e "s#/opt/flexserve#${PREFIX}#g" \
        -e "s#${SHIPPED_CONFDIR}#${CONFDIR}#g" \
        -e "s#^User=flexserve\$#User=${SERVICE_USER}#" \
        -e "s#^Group=flexserve\$#Group=${SERVICE_USER}#" \
        "$SRC/deploy/$1"
}

# render_config FILE: a shipped config file for this install: the deploy Zenoh files with this
# confdir and the LAN address, the daemon's configuration naming the mTLS Zenoh file
render_config() {
    case "$(basename "$1")" in
        zenoh-*.json5)
            if [ "$(dirname "$1")" = "$SRC/deploy" ]; then
                sed -e "s#${SHIPPED_CONFDIR}/#${CONFDIR}/#g" \
                    -e "s#${PLACEHOLDER_ADDRESS//./\\.}#${LAN_ADDRESS:-$PLACEHOLDER_ADDRESS}#g" "$1"
            else
                cat "$1"
            fi ;;
        flexserve.toml)
            sed -e "s#^config_file = \"zenoh-peer.json5\"#config_file = \"${DAEMON_ZENOH}\"#" "$1" ;;
        *) cat "$1" ;;
    esac
}

STAGING=$(mktemp -d -t flexserve-install.XXXXXX)
trap 'rm -rf "$STAGING"' EXIT

# install_config FILE: into CONFDIR unless an edited copy is there (then as .dist)
install_config() {
    local name dest staged
    name=$(basename "$1")
    dest="$CONFDIR/$name"
    staged="$STAGING/$name"
    render_config "$1" >"$staged"
    if [ "$name" = flexserve.toml ] && ! grep -q "^config_file = \"${DAEMON_ZENOH}\"" "$staged"; then
        die "$1: no [zenoh] config_file = \"zenoh-peer.json5\" line to point at $DAEMON_ZENOH"
    fi
    if [ "$DRY_RUN" -eq 1 ] && [ -n "$LAN_ADDRESS" ] && grep -q "${PLACEHOLDER_ADDRESS//./\\.}" "$1"; then
        note "    ($name with $LAN_ADDRESS in place of $PLACEHOLDER_ADDRESS)"
    fi
    if [ ! -e "$dest" ]; then
        run install -m 0644 "$staged" "$dest"
    elif cmp -s "$staged" "$dest"; then
        note "unchanged: $dest"
    else
        run install -m 0644 "$staged" "$dest.dist"
        note "kept your edited $dest; the shipped version is in $dest.dist"
    fi
}

note "flexserve from $SRC -> venv $PREFIX/venv, config $CONFDIR, units $UNITDIR, user $SERVICE_USER"

# 1. the service user (no login, no home)
if id -u "$SERVICE_USER" >/dev/null 2>&1; then
    note "user $SERVICE_USER exists"
else
    run useradd --system --user-group --no-create-home --home-dir /nonexistent \
        --shell /usr/sbin/nologin --comment "flexserve daemon" "$SERVICE_USER"
fi

# 2. the venv and the package (a copy of this checkout, not an editable link)
if [ -x "$PREFIX/venv/bin/python" ]; then
    note "venv exists: $PREFIX/venv"
else
    run install -d -m 0755 "$PREFIX"
    run "$PYTHON" -m venv "$PREFIX/venv"
fi
run "$PREFIX/venv/bin/python" -m pip install --upgrade --no-input "$SRC"
run install -D -m 0644 "$SRC/deploy/README.md" "$PREFIX/share/deploy/README.md"

# 3. configuration: the daemon's and viewer's (web_config/) and the robot PC's Zenoh files (deploy/)
run install -d -m 0755 "$CONFDIR"
for file in "$SRC"/web_config/*.toml "$SRC"/web_config/*.json5 "$SRC"/deploy/zenoh-*.json5; do
    install_config "$file"
done
if [ -z "$LAN_ADDRESS" ]; then
    note "note: $CONFDIR/zenoh-router.json5 still listens on the placeholder $PLACEHOLDER_ADDRESS:" \
         "re-run with --lan-address (it also goes into the certificates)"
fi

# 4. this install's identities: a private CA and mutual-TLS certificates (0600 keys; the CA key
#    stays root's, the daemon/router/operator keys go to the service user). Re-running keeps them.
pki=(--pki-dir "$CONFDIR/pki" --owner "$SERVICE_USER" --address 127.0.0.1)
[ -n "$LAN_ADDRESS" ] && pki+=(--address "$LAN_ADDRESS")
run "$PREFIX/venv/bin/python" -m flexserve.bus.auth "${pki[@]}"

# 5. systemd units
run install -d -m 0755 "$UNITDIR"
for unit in flexserve-daemon.service flexserve-router.service flexserve-viewer.service; do
    render_unit "$unit" >"$STAGING/$unit"
    run install -m 0644 "$STAGING/$unit" "$UNITDIR/$unit"
    [ "$DRY_RUN" -eq 1 ] && note "    $(grep '^ExecStart=' "$STAGING/$unit")"
done
units=(flexserve-router.service flexserve-daemon.service)
[ "$WITH_VIEWER" -eq 1 ] && units+=(flexserve-viewer.service)
if command -v systemctl >/dev/null 2>&1 || [ "$DRY_RUN" -eq 1 ]; then
    run systemctl daemon-reload
    [ "$ENABLE" -eq 1 ] && run systemctl enable "${units[@]}"
else
    note "no systemctl here: units installed, not enabled"
fi

note "next: edit $CONFDIR/flexserve.toml ([ft_sensor] host/http_port/bind_host, [robot_controller] host),"
note "      check the devices: $PREFIX/venv/bin/flexserve probe --config $CONFDIR/flexserve.toml"
note "      then: systemctl start ${units[*]}"
note "      operators: $CONFDIR/zenoh-operator.json5 (certificate in $CONFDIR/pki); anonymous sessions are read-only"
