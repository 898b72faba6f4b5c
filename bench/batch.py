#!/usr/bin/env python3
"""Frames embedded in batches: the time per image of one forward pass over B images against B passes of one, for
the agent and for onnxruntime at the same batch, same model, same run: on the agent's own f32 kernels (`f32`) and on
tract's (`f32-tract`, `--tract-matmul`). int8 files (`model quantize`) are not batched: their activations have one
scale per pass, so in a batch the images would move each other's embeddings; the agent runs them one per pass.

The agent's plan is built for a batch of B (`failrag-agent model bench --batch B`); onnxruntime takes the model's
symbolic batch. Rounds alternate the engines and the batch sizes so machine noise hits all alike; medians. Prints one
JSON line per (family, batch): `{"bench", "batch", "ours", "peer", "peer_value", "unit", "ratio", "gain"}` where
`ours` is the agent's ms per image, `gain` the agent's ms per image at batch 1 over that at B (above 1: the batch
is faster per image) and `ratio` agent / onnxruntime per image at that batch.

    python3 bench/batch.py --agent target/release/failrag-agent --model M.onnx [--batches 1,2,4,8] [--isa avx2]

The models are untrained (random weights): speed figures, never quality figures.
"""
import argparse
import json
import os
import statistics
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from embed_vs_onnxruntime import AGENT_ENV, ISA_ENV, agent_runs, ort_runs, ort_session  # noqa: E402
from machine import cpu_name  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agent", required=True, help="path to the failrag-agent binary")
    ap.add_argument("--model", required=True, help="ONNX image encoder (f32) with a symbolic batch")
    ap.add_argument("--batches", default="1,2,4,8", help="comma-separated batch sizes (1 is always measured)")
    ap.add_argument("--families", default="f32,f32-tract", help="comma-separated: f32, f32-tract")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--runs", type=int, default=3, help="passes per engine, batch and round")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--isa", choices=sorted(ISA_ENV), default="best", help="the agent's kernels (as in "
                    "embed_vs_onnxruntime.py): avx2 forces the AVX2 path on a CPU with AVX-512")
    ap.add_argument("--json-out", help="also write every run here")
    a = ap.parse_args()
    AGENT_ENV.update(ISA_ENV[a.isa])
    batches = sorted({1, *(int(b) for b in a.batches.split(","))})
    families = a.families.split(",")

    import onnxruntime as ort
    side = ort_session(a.model, 1).get_inputs()[0].shape[2]
    side = side if isinstance(side, int) else 224
    work = tempfile.mkdtemp(prefix="failrag-batch-")
    x1 = np.random.default_rng(7).standard_normal((1, 3, side, side)).astype(np.float32)
    tensor_path = os.path.join(work, "input.f32le")
    with open(tensor_path, "wb") as f:
        f.write(x1.astype("<f4").tobytes())
    extra = {"f32": [], "f32-tract": ["--tract-matmul"]}
    sessions = {}
    times = {(fam, eng, b): [] for fam in families for eng in ("agent", "ort") for b in batches}
    for r in range(a.rounds):
        order = batches if r % 2 == 0 else batches[::-1]
        for fam in families:
            if "ort" not in sessions:
                sessions["ort"] = ort_session(a.model, a.threads)
            for b in order:
                out = agent_runs(a.agent, a.model, tensor_path, a.runs, a.threads, ["--batch", str(b), *extra[fam]])
                times[(fam, "agent", b)] += [t / b for t in out["runs_ms"]]
                xb = np.repeat(x1, b, axis=0)
                times[(fam, "ort", b)] += [t / b for t in ort_runs(sessions["ort"], xb, a.runs)]
    for f in os.listdir(work):
        os.unlink(os.path.join(work, f))
    os.rmdir(work)

    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"model: {os.path.basename(a.model)} (input {side}px) - UNTRAINED weights")
    print(f"machine: {cpu_name()}, {os.cpu_count()} cores; onnxruntime {ort.__version__}; agent kernels: {a.isa}; "
          f"{a.threads} threads; {a.rounds} rounds x {a.runs} passes per engine and batch; ms per image (median)")
    print(f"  {'kernels':9} {'batch':>5} {'agent':>8} {'gain':>6} {'onnxrt':>8} {'gain':>6} {'ratio':>6}")
    for fam in families:
        for b in batches:
            ours, peer = med[(fam, "agent", b)], med[(fam, "ort", b)]
            gain, peer_gain = med[(fam, "agent", 1)] / ours, med[(fam, "ort", 1)] / peer
            print(f"  {fam:9} {b:5} {ours:8.2f} {gain:6.2f} {peer:8.2f} {peer_gain:6.2f} "
                  f"{ours / peer:6.2f}")
    for fam in families:
        for b in batches:
            ours, peer = med[(fam, "agent", b)], med[(fam, "ort", b)]
            print(json.dumps({"bench": f"embed-batch-{fam}", "batch": b, "isa": a.isa,
                              "ours": round(ours, 3), "peer": f"onnxruntime-{a.threads}t-batch{b}",
                              "peer_value": round(peer, 3), "unit": "ms/image", "ratio": round(ours / peer, 3),
                              "gain": round(med[(fam, "agent", 1)] / ours, 3)}))
    if a.json_out:
        json.dump({"cpu": cpu_name(), "isa": a.isa,
                   "runs_ms_per_image": {f"{fam}/{eng}/{b}": v for (fam, eng, b), v in times.items()}},
                  open(a.json_out, "w"), indent=1)


if __name__ == "__main__":
    main()
