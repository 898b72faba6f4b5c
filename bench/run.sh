#!/usr/bin/env bash
# Runs the benchmarks. `--smoke` (CI): the bundled tiny encoder, few runs; the figures only show the programs work.
# Without it: a generated full-size random-init ViT-B/32 tower (~350 MB, made once in ~/.cache/failrag-bench), a
# stack of bare matmuls of its MLP shapes (where the f32 gap to onnxruntime is), and
# index search over 10^4, 10^5 and 10^6 random 512-d vectors, the cost of the three retrieval modes live, and the
# frame transport (iceoryx2 against a Unix socket) at 480p, 720p and 1080p, the compositor's resize against `image`'s,
# and a window's latency from its last frame to its first verdict at 480p to 4K and N = 5, 15, 25, CLIP preprocessing
# against Pillow, and how many cameras one PC serves per retrieval mode, rate and precision (bench/capacity.py).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/failrag-target}"
# Full runs time the release build (what deploy/install.sh installs); the smoke run reuses the test build.
profile=release
[ "${1:-}" = "--smoke" ] && profile=debug
cargo build --workspace --bins -q $([ $profile = release ] && echo --release)
agent="$CARGO_TARGET_DIR/$profile/failrag-agent"
# The search figures in BENCHMARKS.md are from the test build (the index crate is at opt-level 3 in it too).
cargo build -q -p failrag-index --example search_bench
search="$CARGO_TARGET_DIR/debug/examples/search_bench"
# Frame transport: the product's frame service against a Unix socket, in the build of the bench's profile.
cargo build -q -p failrag-ipc --example frame_transport $([ $profile = release ] && echo --release)
transport="$CARGO_TARGET_DIR/$profile/examples/frame_transport"
# The compositor's resize against `image`'s, in the same profile.
cargo build -q -p failrag-method --example compose_bench $([ $profile = release ] && echo --release)
compose="$CARGO_TARGET_DIR/$profile/examples/compose_bench"
# CLIP preprocessing against Pillow's, in the same profile.
cargo build -q -p failrag-clip --example preprocess_bench $([ $profile = release ] && echo --release)
preprocess="$CARGO_TARGET_DIR/$profile/examples/preprocess_bench"
# The peers (onnxruntime, faiss-cpu, numpy), the model generator (onnx) and the latency bench's frame writer (Pillow)
# come from PyPI.
python3 -c "import onnxruntime, onnx, numpy, faiss, threadpoolctl, PIL" 2>/dev/null ||
  python3 -m pip install -q --disable-pip-version-check onnxruntime onnx numpy faiss-cpu threadpoolctl pillow
# OPENBLAS_CORETYPE/OPENBLAS_L2_SIZE work around old OpenBLAS bugs and slow a current numpy: unset for the peers.
peer_env=(env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE)
if [ "${1:-}" = "--smoke" ]; then
  "$transport" --sizes 640x480 --frames 20 --seconds 0.3
  "$compose" --sizes 640x480 --frames 5 --runs 2
  python3 bench/latency.py --bins "$CARGO_TARGET_DIR/$profile" --model tests/fixtures/models/clip-vit-tiny-untrained-random-init.onnx \
    --sizes 640x480 --frames 5 --windows 3
  python3 bench/stride.py --bins "$CARGO_TARGET_DIR/$profile" --seconds 12
  python3 bench/embed_vs_onnxruntime.py --agent "$agent" --model tests/fixtures/models/clip-vit-tiny-untrained-random-init.onnx --rounds 2 --runs 2
  python3 bench/matmul_vs_onnxruntime.py --agent "$agent" --layers 2 --rounds 1 --runs 1
  python3 bench/batch.py --agent "$agent" --model tests/fixtures/models/clip-vit-tiny-untrained-random-init.onnx --batches 1,2 \
    --rounds 1 --runs 1
  "${peer_env[@]}" python3 bench/search_vs_faiss.py --example "$search" --sizes 2000 --queries 5
  python3 bench/retrieval_modes.py --agent "$CARGO_TARGET_DIR/$profile" --model tests/fixtures/models/clip-vit-tiny-untrained-random-init.onnx \
    --dataset tests/fixtures/dataset --replay tests/fixtures/replay/pick_place --operation pick_place --rate 2.5 --windows 3
  python3 bench/preprocess_vs_pillow.py --example "$preprocess" --sizes 1920x1080 --rounds 1 --runs 2 \
    --agent "$agent" --model tests/fixtures/models/clip-vit-tiny-untrained-random-init.onnx --images 2 --process-rounds 1
  python3 bench/capacity.py --bins "$CARGO_TARGET_DIR/$profile" --model tests/fixtures/models/clip-vit-tiny-untrained-random-init.onnx \
    --dataset tests/fixtures/dataset --replay tests/fixtures/replay/pick_place --operation pick_place --rates 2.5 \
    --modes composite,frames --precisions f32 --windows 1 --max-cameras 2 --embed-batch 2
else
  "$transport" --sizes 640x480,1280x720,1920x1080 --frames 300 --seconds 2
  "$compose" --runs 9
  FAILRAG_RESIZE_ISA=none "$compose" --runs 5           # the portable path (an aarch64 PC without NEON tuning, or any other)
  python3 bench/stride.py --bins "$CARGO_TARGET_DIR/$profile" --seconds 40
  python3 bench/embed_vs_onnxruntime.py --agent "$agent" --preset vit-b-32 --rounds 5 --runs 4
  # (the line above made the full-size random-init tower this one runs)
  python3 bench/latency.py --bins "$CARGO_TARGET_DIR/$profile" --model "$HOME/.cache/failrag-bench/clip-vit-b-32-untrained-random-init.onnx" --windows 20
  python3 bench/latency.py --bins "$CARGO_TARGET_DIR/$profile" --model "$HOME/.cache/failrag-bench/clip-vit-b-32-untrained-random-init.onnx" --windows 20 --isa avx2
  python3 bench/matmul_vs_onnxruntime.py --agent "$agent" --layers 24 --rounds 5 --runs 4
  # Frames embedded in batches (the ViT-B/32 tower made above): per image at batch 1, 2, 4, 8, both matmul kernels.
  python3 bench/batch.py --agent "$agent" --model "$HOME/.cache/failrag-bench/clip-vit-b-32-untrained-random-init.onnx" --rounds 4
  "${peer_env[@]}" python3 bench/search_vs_faiss.py --example "$search" --sizes 10000,100000,1000000
  # The retrieval modes on the synthetic mobile-manipulator transport at 2.5 Hz (N = 25) with the trained encoder.
  synth="$HOME/.cache/failrag-bench/synth-moma-transport"
  [ -d "$synth/dataset" ] || "$agent" dataset synth --operations moma_transport --instances 5 --out "$synth"
  python3 bench/retrieval_modes.py --agent "$CARGO_TARGET_DIR/$profile" --model tests/fixtures/models/efficientnet-lite0-imagenet-not-clip.onnx \
    --dataset "$synth/dataset" --replay "$synth/replay/moma_transport" --operation moma_transport --rate 2.5 --windows 4
  vitb32="$HOME/.cache/failrag-bench/clip-vit-b-32-untrained-random-init.onnx"
  # CLIP preprocessing at camera resolutions against Pillow, and a whole `model embed` against Pillow + onnxruntime.
  python3 bench/preprocess_vs_pillow.py --example "$preprocess" --agent "$agent" --model "$vitb32"
  FAILRAG_RESIZE_ISA=none python3 bench/preprocess_vs_pillow.py --example "$preprocess" --sizes 1920x1080
  # Cameras per PC: the mobile-manipulator transport (window period 10 s at every gradation) in 720p frames.
  synth720="$HOME/.cache/failrag-bench/synth-moma-720p"
  [ -d "$synth720/dataset" ] || "$agent" dataset synth --operations moma_transport --instances 1 --frame-size 1280x720 --out "$synth720"
  python3 bench/capacity.py --bins "$CARGO_TARGET_DIR/$profile" --model "$vitb32" --dataset "$synth720/dataset" \
    --replay "$synth720/replay/moma_transport" --operation moma_transport --rates 0.5,2.5
  # The gradations between, in the modes that embed frames (composite is 12+ at both ends).
  python3 bench/capacity.py --bins "$CARGO_TARGET_DIR/$profile" --model "$vitb32" --dataset "$synth720/dataset" \
    --replay "$synth720/replay/moma_transport" --operation moma_transport --rates 1.0,1.5,2.0 --modes frames,both \
    --max-cameras 12
  # Frames mode with batches, on both matmul kernels (tract's: what an aarch64 PC runs).
  for b in 1 4; do
    python3 bench/capacity.py --bins "$CARGO_TARGET_DIR/$profile" --model "$vitb32" --dataset "$synth720/dataset" \
      --replay "$synth720/replay/moma_transport" --operation moma_transport --rates 2.5 --modes frames --precisions f32 \
      --embed-batch $b
    python3 bench/capacity.py --bins "$CARGO_TARGET_DIR/$profile" --model "$vitb32" --dataset "$synth720/dataset" \
      --replay "$synth720/replay/moma_transport" --operation moma_transport --rates 2.5 --modes frames --precisions f32 \
      --embed-batch $b --tract-matmul
  done
  if grep -qw avx512f /proc/cpuinfo; then
    python3 bench/capacity.py --bins "$CARGO_TARGET_DIR/$profile" --model "$vitb32" --dataset "$synth720/dataset" \
      --replay "$synth720/replay/moma_transport" --operation moma_transport --rates 0.5,2.5 --isa avx2
  fi
fi
