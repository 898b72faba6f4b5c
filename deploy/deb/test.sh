#!/usr/bin/env bash
# The Debian package's life on this machine, as CI runs it (root; no systemd as PID 1 here): two builds of the
# package (revisions -1 and -2), lintian on the first, then install, upgrade with an operator's edit to a conffile,
# remove and purge, asserting files, the account, the folders and the units after each step. Leaves the machine as
# it found it, but for the failrag account, which Debian keeps on purge.
#   deploy/deb/test.sh [--profile dev|release]
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
profile=${2:-dev}
[ "$(id -u)" -eq 0 ] || { echo "deb/test.sh: run as root (it installs the package into this machine)" >&2; exit 1; }
out=$(mktemp -d)
trap 'rm -rf "$out"; dpkg --purge failrag >/dev/null 2>&1 || true' EXIT
version=$(sed -n 's/^version = "\(.*\)"$/\1/p' "$here/../../Cargo.toml" | head -1)
fail() { echo "deb/test.sh: FAILED: $*" >&2; exit 1; }
step() { echo "deb/test.sh: $*" >&2; }

dpkg -s failrag >/dev/null 2>&1 && fail "a failrag package is installed already; remove it first"
# The package keeps an existing state folder's owner and mode (an operator's), so one left by something else would
# make the ownership checks below meaningless.
for d in /var/lib/failrag /etc/failrag; do
  [ ! -e "$d" ] || fail "$d exists before the package is installed (left by another install); remove it first"
done
bash "$here/build.sh" --profile "$profile" --deb-version "$version-1" --output "$out/1" 2>&1 | grep -v 'dev profile\|To enable debug' >&2
bash "$here/build.sh" --profile "$profile" --deb-version "$version-2" --output "$out/2" 2>&1 | grep -v 'dev profile\|To enable debug' >&2
first=$out/1/failrag_${version}-1_$(dpkg --print-architecture).deb
second=$out/2/failrag_${version}-2_$(dpkg --print-architecture).deb
[ -f "$first" ] && [ -f "$second" ] || fail "the packages are not named failrag_<version>_<arch>.deb: $(ls "$out"/*)"

step "lintian $(basename "$first")"
lintian --fail-on error,warning --tag-display-limit 0 "$first" 2>&1 | grep -v 'root privileges' >&2 ||
  [ "${PIPESTATUS[0]}" -eq 0 ] || fail "lintian found errors or warnings"

installed() {
  for f in /usr/bin/failrag-agent /usr/bin/failrag-camera-bridge /usr/bin/failrag-watch /usr/bin/failrag-mqtt \
    /usr/bin/failrag-opcua /usr/libexec/failrag/failrag-alarm /usr/libexec/failrag/failrag-state-dirs \
    /usr/libexec/failrag/failrag-restart-checked /lib/systemd/system/failrag-agent.service \
    /lib/systemd/system/failrag-camera-bridge@.service /lib/systemd/system/failrag-serve.service \
    /lib/systemd/system/failrag-mqtt.service /lib/systemd/system/failrag-opcua.service \
    /lib/systemd/system/failrag-alarm@.service /etc/failrag/agent.toml /etc/failrag/iceoryx2.toml \
    /etc/failrag/mqtt.toml /etc/failrag/opcua.toml /usr/share/doc/failrag/operator-manual.md \
    /usr/share/doc/failrag/verdict-contract.md /usr/share/doc/failrag/changelog.gz /usr/share/doc/failrag/copyright \
    /usr/share/man/man1/failrag-agent.1.gz /usr/share/man/man1/failrag-agent-run.1.gz \
    /usr/share/man/man1/failrag-camera-bridge.1.gz /usr/share/bash-completion/completions/failrag-agent \
    /usr/share/zsh/vendor-completions/_failrag-agent /usr/share/fish/vendor_completions.d/failrag-agent.fish; do
    [ -e "$f" ] || fail "$1: $f is missing"
  done
  grep -q '^ExecStart=/usr/bin/failrag-agent run --config /etc/failrag/agent.toml$' /lib/systemd/system/failrag-agent.service ||
    fail "$1: the agent's unit does not run /usr/bin/failrag-agent"
  grep -q '^ExecStart=/usr/libexec/failrag/failrag-alarm %i$' /lib/systemd/system/failrag-alarm@.service ||
    fail "$1: the alarm unit does not run the packaged script"
  getent passwd failrag >/dev/null || fail "$1: no failrag account"
  [ "$(getent passwd failrag | cut -d: -f7)" = /usr/sbin/nologin ] || fail "$1: the failrag account has a shell"
  for d in /var/lib/failrag /var/lib/failrag/models /var/lib/failrag/index /var/lib/failrag/capture; do
    [ "$(stat -c '%U:%G %a' "$d")" = "failrag:failrag 750" ] || fail "$1: $d is $(stat -c '%U:%G %a' "$d")"
  done
  [ "$(stat -c '%G %a' /etc/failrag/agent.toml)" = "failrag 640" ] || fail "$1: agent.toml is $(stat -c '%G %a' /etc/failrag/agent.toml)"
  # Nothing is enabled by the package: the operator enables the units once the model, index and cameras are set.
  for u in failrag-agent.service failrag-serve.service failrag-mqtt.service failrag-opcua.service; do
    state=$(systemctl is-enabled "$u" 2>/dev/null || true)
    [ "$state" = disabled ] || fail "$1: $u is '$state', not disabled"
  done
  failrag-agent --version | grep -q "^failrag-agent $version" || fail "$1: failrag-agent --version: $(failrag-agent --version)"
  dpkg-query -W -f '${Conffiles}\n' failrag | grep -q ' /etc/failrag/agent.toml ' || fail "$1: agent.toml is not a conffile"
}

step "install $(basename "$first")"
dpkg -i "$first" >&2
installed install
[ "$(dpkg-query -W -f '${Version}' failrag)" = "$version-1" ] || fail "install: version $(dpkg-query -W -f '${Version}' failrag)"
# The binaries run and find each other's formats: config check of the shipped example names what is missing.
if failrag-agent config check /etc/failrag/agent.toml >/dev/null 2>&1; then
  fail "config check accepted the example config, whose model is not installed"
fi

step "upgrade to $(basename "$second"), with the operator's edit to agent.toml"
echo "# edited by the operator" >> /etc/failrag/agent.toml
touch /var/lib/failrag/index/cell.fidx
dpkg -i --force-confold "$second" >&2
installed upgrade
[ "$(dpkg-query -W -f '${Version}' failrag)" = "$version-2" ] || fail "upgrade: version $(dpkg-query -W -f '${Version}' failrag)"
tail -1 /etc/failrag/agent.toml | grep -q "edited by the operator" || fail "upgrade: the operator's agent.toml was replaced"
[ -f /var/lib/failrag/index/cell.fidx ] || fail "upgrade: the index folder lost its content"

step "remove"
dpkg -r failrag >&2
[ ! -e /usr/bin/failrag-agent ] || fail "remove: /usr/bin/failrag-agent is still there"
[ ! -e /lib/systemd/system/failrag-agent.service ] || fail "remove: the agent's unit is still there"
[ -f /etc/failrag/agent.toml ] || fail "remove: the config went (only purge removes it)"
[ -f /var/lib/failrag/index/cell.fidx ] || fail "remove: the state went (only purge removes it)"
[ "$(dpkg-query -W -f '${db:Status-Abbrev}' failrag 2>/dev/null)" = "rc " ] || fail "remove: status $(dpkg-query -W -f '${db:Status-Abbrev}' failrag)"

step "purge"
dpkg --purge failrag >&2
[ ! -e /etc/failrag ] || fail "purge: /etc/failrag is still there"
[ ! -e /var/lib/failrag ] || fail "purge: /var/lib/failrag is still there"
dpkg -s failrag >/dev/null 2>&1 && fail "purge: dpkg still knows the package"
getent passwd failrag >/dev/null || fail "purge: the failrag account went (Debian keeps system accounts)"
step "ok: built twice, lintian clean, installed, upgraded (conffile kept), removed and purged"
