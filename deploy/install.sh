#!/usr/bin/env bash
# Install ddhcd on a controller PC as the systemd service (docs/operations.md), as root:
#   deploy/install.sh [--prefix /opt/ddhcd] [--etc /etc/ddhcd] [--user ddhcd]
#                     [--units /etc/systemd/system] [--with-emulator] [--no-venv]
#                     [--no-systemd]
# - the service user and group (a system user without a home or a shell);
# - a venv under PREFIX with this checkout installed (--no-venv: leave PREFIX alone);
# - ETC (/etc/ddhcd) owned root:GROUP, mode 0750, so the service user can read its
#   settings and gains (systemd's ConfigurationDirectory= does not hand it to User=);
#   controller.toml and gains.json (the shipped set) 0640 root:GROUP if missing;
#   gain.key 0600 root:root if missing (the service gets it as a credential, never the file);
# - the units, with PREFIX in their ExecStart=; daemon-reload (--no-systemd: skip).
# Run it again to upgrade: existing settings, gains and key are kept.
set -euo pipefail
HERE="$(cd "$(dirname "$0")" && pwd)"
SRC="$(cd "$HERE/.." && pwd)"
PREFIX=/opt/ddhcd ETC=/etc/ddhcd USER_NAME=ddhcd UNITS=/etc/systemd/system
EMULATOR=0 VENV=1 SYSTEMD=1
while [ $# -gt 0 ]; do
  case "$1" in
    --prefix) PREFIX="$2"; shift 2 ;;
    --etc) ETC="$2"; shift 2 ;;
    --user) USER_NAME="$2"; shift 2 ;;
    --units) UNITS="$2"; shift 2 ;;
    --with-emulator) EMULATOR=1; shift ;;
    --no-venv) VENV=0; shift ;;
    --no-systemd) SYSTEMD=0; shift ;;
    -h|--help) sed -n '2,14p' "$0"; exit 0 ;;
    *) echo "install.sh: unknown option $1 (--help)" >&2; exit 2 ;;
  esac
done
[ "$(id -u)" = 0 ] || { echo "install.sh: run as root" >&2; exit 2; }
say() { echo "install.sh: $*"; }

if ! id -u "$USER_NAME" >/dev/null 2>&1; then
  useradd --system --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin \
    --user-group "$USER_NAME"
  say "created system user $USER_NAME"
fi
GROUP="$(id -gn "$USER_NAME")"

if [ "$VENV" = 1 ]; then
  python3 -m venv "$PREFIX/venv"
  "$PREFIX/venv/bin/pip" install -q --upgrade "$SRC"
  mkdir -p "$PREFIX/docs" && cp "$SRC"/docs/*.md "$PREFIX/docs/"
  say "installed ddhcd into $PREFIX/venv"
fi
DDHCD="$PREFIX/venv/bin/ddhcd"
[ -x "$DDHCD" ] || DDHCD="$(command -v ddhcd || true)"

install -d -m 0750 -o root -g "$GROUP" "$ETC"
if [ ! -e "$ETC/controller.toml" ]; then
  install -m 0640 -o root -g "$GROUP" /dev/null "$ETC/controller.toml"
  cat > "$ETC/controller.toml" <<'TOML'
# ddhcd controller settings (docs/operations.md, "Paths"); relative paths are relative to
# this directory
bus = "socketcan:can0"          # python-can INTERFACE:CHANNEL
gains = "gains.json"            # used while the state directory has no active set
# config = "drive.toml"         # drive parameters, if not the defaults
# reference = "sine"
TOML
  say "wrote $ETC/controller.toml (bus socketcan:can0: edit it for your rig)"
fi
if [ ! -e "$ETC/gains.json" ]; then
  install -m 0640 -o root -g "$GROUP" "$SRC/ddhcd_rt/data/gains_default.json" "$ETC/gains.json"
fi
if [ ! -e "$ETC/gain.key" ]; then
  if [ -n "$DDHCD" ]; then
    "$DDHCD" gains keygen --out "$ETC/gain.key" >/dev/null
  else
    ( umask 077 && od -An -tx1 -N32 /dev/urandom | tr -d ' \n' > "$ETC/gain.key" && echo >> "$ETC/gain.key" )
  fi
  say "made a new upload key $ETC/gain.key (root only; give tools the same file)"
fi
chown root:root "$ETC/gain.key" && chmod 0600 "$ETC/gain.key"
chown root:"$GROUP" "$ETC"/*.toml "$ETC"/*.json 2>/dev/null || true
chmod 0640 "$ETC"/*.toml "$ETC"/*.json 2>/dev/null || true

install -d "$UNITS"
units=(ddhcd-controller.service ddhcd-vcan.service)
[ "$EMULATOR" = 1 ] && units+=(ddhcd-plant-emulator.service)
for u in "${units[@]}"; do
  sed -e "s#/opt/ddhcd/venv#$PREFIX/venv#g" -e "s#/etc/ddhcd#$ETC#g" \
      -e "s#^User=ddhcd#User=$USER_NAME#" -e "s#^Group=ddhcd#Group=$GROUP#" \
      "$HERE/$u" > "$UNITS/$u"
  chmod 0644 "$UNITS/$u"
done
say "units in $UNITS: ${units[*]}"
if [ "$SYSTEMD" = 1 ] && command -v systemctl >/dev/null && [ -d /run/systemd/system ]; then
  systemctl daemon-reload
  say "systemctl enable --now ddhcd-controller   # when the bus in $ETC/controller.toml is right"
fi
