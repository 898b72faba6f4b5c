#!/usr/bin/env python3
"""Matmuls only: tract's f32 matmul (through the agent's embedder) against onnxruntime's, same graph, same run.

Where the CLIP comparison (embed_vs_onnxruntime.py) leaves the agent behind, this says how much of it is the matmul
itself. The graph is a stack of LAYERS MatMul nodes with the shapes of ViT-B/32's MLP at 224 px (49 patch tokens,
3072 <-> 768), read from the same 1x3x224x224 input the encoder takes (reshaped to 49 x 3072), nothing else:

  hot   two weight matrices, reused by every layer (18 MB: they stay in the last-level cache)
  cold  one weight matrix per layer (LAYERS x 9.4 MB, like the encoder, which reads 335 MB of weights per pass)

Rounds alternate the engines (agent 2 threads, onnxruntime 2, onnxruntime 1, agent 1) so that machine noise hits
them alike; medians over all runs; one JSON line per comparison, ratio = agent / onnxruntime.

    python3 bench/matmul_vs_onnxruntime.py --agent target/debug/failrag-agent [--layers 24] [--rounds 5] [--runs 4]
"""
import argparse
import json
import os
import statistics
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from embed_vs_onnxruntime import agent_runs, cpu_name, ort_runs, ort_session  # noqa: E402


def matmul_stack(path, layers, distinct):
    import onnx
    from onnx import TensorProto, helper, numpy_helper
    rng = np.random.default_rng(0)
    inits = [numpy_helper.from_array(np.array([49, 3072], dtype=np.int64), "to_tokens")]
    nodes = [helper.make_node("Reshape", ["x", "to_tokens"], ["h0"])]
    for i in range(layers):
        shape = (3072, 768) if i % 2 == 0 else (768, 3072)
        name = f"w{i}" if distinct else f"w{i % 2}"
        if distinct or i < 2:
            inits.append(numpy_helper.from_array((rng.standard_normal(shape) * 0.02).astype(np.float32), name))
        nodes.append(helper.make_node("MatMul", [f"h{i}", name], [f"h{i + 1}"]))
    width = 3072 if layers % 2 == 0 else 768
    inits.append(numpy_helper.from_array(np.array([1, 49 * width], dtype=np.int64), "flat"))
    nodes.append(helper.make_node("Reshape", [f"h{layers}", "flat"], ["y"]))
    graph = helper.make_graph(nodes, "matmul_stack",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 224, 224])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 49 * width])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, path)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agent", required=True, help="path to the failrag-agent binary")
    ap.add_argument("--layers", type=int, default=24)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--runs", type=int, default=4, help="runs per engine per round")
    a = ap.parse_args()

    import onnxruntime as ort
    work = tempfile.mkdtemp(prefix="failrag-matmul-")
    x = np.random.default_rng(7).standard_normal((1, 3, 224, 224)).astype(np.float32)
    tensor_path = os.path.join(work, "input.f32le")
    with open(tensor_path, "wb") as f:
        f.write(x.astype("<f4").tobytes())
    gflop = 2 * 49 * 3072 * 768 * a.layers / 1e9
    print(f"machine: {cpu_name()}, {os.cpu_count()} cores; onnxruntime {ort.__version__}")
    print(f"{a.layers} matmuls of 49x3072x768 ({gflop:.2f} GFLOP per pass); "
          f"{a.rounds} alternating rounds x {a.runs} runs; medians:")
    lines = []
    for kind in ("hot", "cold"):
        model = os.path.join(work, f"matmul-{kind}.onnx")
        matmul_stack(model, a.layers, distinct=kind == "cold")
        sessions = {1: ort_session(model, 1), 2: ort_session(model, 2)}
        times = {"agent_2t": [], "ort_2t": [], "ort_1t": [], "agent_1t": []}
        for _ in range(a.rounds):
            times["agent_2t"] += agent_runs(a.agent, model, tensor_path, a.runs, 2)["runs_ms"]
            times["ort_2t"] += ort_runs(sessions[2], x, a.runs)
            times["ort_1t"] += ort_runs(sessions[1], x, a.runs)
            times["agent_1t"] += agent_runs(a.agent, model, tensor_path, a.runs, 1)["runs_ms"]
        med = {k: statistics.median(v) for k, v in times.items()}
        for k, v in med.items():
            print(f"  {kind:4} {k:9} {v:8.2f} ms  {gflop / v * 1e3:6.1f} GFLOP/s")
        for threads in (2, 1):
            ours, peer = med[f"agent_{threads}t"], med[f"ort_{threads}t"]
            suffix = "" if threads == 2 else "-1t"
            lines.append({"bench": f"matmul-stack-{kind}{suffix}", "ours": round(ours, 3),
                          "peer": f"onnxruntime-{threads}t", "peer_value": round(peer, 3), "unit": "ms",
                          "ratio": round(ours / peer, 3)})
        os.unlink(model)
    os.unlink(tensor_path)
    os.rmdir(work)
    for line in lines:
        print(json.dumps(line))


if __name__ == "__main__":
    main()
