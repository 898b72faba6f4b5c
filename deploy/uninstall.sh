#!/usr/bin/env bash
# Removes the Fail-RAG binaries and units. Models, indexes, configuration and logs stay unless --purge is given.
#   sudo deploy/uninstall.sh [--purge]        DESTDIR=/tmp/root deploy/uninstall.sh
#   (installed as /usr/local/libexec/failrag/uninstall.sh by deploy/install.sh)
set -euo pipefail
DESTDIR=${DESTDIR:-}
purge=no; [ "${1:-}" = "--purge" ] && purge=yes
if [ -z "$DESTDIR" ] && [ -d /run/systemd/system ]; then
  # Stop every bridge instance that runs (stop takes a glob), then disable the template by name: systemctl disable
  # does not expand globs, and disabling failrag-camera-bridge@.service removes every instance's link.
  systemctl stop failrag-opcua.service failrag-mqtt.service failrag-serve.service failrag-agent.service \
    'failrag-camera-bridge@*.service' 2>/dev/null || true
  systemctl disable failrag-opcua.service failrag-mqtt.service failrag-serve.service failrag-agent.service \
    failrag-camera-bridge@.service 2>/dev/null || true
fi
rm -f "$DESTDIR/usr/local/bin/failrag-agent" "$DESTDIR/usr/local/bin/failrag-camera-bridge" \
      "$DESTDIR/usr/local/bin/failrag-watch" "$DESTDIR/usr/local/bin/failrag-watch.prev" \
      "$DESTDIR/usr/local/bin/failrag-agent.prev" "$DESTDIR/usr/local/bin/failrag-camera-bridge.prev" \
      "$DESTDIR/usr/local/bin/failrag-mqtt" "$DESTDIR/usr/local/bin/failrag-mqtt.prev" "$DESTDIR/usr/local/bin/failrag-alarm" \
      "$DESTDIR/usr/local/bin/failrag-opcua" "$DESTDIR/usr/local/bin/failrag-opcua.prev" \
      "$DESTDIR/etc/systemd/system/failrag-agent.service" "$DESTDIR/etc/systemd/system/failrag-camera-bridge@.service" \
      "$DESTDIR/etc/systemd/system/failrag-serve.service" "$DESTDIR/etc/systemd/system/failrag-mqtt.service" \
      "$DESTDIR/etc/systemd/system/failrag-alarm@.service" "$DESTDIR/etc/systemd/system/failrag-opcua.service"
rm -rf "$DESTDIR/usr/local/share/doc/failrag" "$DESTDIR/usr/local/libexec/failrag"
if [ "$purge" = yes ]; then
  rm -rf "$DESTDIR/etc/failrag" "$DESTDIR/var/lib/failrag"
  [ -z "$DESTDIR" ] && { userdel failrag 2>/dev/null || true; }
fi
[ -z "$DESTDIR" ] && [ -d /run/systemd/system ] && systemctl daemon-reload
echo "uninstalled from ${DESTDIR:-/}$( [ $purge = yes ] && echo ', data purged' || echo '; /etc/failrag and /var/lib/failrag kept')" >&2
