#!/usr/bin/env bash
# The demo: the bridge replays the bundled labelled sequences (looping), the agent embeds them with the bundled
# UNTRAINED encoder, and verdicts are printed as they arrive (one JSON line each): revision 1 (retrieval-only) and
# revision 2 from the VLM stage, played here by failrag-ollama-emulator (no model: it answers the ground truth of
# the reference nearest in pixels; see tests/src/bin/failrag-ollama-emulator.rs). Ctrl-C stops all.
#
#   ./deploy/demo.sh                    # builds if needed, then runs until Ctrl-C
#   DEMO_SECONDS=20 ./deploy/demo.sh
#   DEMO_VLM=off ./deploy/demo.sh       # retrieval-only
#   DEMO_FAULT=busy ./deploy/demo.sh    # a VLM host that answers 503: retrieval-only verdicts carry the reason
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/failrag-target}"
cargo build --workspace --bins -q
bin="$CARGO_TARGET_DIR/debug"
work=$(mktemp -d)
prefix="frdemo_"
camera=demo
pids=()
cleanup() {
  for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
  wait 2>/dev/null || true
  rm -rf "$work"
}
trap cleanup EXIT INT TERM

model=tests/fixtures/models/clip-vit-tiny-untrained-random-init.onnx
echo "== building the index from tests/fixtures/dataset (encoder: $model, UNTRAINED random weights)" >&2
"$bin/failrag-agent" index build --dataset tests/fixtures/dataset --model "$model" --out "$work/demo.fidx"
cat > "$work/agent.toml" <<TOML
model = "$root/$model"
index = "$work/demo.fidx"
ipc_prefix = "$prefix"
[[camera]]
name = "$camera"
operation = "pick_place"
rate_hz = 2.5
# The untrained encoder puts every window within ~1e-3 of every other (see tests/src/lib.rs).
unknown_margin = 0.00005
TOML
if [ "${DEMO_VLM:-on}" != off ]; then
  "$bin/failrag-ollama-emulator" --listen 127.0.0.1:0 --fault "${DEMO_FAULT:-none}" 2> "$work/emulator.log" & pids+=($!)
  for _ in $(seq 50); do grep -q "listening on" "$work/emulator.log" && break; sleep 0.1; done
  addr=$(awk '/listening on/ {print $3; exit}' "$work/emulator.log")
  printf '[vlm]\nurl = "http://%s"\nmodel = "qwen2.5vl:7b"\ndeadline_s = 10\n' "$addr" >> "$work/agent.toml"
  echo "== VLM stage: failrag-ollama-emulator on $addr (fault: ${DEMO_FAULT:-none})" >&2
fi
echo "== starting agent, watcher and bridge; verdicts follow (one JSON line per window)" >&2
FAILRAG_LOG=warn "$bin/failrag-agent" run --config "$work/agent.toml" & pids+=($!)
"$bin/failrag-agent" watch --camera "$camera" --ipc-prefix "$prefix" ${DEMO_SECONDS:+--timeout "$DEMO_SECONDS"} & watch=$!
pids+=($watch)
sleep 0.5
FAILRAG_LOG=warn "$bin/failrag-camera-bridge" --camera "$camera" --source dir:tests/fixtures/replay/pick_place \
  --fps 2.5 --loop --wait-for-subscriber 10 --ipc-prefix "$prefix" & pids+=($!)
wait "$watch" || true
