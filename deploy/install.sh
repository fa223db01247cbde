#!/usr/bin/env bash
# Install flexserve on the robot PC: a venv under the prefix with the package from this checkout,
# a dedicated service user, the configuration under /etc/flexserve and the systemd units.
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
PLACEHOLDER_ADDRESS=192.0.2.10   # the listen address shipped in deploy/zenoh-router.json5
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
                       zenoh-router.json5 (default: leave the placeholder $PLACEHOLDER_ADDRESS)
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
        -e "s#/etc/flexserve#${CONFDIR}#g" \
        -e "s#^User=flexserve\$#User=${SERVICE_USER}#" \
        -e "s#^Group=flexserve\$#Group=${SERVICE_USER}#" \
        "$SRC/deploy/$1"
}

# render_config FILE: a shipped config file, with the LAN address filled in where it applies
render_config() {
    if [ -n "$LAN_ADDRESS" ] && [ "$(basename "$1")" = zenoh-router.json5 ]; then
        sed -e "s#${PLACEHOLDER_ADDRESS//./\\.}#${LAN_ADDRESS}#g" "$1"
    else
        cat "$1"
    fi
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
    if [ "$DRY_RUN" -eq 1 ] && ! cmp -s "$staged" "$1"; then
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

# 3. configuration: the daemon's and viewer's (web_config/) and the multi-host Zenoh files (deploy/)
run install -d -m 0755 "$CONFDIR"
for file in "$SRC"/web_config/*.toml "$SRC"/web_config/*.json5 "$SRC"/deploy/zenoh-*.json5; do
    install_config "$file"
done
if [ -z "$LAN_ADDRESS" ]; then
    note "note: $CONFDIR/zenoh-router.json5 still listens on the placeholder $PLACEHOLDER_ADDRESS:" \
         "set the robot PC's LAN address there (or re-run with --lan-address)"
fi

# 4. systemd units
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
