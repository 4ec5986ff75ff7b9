#!/usr/bin/env bash
# Install or update kinestream as a systemd service on a box (Debian/Ubuntu, Python >= 3.11).
#
#   sudo deploy/install.sh [--source DIR] [--python PYTHON] [--start] [--dry-run]
#
#   --source DIR     kinestream source tree to install (default: the tree this script is in)
#   --python PYTHON  interpreter for the virtual environment (default: python3)
#   --start          (re)start the service at the end (default: only enable it)
#   --dry-run        print the commands instead of running them (no root needed)
#
# What it does: creates the system user "kinestream" (groups kinestream, dialout), a virtual
# environment in /opt/kinestream/venv with kinestream installed into it, /etc/kinestream/config.toml
# (from deploy/example.toml, only if absent: an existing configuration is never overwritten), the
# udev rules, the systemd unit; then validates the configuration and enables the service.
# Running it again updates the installed package and unit and keeps the configuration and data.
set -euo pipefail

PREFIX=/opt/kinestream
ETC=/etc/kinestream
SVC_USER=kinestream
SRC="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PYTHON=python3
START=0
DRY=0

while [[ $# -gt 0 ]]; do
  case "$1" in
    --source) SRC="$(cd "$2" && pwd)"; shift 2 ;;
    --python) PYTHON="$2"; shift 2 ;;
    --start) START=1; shift ;;
    --dry-run) DRY=1; shift ;;
    -h|--help) sed -n '2,16p' "$0"; exit 0 ;;
    *) echo "install.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
done

run() {
  if [[ $DRY -eq 1 ]]; then printf '+ %s\n' "$*"; else "$@"; fi
}
die() { echo "install.sh: error: $*" >&2; exit 1; }

[[ -f "$SRC/pyproject.toml" && -f "$SRC/deploy/kinestream.service" ]] \
  || die "$SRC is not a kinestream source tree (no pyproject.toml / deploy/); use --source DIR"
if [[ $DRY -eq 0 && $EUID -ne 0 ]]; then die "run as root (sudo $0 ...), or try --dry-run"; fi
"$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' \
  || die "$PYTHON is older than Python 3.11; install python3.11 (or newer) and pass --python"
if [[ $DRY -eq 0 ]]; then
  command -v systemctl >/dev/null || die "systemctl not found: this script installs a systemd service"
fi

echo "== user $SVC_USER"
if ! getent passwd "$SVC_USER" >/dev/null; then
  run useradd --system --user-group --home-dir /var/lib/kinestream --no-create-home \
      --shell /usr/sbin/nologin --comment "kinestream service" "$SVC_USER"
fi
run usermod -a -G dialout "$SVC_USER"

echo "== package into $PREFIX/venv"
run install -d -m 0755 "$PREFIX" "$PREFIX/share"
if [[ ! -x "$PREFIX/venv/bin/python" ]]; then
  run "$PYTHON" -m venv "$PREFIX/venv"
fi
run "$PREFIX/venv/bin/pip" install --quiet --upgrade pip
run "$PREFIX/venv/bin/pip" install --quiet --upgrade "$SRC"
run install -m 0644 "$SRC/deploy/OPERATIONS.md" "$SRC/deploy/example.toml" "$SRC/deploy/zenoh-router.json5" \
    "$PREFIX/share/"

echo "== configuration in $ETC"
run install -d -m 0755 "$ETC"
if [[ ! -e "$ETC/config.toml" ]]; then
  run install -m 0644 "$SRC/deploy/example.toml" "$ETC/config.toml"
  echo "   new $ETC/config.toml from the example: edit box_id, the ports and the [output] paths"
else
  echo "   keeping the existing $ETC/config.toml"
fi
[[ -e "$ETC/zenoh-router.json5" ]] || run install -m 0644 "$SRC/deploy/zenoh-router.json5" "$ETC/"
run "$PREFIX/venv/bin/python" -c \
  "import sys; from kinestream.config import load_config; from kinestream.zenoh_io import ZenohSettings; \
load_config(sys.argv[1], ZenohSettings.from_table)" "$ETC/config.toml" \
  || die "$ETC/config.toml is not valid (message above); fix it and run this script again"

echo "== udev rules"
run install -m 0644 "$SRC/deploy/99-kinestream.rules" /etc/udev/rules.d/99-kinestream.rules
run udevadm control --reload-rules
run udevadm trigger --subsystem-match=tty

echo "== systemd unit"
run install -m 0644 "$SRC/deploy/kinestream.service" /etc/systemd/system/kinestream.service
run systemctl daemon-reload
run systemctl enable kinestream.service
if [[ $START -eq 1 ]]; then
  run systemctl restart kinestream.service
  echo "   started: check with  systemctl status kinestream  and  journalctl -u kinestream -f"
else
  echo "   enabled (starts at boot); start now with  systemctl start kinestream"
fi
echo "== done. Operations guide: $PREFIX/share/OPERATIONS.md"
