#!/usr/bin/env python3
"""CLIP forward pass: the agent's embedder (tract) against onnxruntime, same model, same input, same run.

Rounds alternate the engines (agent 2 threads, onnxruntime 2 threads, onnxruntime 1 thread, agent 1 thread, then the
int8 pair) so that machine noise hits all of them alike; medians over all runs; each comparison ends with the ratio
agent / onnxruntime (below 1 means the agent is faster), as one JSON line
`{"bench", "ours", "peer", "peer_value", "unit", "ratio"}`.

int8: the agent runs the file `failrag-agent model quantize` makes from the model (8-bit weights, the default; the
`--weight-bits 7` file too, as rows of its own); onnxruntime runs the file its own
`quantize_dynamic` makes (int8 weights of every MatMul), each engine its own best int8 form. The script also reports
how far the agent's int8 file moves the embedding: cosine between onnxruntime's outputs of the f32 and the int8 file
on the same input (numerical agreement on random weights, not a retrieval-quality figure).

    python3 bench/embed_vs_onnxruntime.py --agent target/debug/failrag-agent --model M.onnx
    python3 bench/embed_vs_onnxruntime.py --agent ... --preset vit-b-32   # generates a random-init ViT-B/32 tower

The models are untrained (random weights): these are speed figures, never quality figures.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

from machine import cpu_name



# What `--isa` sets for the agent (never for onnxruntime, which has no such switch): the agent's kernels and tract's
# on their AVX2 paths; an x86-64 CPU without AVX (tract told its CPU has only SSE2, the agent's int8 matmuls on its
# SSE2 kernel, the rest on tract's); or the agent's portable int8 kernel, on a CPU that has more.
NO_AVX = "-avx,-avx2,-fma,-f16c,-avx512f,-avx512vnni,-avx512fp16,-avxvnni,-amx-int8,-amx-bf16"
ISA_ENV = {
    "best": {},
    "avx2": {"FAILRAG_DENSE_ISA": "avx2", "TRACT_CPU_ISA": "-avx512f,-avx512vnni,-avx512fp16,-amx-int8,-amx-bf16"},
    "sse2": {"FAILRAG_DENSE_ISA": "sse2", "TRACT_CPU_ISA": NO_AVX},
    "portable": {"FAILRAG_DENSE_ISA": "portable"},
}
AGENT_ENV = {}


def agent_runs(agent, model, tensor_path, runs, threads, extra=()):
    out = subprocess.run(
        [agent, "model", "bench", model, "--input-f32le", tensor_path, "--runs", str(runs), "--warmup", "1",
         "--threads", str(threads), *extra],
        check=True, capture_output=True, text=True, env={**os.environ, "FAILRAG_LOG": "warn", **AGENT_ENV})
    return json.loads(out.stdout.strip().splitlines()[-1])


def int8_kernel(agent, model):
    """The agent's int8 kernel for a quantized file and how many of its matmuls take the unsigned x signed (quads)
    layout, from `model info` (so a figure says whether it came from VNNI, AVX-512BW, AVX2 or the portable kernel)."""
    out = subprocess.run([agent, "model", "info", model], check=True, capture_output=True, text=True,
                         env={**os.environ, "FAILRAG_LOG": "warn", **AGENT_ENV})
    rewrites = json.loads(out.stdout).get("rewrites", {})
    return (rewrites.get("agent_int8_kernel") or "tract",
            f"{rewrites.get('agent_int8_matmuls_u8', 0)}/{rewrites.get('agent_int8_matmuls', 0)} quads")


def ort_session(model, threads):
    import onnxruntime as ort
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])


def ort_runs(session, x, runs):
    name = session.get_inputs()[0].name
    session.run(None, {name: x})  # warm-up
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        session.run(None, {name: x})
        times.append((time.perf_counter() - t) * 1e3)
    return times


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agent", required=True, help="path to the failrag-agent binary")
    ap.add_argument("--model", help="ONNX image encoder")
    ap.add_argument("--preset", choices=["tiny", "vit-b-32"], help="generate a random-init encoder of this shape")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--runs", type=int, default=4, help="runs per engine per round")
    ap.add_argument("--json-out", help="also write the figures here")
    ap.add_argument("--isa", choices=sorted(ISA_ENV), default="best",
                    help="the agent's kernels (and tract's) on this path: avx2 is what most industrial PCs have; "
                         "sse2 what one without AVX has (tract too); "
                         "portable runs the int8 matmuls on the plain-Rust kernel and the f32 ones on tract's")
    a = ap.parse_args()
    AGENT_ENV.update(ISA_ENV[a.isa])

    model = a.model
    if model is None:
        preset = a.preset or "tiny"
        cache = os.path.expanduser("~/.cache/failrag-bench")
        os.makedirs(cache, exist_ok=True)
        model = os.path.join(cache, f"clip-{preset}-untrained-random-init.onnx")
        if not os.path.exists(model):
            here = os.path.dirname(os.path.abspath(__file__))
            subprocess.run([sys.executable, os.path.join(here, "..", "tests", "fixtures", "make_clip_encoder.py"),
                            "--preset", preset, "--out", model], check=True)

    import onnxruntime as ort
    side = ort_session(model, 1).get_inputs()[0].shape[2]
    side = side if isinstance(side, int) else 224
    x = np.random.default_rng(7).standard_normal((1, 3, side, side)).astype(np.float32)
    with tempfile.NamedTemporaryFile(suffix=".f32le", delete=False) as f:
        f.write(x.astype("<f4").tobytes())
        tensor_path = f.name

    work = tempfile.mkdtemp(prefix="failrag-bench-")
    agent_int8 = os.path.join(work, "agent-int8.onnx")
    ort_int8 = os.path.join(work, "ort-int8.onnx")
    agent_int8_w7 = os.path.join(work, "agent-int8-w7.onnx")
    for path, bits in ((agent_int8, "8"), (agent_int8_w7, "7")):
        subprocess.run([a.agent, "model", "quantize", model, "--output", path, "--weight-bits", bits, "--json"], check=True,
                       capture_output=True, env={**os.environ, "FAILRAG_LOG": "warn"})
    kernels = {bits: int8_kernel(a.agent, path) for path, bits in ((agent_int8, "8"), (agent_int8_w7, "7"))}
    from onnxruntime.quantization import QuantType, quantize_dynamic
    quantize_dynamic(model, ort_int8, weight_type=QuantType.QInt8, op_types_to_quantize=["MatMul"])

    sessions = {1: ort_session(model, 1), 2: ort_session(model, 2), "int8": ort_session(ort_int8, 2)}
    times = {"agent_2t": [], "ort_2t": [], "ort_1t": [], "agent_1t": [], "agent_int8_2t": [], "ort_int8_2t": [],
             "agent_tract_mm_2t": [], "agent_int8_tract_mm_2t": [], "agent_int8_w7_2t": []}
    meta = {}
    for _ in range(a.rounds):
        r = agent_runs(a.agent, model, tensor_path, a.runs, 2)
        times["agent_2t"] += r["runs_ms"]
        meta.setdefault("preprocess_1080p_ms", []).append(r["preprocess_1080p_ms"])
        meta.setdefault("load_ms", []).append(r["load_ms"])
        times["ort_2t"] += ort_runs(sessions[2], x, a.runs)
        times["ort_1t"] += ort_runs(sessions[1], x, a.runs)
        times["agent_1t"] += agent_runs(a.agent, model, tensor_path, a.runs, 1)["runs_ms"]
        r = agent_runs(a.agent, agent_int8, tensor_path, a.runs, 2)
        times["agent_int8_2t"] += r["runs_ms"]
        meta.setdefault("int8_rss_mb", []).append(r["rss_mb"])
        meta.setdefault("f32_rss_mb", []).append(agent_runs(a.agent, model, tensor_path, 1, 2)["rss_mb"])
        times["ort_int8_2t"] += ort_runs(sessions["int8"], x, a.runs)
        # The 7-bit-weight file (`--weight-bits 7`): the agent's unsigned x signed kernel on CPUs without VNNI.
        times["agent_int8_w7_2t"] += agent_runs(a.agent, agent_int8_w7, tensor_path, a.runs, 2)["runs_ms"]
        # The agent with its constant-weight matmuls left to tract's kernel (what the agent's own kernel gains).
        times["agent_tract_mm_2t"] += agent_runs(a.agent, model, tensor_path, a.runs, 2, ["--tract-matmul"])["runs_ms"]
        # The int8 file with its matmuls on tract's MatMulInteger (what the agent's int8 kernel gains).
        times["agent_int8_tract_mm_2t"] += agent_runs(a.agent, agent_int8, tensor_path, max(1, a.runs // 2), 2,
                                                      ["--tract-matmul"])["runs_ms"]
    os.unlink(tensor_path)
    name = sessions[2].get_inputs()[0].name
    f32_out = sessions[2].run(None, {name: x})[0].ravel()
    def agreement_of(path):
        out = ort_session(path, 2).run(None, {name: x})[0].ravel()
        return float(f32_out @ out / np.linalg.norm(f32_out) / np.linalg.norm(out))
    agreement, agreement_w7 = agreement_of(agent_int8), agreement_of(agent_int8_w7)
    for f in (agent_int8, agent_int8_w7, ort_int8):
        os.unlink(f)
    os.rmdir(work)

    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"model: {os.path.basename(model)} ({os.path.getsize(model) / 1e6:.1f} MB, input {side}px) - UNTRAINED weights")
    print(f"machine: {cpu_name()}, {os.cpu_count()} cores; onnxruntime {ort.__version__}; agent kernels: {a.isa}")
    print(f"agent int8 kernel: 8-bit file {kernels['8'][0]} ({kernels['8'][1]}), 7-bit file {kernels['7'][0]} "
          f"({kernels['7'][1]})")
    print(f"runs per engine: {len(times['agent_2t'])} in {a.rounds} alternating rounds; medians:")
    for k in times:
        print(f"  {k:13} {med[k]:9.2f} ms")
    print(f"  ratio agent/onnxruntime, 1 thread:  {med['agent_1t'] / med['ort_1t']:.2f}")
    print(f"  ratio agent/onnxruntime, 2 threads: {med['agent_2t'] / med['ort_2t']:.2f}")
    print(f"  ratio agent int8 / onnxruntime int8, 2 threads: {med['agent_int8_2t'] / med['ort_int8_2t']:.2f}")
    print(f"  ratio agent int8 / onnxruntime f32, 2 threads:  {med['agent_int8_2t'] / med['ort_2t']:.2f}")
    print(f"  ratio agent / agent on tract's matmul, 2 threads: {med['agent_2t'] / med['agent_tract_mm_2t']:.2f}")
    print(f"  ratio agent int8 / agent int8 on tract's MatMulInteger, 2 threads: "
          f"{med['agent_int8_2t'] / med['agent_int8_tract_mm_2t']:.2f}")
    print(f"  ratio agent int8 7-bit weights / onnxruntime int8, 2 threads: "
          f"{med['agent_int8_w7_2t'] / med['ort_int8_2t']:.2f}")
    print(f"  ratio agent int8 7-bit weights / 8-bit weights, 2 threads: "
          f"{med['agent_int8_w7_2t'] / med['agent_int8_2t']:.2f}")
    print(f"  agent int8 file vs f32: cosine {agreement:.6f} with 8-bit weights (the default), {agreement_w7:.6f} with "
          f"7-bit (onnxruntime running both, same input)")
    print(f"  agent resident memory after load: f32 {statistics.median(meta['f32_rss_mb']):.0f} MB, "
          f"int8 {statistics.median(meta['int8_rss_mb']):.0f} MB")
    print(f"  agent model load: {statistics.median(meta['load_ms']):.0f} ms; "
          f"preprocessing of a 1920x1080 image: {statistics.median(meta['preprocess_1080p_ms']):.1f} ms")
    stem = {"vit-b-32": "clip-vitb32"}.get(a.preset, os.path.splitext(os.path.basename(model))[0])
    for bench, ours, peer, peer_key in (
            (f"{stem}-embed", "agent_2t", "onnxruntime-2t", "ort_2t"),
            (f"{stem}-embed-1t", "agent_1t", "onnxruntime-1t", "ort_1t"),
            (f"{stem}-embed-int8", "agent_int8_2t", "onnxruntime-int8-2t", "ort_int8_2t"),
            (f"{stem}-embed-int8-vs-f32-peer", "agent_int8_2t", "onnxruntime-2t", "ort_2t"),
            (f"{stem}-embed-vs-tract-matmul", "agent_2t", "failrag-agent-tract-matmul-2t", "agent_tract_mm_2t"),
            (f"{stem}-embed-int8-vs-tract-matmul-integer", "agent_int8_2t", "failrag-agent-tract-matmul-integer-2t",
             "agent_int8_tract_mm_2t"),
            (f"{stem}-embed-int8-w7", "agent_int8_w7_2t", "onnxruntime-int8-2t", "ort_int8_2t"),
            (f"{stem}-embed-int8-w7-vs-w8", "agent_int8_w7_2t", "failrag-agent-int8-8bit-weights-2t", "agent_int8_2t")):
        kernel = kernels["7" if "w7" in ours else "8"][0] if "int8" in ours else None
        print(json.dumps({"bench": bench, "isa": a.isa, **({"int8_kernel": kernel} if kernel else {}),
                          "ours": round(med[ours], 3), "peer": peer,
                          "peer_value": round(med[peer_key], 3), "unit": "ms",
                          "ratio": round(med[ours] / med[peer_key], 3)}))
    if a.json_out:
        json.dump({"model": model, "medians_ms": med, "runs": times, "cpu": cpu_name(), "isa": a.isa,
                   "int8_kernel": {"w8": kernels["8"], "w7": kernels["7"]},
                   "int8_cosine_to_f32": {"w8": agreement, "w7": agreement_w7}}, open(a.json_out, "w"), indent=1)


if __name__ == "__main__":
    main()
