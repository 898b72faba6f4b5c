#!/usr/bin/env bash
# The demo, on sequences the index has never seen: `dataset synth` renders the paper's mobile-manipulator transport
# operation (normal, stack shifted, stack fallen); every generated instance becomes a reference in the index, embedded
# with the bundled TRAINED encoder (EfficientNet-Lite0 on ImageNet — NOT CLIP, see tests/fixtures/models/NOTICE);
# the bridge then replays fresh recordings (other lighting, pose, colours, noise; one window per scenario, looping)
# and verdicts are printed as they arrive, one JSON line each: revision 1 (retrieval-only) and revision 2 from the
# VLM stage, played by failrag-ollama-emulator (no model: it answers the ground truth of the reference nearest in
# pixels; see tests/src/bin/failrag-ollama-emulator.rs). At the end the demo says how many windows named the
# scenario that was replayed. Ctrl-C stops all.
#
#   ./deploy/demo.sh                    # builds if needed; runs DEMO_SECONDS (default 75) or until Ctrl-C
#   DEMO_SECONDS=40 ./deploy/demo.sh
#   DEMO_MODEL=path/to/clip-vit-b-32.onnx ./deploy/demo.sh   # another encoder (a real CLIP export, say)
#   DEMO_OPERATION=assembly ./deploy/demo.sh                  # another of the paper's operations (slower rates)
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
operation="${DEMO_OPERATION:-moma_transport}"
pids=()
cleanup() {
  for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
  wait 2>/dev/null || true
  rm -rf "$work"
  # iceoryx2's per-prefix node counter outlives the processes by design; the demo's prefix is its own.
  rm -f /dev/shm/"$prefix"*global_mgmt
}
trap cleanup EXIT INT TERM

model="${DEMO_MODEL:-tests/fixtures/models/efficientnet-lite0-imagenet-not-clip.onnx}"
case "$model" in /*) ;; *) model="$root/$model" ;; esac
echo "== rendering the synthetic $operation dataset and its replay recordings" >&2
"$bin/failrag-agent" dataset synth --operations "$operation" --instances 5 --out "$work/synth"
echo "== building the index from its 5 instances per scenario and rate (encoder: $(basename "$model"))" >&2
"$bin/failrag-agent" index build --dataset "$work/synth/dataset" --model "$model" --out "$work/demo.fidx"
replay="$work/synth/replay/$operation"
rate=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["rate_hz"])' "$replay/windows.json")
cat > "$work/agent.toml" <<TOML
model = "$model"
index = "$work/demo.fidx"
ipc_prefix = "$prefix"
[[camera]]
name = "$camera"
operation = "$operation"
rate_hz = $rate
TOML
if [ "${DEMO_VLM:-on}" != off ]; then
  "$bin/failrag-ollama-emulator" --listen 127.0.0.1:0 --fault "${DEMO_FAULT:-none}" 2> "$work/emulator.log" & pids+=($!)
  for _ in $(seq 50); do grep -q "listening on" "$work/emulator.log" && break; sleep 0.1; done
  addr=$(awk '/listening on/ {print $3; exit}' "$work/emulator.log")
  printf '[vlm]\nurl = "http://%s"\nmodel = "qwen2.5vl:7b"\ndeadline_s = 10\n' "$addr" >> "$work/agent.toml"
  echo "== VLM stage: failrag-ollama-emulator on $addr (fault: ${DEMO_FAULT:-none})" >&2
fi
echo "== starting agent, watcher and bridge at $rate Hz; verdicts follow (one JSON line per window)" >&2
FAILRAG_LOG=warn "$bin/failrag-agent" run --config "$work/agent.toml" & pids+=($!)
"$bin/failrag-agent" watch --camera "$camera" --ipc-prefix "$prefix" --timeout "${DEMO_SECONDS:-75}" \
  | tee "$work/verdicts.jsonl" & watch=$!
pids+=($watch)
sleep 0.5
FAILRAG_LOG=warn "$bin/failrag-camera-bridge" --camera "$camera" --source "dir:$replay" \
  --fps "$rate" --loop --wait-for-subscriber 10 --ipc-prefix "$prefix" & pids+=($!)
wait "$watch" || true
# Window k of the loop replays windows[(k - 1) mod count]; score each window's retrieval-only verdict (revision 1).
python3 - "$replay/windows.json" "$work/verdicts.jsonl" <<'PY'
import json, sys
windows = json.load(open(sys.argv[1]))["windows"]
right = total = 0
for line in open(sys.argv[2]):
    v = json.loads(line)
    if v.get("revision") != 1:
        continue
    replayed = windows[(v["window_id"] - 1) % len(windows)]
    named = (v.get("retrieval") or {}).get("winner") or (v["references"][0]["scenario"] if v["references"] else "")
    total += 1
    right += named == replayed
    print(f"window {v['window_id']}: replayed {replayed}, retrieval named {named}", file=sys.stderr)
print(f"== {right} of {total} windows named the scenario that was replayed", file=sys.stderr)
sys.exit(0 if total else 1)  # no verdict at all: the demo did not work
PY
