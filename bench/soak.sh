#!/usr/bin/env bash
# Soak with fault injection (bench/soak.py): `bash bench/soak.sh --minutes 60 [--out DIR]`. CI runs `--minutes 3`.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/failrag-target}"
cargo build --workspace --bins -q
exec python3 bench/soak.py --bins "$CARGO_TARGET_DIR/debug" "$@"
