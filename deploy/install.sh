#!/usr/bin/env bash
# Installs the Fail-RAG agent and camera bridge on an industrial PC (Debian/Ubuntu with systemd). Idempotent: running
# it again upgrades the binaries and units and keeps every config, model and index.
#
#   sudo deploy/install.sh                         # binaries from $CARGO_TARGET_DIR/release or target/release
#   sudo BIN_DIR=/path/to/binaries deploy/install.sh
#   DESTDIR=/tmp/root deploy/install.sh            # into a staging root (packaging, CI); no user, no systemctl
#   sudo deploy/install.sh --rollback              # put back the binaries the last upgrade replaced
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/.." && pwd)
DESTDIR=${DESTDIR:-}
BIN_DIR=${BIN_DIR:-${CARGO_TARGET_DIR:-$root/target}/release}
USER_NAME=${FAILRAG_USER:-failrag}

if [ "${1:-}" = "--rollback" ]; then
  rolled=0
  for b in failrag-agent failrag-camera-bridge failrag-watch failrag-mqtt failrag-opcua; do
    if [ -e "$DESTDIR/usr/local/bin/$b.prev" ]; then
      mv "$DESTDIR/usr/local/bin/$b.prev" "$DESTDIR/usr/local/bin/$b"
      rolled=$((rolled + 1))
    fi
  done
  [ "$rolled" -gt 0 ] || { echo "install.sh: no previous binaries (*.prev) to roll back to" >&2; exit 1; }
  echo "rolled back the binaries; restart the units: systemctl restart failrag-agent 'failrag-camera-bridge@*'" >&2
  exit 0
fi

for b in failrag-agent failrag-camera-bridge failrag-watch failrag-mqtt failrag-opcua; do
  [ -x "$BIN_DIR/$b" ] || { echo "install.sh: $BIN_DIR/$b not found; build with 'cargo build --release' or set BIN_DIR" >&2; exit 1; }
done

if [ -z "$DESTDIR" ]; then
  [ "$(id -u)" -eq 0 ] || { echo "install.sh: run as root (or set DESTDIR for a staging install)" >&2; exit 1; }
  # One system user and group for both units: iceoryx2's shared memory is owner-only.
  getent group "$USER_NAME" >/dev/null || groupadd --system "$USER_NAME"
  getent passwd "$USER_NAME" >/dev/null ||
    useradd --system --gid "$USER_NAME" --home-dir /var/lib/failrag --no-create-home --shell /usr/sbin/nologin "$USER_NAME"
  owner=$USER_NAME
else
  owner=""
fi

install -d -m 0755 "$DESTDIR/usr/local/bin" "$DESTDIR/etc/systemd/system" "$DESTDIR/usr/local/share/doc/failrag"
# Keep the binaries being replaced as *.prev, for a rollback: deploy/install.sh --rollback puts them back.
for b in failrag-agent failrag-camera-bridge failrag-watch failrag-mqtt failrag-opcua; do
  if [ -e "$DESTDIR/usr/local/bin/$b" ] && ! cmp -s "$BIN_DIR/$b" "$DESTDIR/usr/local/bin/$b"; then
    cp -p "$DESTDIR/usr/local/bin/$b" "$DESTDIR/usr/local/bin/$b.prev"
  fi
done
install -m 0755 "$BIN_DIR/failrag-agent" "$BIN_DIR/failrag-camera-bridge" "$BIN_DIR/failrag-watch" "$BIN_DIR/failrag-mqtt" \
  "$BIN_DIR/failrag-opcua" "$here/failrag-alarm" "$DESTDIR/usr/local/bin/"
install -m 0644 "$here/systemd/failrag-agent.service" "$here/systemd/failrag-camera-bridge@.service" \
  "$here/systemd/failrag-serve.service" "$here/systemd/failrag-mqtt.service" "$here/systemd/failrag-alarm@.service" \
  "$here/systemd/failrag-opcua.service" \
  "$DESTDIR/etc/systemd/system/"
install -m 0644 "$root/README.md" "$root/ARCHITECTURE.md" "$root/CHANGELOG.md" "$root/docs/operator-manual.md" \
  "$root/docs/verdict-contract.md" "$root/docs/verdict.schema.json" "$DESTDIR/usr/local/share/doc/failrag/"
# The helpers an upgrade and an uninstall need, beside the binaries' tree.
install -d -m 0755 "$DESTDIR/usr/local/libexec/failrag"
install -m 0755 "$here/failrag-state-dirs" "$here/failrag-restart-checked" "$DESTDIR/usr/local/libexec/failrag/"
install -m 0755 "$here/uninstall.sh" "$DESTDIR/usr/local/libexec/failrag/uninstall.sh"
install -d -m 0755 "$DESTDIR/etc/failrag"
# Configuration is the operator's: installed once, never overwritten (the shipped version goes beside it).
for f in agent.toml iceoryx2.toml mqtt.toml opcua.toml; do
  case "$f" in
    agent.toml) src="$here/agent.example.toml" ;;
    iceoryx2.toml) src="$here/iceoryx2/iceoryx2.toml" ;;
    mqtt.toml) src="$here/mqtt.example.toml" ;;
    opcua.toml) src="$here/opcua.example.toml" ;;
  esac
  if [ -e "$DESTDIR/etc/failrag/$f" ]; then
    install -m 0644 "$src" "$DESTDIR/etc/failrag/$f.dist"
  else
    install -m 0644 "$src" "$DESTDIR/etc/failrag/$f"
  fi
done
# The state folders, made where missing and never through a link (the script says why).
"$here/failrag-state-dirs" "$DESTDIR" "$owner"

if [ -z "$DESTDIR" ] && ! { command -v ffmpeg && command -v ffprobe; } >/dev/null 2>&1; then
  echo "install.sh: ffmpeg/ffprobe not found: bridges on rtsp://, http(s)://, v4l2: and file: sources need them" >&2
  echo "  (apt install --no-install-recommends ffmpeg); dir: and synthetic: sources work without" >&2
fi

if [ -z "$DESTDIR" ] && [ -d /run/systemd/system ]; then
  systemctl daemon-reload
  # What runs is restarted only once the new binaries accept the configs; when they do not, the previous binaries
  # come back (the units keep running the old version) and the install fails with the reason.
  if ! "$here/failrag-restart-checked" /usr/local/bin /etc/failrag; then
    "$0" --rollback
    echo "install.sh: the new binaries refuse the config (above); rolled back, nothing restarted" >&2
    exit 1
  fi
  echo "installed; next: put the model and index in /var/lib/failrag, edit /etc/failrag/agent.toml, then" >&2
  echo "  systemctl enable --now failrag-agent failrag-camera-bridge@<camera>" >&2
else
  echo "installed into ${DESTDIR:-/} (systemd not reloaded)" >&2
fi
