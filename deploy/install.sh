#!/usr/bin/env bash
# Install p3dx-rt as a systemd service on the robot PC (run as root from a checkout).
#   sudo deploy/install.sh [--prefix /opt/p3dx-rt] [--no-start] [--dry-run]
# Creates the system user p3dx-rt (group dialout for the serial port), a venv with the package,
# /etc/p3dx-rt/config.toml (kept if it exists), the udev rule and the unit; then enables the unit.
set -euo pipefail

PREFIX=/opt/p3dx-rt
START=1
DRY=0
while [[ $# -gt 0 ]]; do
  case "$1" in
    --prefix) PREFIX="$2"; shift 2 ;;
    --no-start) START=0; shift ;;
    --dry-run) DRY=1; shift ;;
    -h|--help) sed -n '2,5p' "$0"; exit 0 ;;
    *) echo "install.sh: unknown option $1" >&2; exit 2 ;;
  esac
done

SRC="$(cd "$(dirname "$0")/.." && pwd)"
run() { if [[ $DRY -eq 1 ]]; then echo "+ $*"; else "$@"; fi; }

if [[ $DRY -eq 0 && $EUID -ne 0 ]]; then
  echo "install.sh: run as root (or use --dry-run to see the steps)" >&2
  exit 1
fi

# 1. dedicated unprivileged user, member of dialout (serial port access)
if ! id p3dx-rt >/dev/null 2>&1; then
  run useradd --system --home-dir /var/lib/p3dx-rt --no-create-home --shell /usr/sbin/nologin \
      --groups dialout p3dx-rt
else
  run usermod -a -G dialout p3dx-rt
fi

# 2. the package in its own venv
run install -d -m 0755 "$PREFIX"
run python3 -m venv "$PREFIX/venv"
run "$PREFIX/venv/bin/pip" install --quiet --upgrade pip
run "$PREFIX/venv/bin/pip" install --quiet "$SRC"
run install -d -m 0755 "$PREFIX/docs"
run install -m 0644 "$SRC/docs/service.md" "$PREFIX/docs/service.md"

# 3. configuration (never overwrite an operator's file); validate it before enabling anything
run install -d -m 0755 /etc/p3dx-rt
if [[ ! -e /etc/p3dx-rt/config.toml ]]; then
  run install -m 0644 "$SRC/deploy/config.example.toml" /etc/p3dx-rt/config.toml
fi
run "$PREFIX/venv/bin/p3dx-rt" config check /etc/p3dx-rt/config.toml

# 4. stable serial name /dev/p3dx
run install -m 0644 "$SRC/deploy/99-p3dx-rt.rules" /etc/udev/rules.d/99-p3dx-rt.rules
run udevadm control --reload-rules
run udevadm trigger --subsystem-match=tty

# 5. the unit (ExecStart follows --prefix)
UNIT=/etc/systemd/system/p3dx-rt.service
if [[ $DRY -eq 1 ]]; then
  echo "+ sed 's|/opt/p3dx-rt|$PREFIX|g' $SRC/deploy/p3dx-rt.service > $UNIT"
else
  sed "s|/opt/p3dx-rt|$PREFIX|g" "$SRC/deploy/p3dx-rt.service" > "$UNIT"
  chmod 0644 "$UNIT"
fi
if command -v systemd-analyze >/dev/null 2>&1; then
  run systemd-analyze verify "$UNIT"
fi
run systemctl daemon-reload
if [[ $START -eq 1 ]]; then
  run systemctl enable --now p3dx-rt.service
  echo "p3dx-rt installed and started: journalctl -u p3dx-rt -f"
else
  run systemctl enable p3dx-rt.service
  echo "p3dx-rt installed (not started): systemctl start p3dx-rt"
fi
