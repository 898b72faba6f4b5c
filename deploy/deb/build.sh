#!/usr/bin/env bash
# Builds the Debian package failrag_<version>_<arch>.deb with cargo-deb from binaries already built:
#   cargo build --release --workspace --bins --locked && deploy/deb/build.sh
#   deploy/deb/build.sh --profile dev --deb-version 0.9.0-2 --output DIR     (CI: the test build, packaged as is)
# Stages the generated parts first into deploy/deb/staged/: the units with the package's paths (/usr/bin, the
# docs in /usr/share/doc), man pages and shell completions written by the binaries themselves from their clap
# definitions, and a Debian changelog of this version pointing at CHANGELOG.md.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
profile=release
deb_args=()
while [ $# -gt 0 ]; do
  case "$1" in
    --profile) profile=$2; shift 2 ;;
    --deb-version | --output) deb_args+=("$1" "$2"); shift 2 ;;
    *) echo "build.sh: unknown argument $1" >&2; exit 2 ;;
  esac
done
target=${CARGO_TARGET_DIR:-$root/target}
bin_dir=$target/$([ "$profile" = dev ] && echo debug || echo "$profile")
cargo_deb=${CARGO_DEB:-cargo-deb}
command -v "$cargo_deb" >/dev/null || { echo "build.sh: cargo-deb not found (cargo install --locked cargo-deb)" >&2; exit 1; }
for b in failrag-agent failrag-camera-bridge failrag-watch failrag-mqtt failrag-opcua; do
  [ -x "$bin_dir/$b" ] || { echo "build.sh: $bin_dir/$b not built (cargo build --profile $profile --workspace --bins)" >&2; exit 1; }
done

staged=$here/staged
rm -rf "$staged"
mkdir -p "$staged/units"
for unit in "$root"/deploy/systemd/*.service; do
  sed -e 's#/usr/local/bin/failrag-alarm#/usr/libexec/failrag/failrag-alarm#g' -e 's#/usr/local/bin/#/usr/bin/#g' -e 's#/usr/local/share/doc/failrag#/usr/share/doc/failrag#g' \
    -e 's#Installed by deploy/install.sh#Installed by the failrag package#' "$unit" > "$staged/units/$(basename "$unit")"
done
for b in failrag-agent failrag-camera-bridge failrag-watch failrag-mqtt failrag-opcua; do
  FAILRAG_WRITE_CLI_DOCS=$staged "$bin_dir/$b"
done
gzip -9n "$staged"/man/*.1
version=$(sed -n 's/^version = "\(.*\)"$/\1/p' "$root/Cargo.toml" | head -1)
{
  echo "failrag ($version-1) unstable; urgency=medium"
  echo
  echo "  * Release $version; what changed is in /usr/share/doc/failrag/CHANGELOG.md."
  echo
  echo " -- Fail-RAG developers <failrag@example.invalid>  $(date -R -d "@${SOURCE_DATE_EPOCH:-$(git -C "$root" log -1 --format=%ct 2>/dev/null || date +%s)}")"
} > "$staged/changelog"
gzip -9n < "$root/CHANGELOG.md" > "$staged/changelog.gz"   # Debian names the upstream changelog so

# cargo-deb reads target/release/<bin> from the profile's folder; the build is not repeated.
"$cargo_deb" -p failrag-agent --no-build --profile "$profile" --locked --fast ${deb_args[@]+"${deb_args[@]}"}
