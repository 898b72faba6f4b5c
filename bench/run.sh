#!/usr/bin/env bash
# Runs the benchmarks. `--smoke` (CI): the bundled tiny encoder, few runs; the figures only show the programs work.
# Without it: a generated full-size random-init ViT-B/32 tower (~350 MB, made once in ~/.cache/failrag-bench).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/failrag-target}"
cargo build --workspace --bins -q
agent="$CARGO_TARGET_DIR/debug/failrag-agent"
# The peer (onnxruntime) and the model generator (onnx, numpy) come from PyPI.
python3 -c "import onnxruntime, onnx, numpy" 2>/dev/null || python3 -m pip install -q --disable-pip-version-check onnxruntime onnx numpy
if [ "${1:-}" = "--smoke" ]; then
  python3 bench/embed_vs_onnxruntime.py --agent "$agent" --model tests/fixtures/models/clip-vit-tiny-untrained-random-init.onnx --rounds 2 --runs 2
else
  python3 bench/embed_vs_onnxruntime.py --agent "$agent" --preset vit-b-32 --rounds 5 --runs 4
fi
