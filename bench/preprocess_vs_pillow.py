#!/usr/bin/env python3
"""CLIP preprocessing at camera resolution: the agent's (failrag-clip's `to_clip_tensor`) against Pillow's, same
picture, same run, and whether the two tensors are the same.

Pillow's side is open_clip's preprocessing written with Pillow and numpy (torchvision is not needed for it):
`Image.resize` with BICUBIC to the shortest side 224, the centre crop, /255, the CLIP mean and std, channel-major.
Both sides are one thread (Pillow's resample is single-threaded) and take the decoded picture (decoding is not
timed). Rounds alternate the two so machine noise hits both alike; medians over all runs. One JSON line per size:
`{"bench", "size", "ours", "peer", "peer_value", "unit", "ratio", "max_abs_diff"}` (ratio below 1: the agent is
faster; max_abs_diff 0: the same pixels).

With `--agent` and `--model` it also times a whole `failrag-agent model embed` of `--images` pictures against a
Python process doing the same with Pillow and onnxruntime (load the model, decode, preprocess, run, print), wall
time of each process, and the cost of one more picture (the difference between K and 1 pictures, over K - 1).

    python3 bench/preprocess_vs_pillow.py --example target/release/examples/preprocess_bench [--sizes 1920x1080]
    python3 bench/preprocess_vs_pillow.py --example ... --agent target/release/failrag-agent --model M.onnx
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
from PIL import Image

MEAN = np.array([0.48145466, 0.4578275, 0.40821073], dtype=np.float32)
STD = np.array([0.26862954, 0.26130258, 0.27577711], dtype=np.float32)



def camera_like(w, h, seed):
    """A picture with what a camera frame has: smooth shading, hard edges, fine texture, sensor noise."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([x * 255 // w, y * 255 // h, ((x // 40 + y // 40) % 2) * 200], -1).astype(np.int32)
    img += rng.integers(-20, 21, (h, w, 3))
    return Image.fromarray(np.clip(img, 0, 255).astype(np.uint8))


def pillow_preprocess(img, side=224):
    """open_clip's `Resize(side, BICUBIC)`, `CenterCrop(side)`, `ToTensor`, `Normalize`, with torchvision's rounding."""
    w, h = img.size
    if w <= h:
        new_w, new_h = side, side * h // w
    else:
        new_w, new_h = side * w // h, side
    resized = img.resize((new_w, new_h), Image.BICUBIC) if (new_w, new_h) != (w, h) else img
    top, left = int(round((new_h - side) / 2.0)), int(round((new_w - side) / 2.0))
    crop = resized.crop((left, top, left + side, top + side))
    arr = np.asarray(crop, dtype=np.float32) / 255.0
    return ((arr - MEAN) / STD).transpose(2, 0, 1).copy()


def time_pillow(img, runs):
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        out = pillow_preprocess(img)
        times.append((time.perf_counter() - t) * 1e3)
    return times, out


def time_agent(example, path, runs, out_path):
    line = subprocess.run([example, "--image", path, "--runs", str(runs), "--out", out_path],
                          check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1]
    return json.loads(line)["median_ms"]


PYTHON_EMBED = r"""
import sys, json, numpy as np, onnxruntime as ort
sys.path.insert(0, sys.argv[1]); from preprocess_vs_pillow import pillow_preprocess
from PIL import Image
opts = ort.SessionOptions(); opts.intra_op_num_threads = int(sys.argv[3]); opts.inter_op_num_threads = 1
s = ort.InferenceSession(sys.argv[2], opts, providers=["CPUExecutionProvider"])
name = s.get_inputs()[0].name
for p in sys.argv[4:]:
    x = pillow_preprocess(Image.open(p).convert("RGB"))[None]
    v = s.run(None, {name: x})[0].reshape(-1)
    print(json.dumps((v / np.linalg.norm(v)).tolist()))
"""


def whole_process(args, paths):
    """Wall time of a process embedding 1 and K pictures: agent and Pillow + onnxruntime, alternating."""
    here = os.path.dirname(os.path.abspath(__file__))
    runners = {
        "agent": lambda ps: [args.agent, "model", "embed", args.model, "--threads", str(args.threads), *ps],
        "pillow+onnxruntime": lambda ps: [sys.executable, "-c", PYTHON_EMBED, here, args.model, str(args.threads), *ps],
    }
    env = {**os.environ, "FAILRAG_LOG": "warn"}
    walls = {(name, n): [] for name in runners for n in (1, len(paths))}
    outputs = {}
    for _ in range(args.process_rounds):
        for name, cmd in runners.items():
            for n in (1, len(paths)):
                t = time.perf_counter()
                out = subprocess.run(cmd(paths[:n]), check=True, capture_output=True, text=True, env=env).stdout
                walls[(name, n)].append((time.perf_counter() - t) * 1e3)
                outputs[name] = [json.loads(line) for line in out.splitlines() if line.startswith("[")]
    a, b = (np.array(outputs[n]) for n in runners)
    cosine = float(np.min(np.sum(a * b, axis=1)))
    k = len(paths)
    for n in (1, k):
        ours, peer = statistics.median(walls[("agent", n)]), statistics.median(walls[("pillow+onnxruntime", n)])
        print(json.dumps({"bench": f"model-embed-process-{n}-pictures", "ours": round(ours, 1),
                          "peer": "pillow+onnxruntime", "peer_value": round(peer, 1), "unit": "ms",
                          "ratio": round(ours / peer, 3), "min_cosine": round(cosine, 6)}))
    per = {name: (statistics.median(walls[(name, k)]) - statistics.median(walls[(name, 1)])) / (k - 1) for name in runners}
    print(json.dumps({"bench": "model-embed-per-picture", "ours": round(per["agent"], 1), "peer": "pillow+onnxruntime",
                      "peer_value": round(per["pillow+onnxruntime"], 1), "unit": "ms",
                      "ratio": round(per["agent"] / per["pillow+onnxruntime"], 3)}))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--example", required=True, help="the preprocess_bench example binary")
    ap.add_argument("--sizes", default="640x480,1280x720,1600x900,1920x1080,3840x2160")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--runs", type=int, default=9, help="timed runs per round and side")
    ap.add_argument("--agent", help="failrag-agent, for the whole-process comparison")
    ap.add_argument("--model", help="the ONNX image encoder for the whole-process comparison")
    ap.add_argument("--images", type=int, default=9, help="pictures (1600x900 PNG) per process")
    ap.add_argument("--process-rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    print(json.dumps({"cpu": cpu_name(), "cores": os.cpu_count(), "resize_isa": os.environ.get("FAILRAG_RESIZE_ISA", "best")}))
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes.split(","):
            w, h = (int(v) for v in size.split("x"))
            img = camera_like(w, h, seed=w * h)
            path = os.path.join(tmp, f"{size}.png")
            img.save(path)
            img = Image.open(path).convert("RGB")
            img.load()
            ours, peer, reference = [], [], None
            out_path = os.path.join(tmp, f"{size}.f32le")
            for _ in range(args.rounds):
                ours.append(time_agent(args.example, path, args.runs, out_path))
                times, reference = time_pillow(img, args.runs)
                peer.append(statistics.median(times))
            got = np.fromfile(out_path, dtype="<f4").reshape(reference.shape)
            diff = float(np.max(np.abs(got - reference)))
            o, p = statistics.median(ours), statistics.median(peer)
            print(json.dumps({"bench": "clip-preprocess", "size": size, "ours": round(o, 3), "peer": "pillow",
                              "peer_value": round(p, 3), "unit": "ms", "ratio": round(o / p, 3),
                              "max_abs_diff": diff}))
            if diff > 1e-5:
                sys.exit(f"{size}: the agent's tensor differs from Pillow's by {diff}")
        if args.agent and args.model:
            paths = []
            for i in range(args.images):
                p = os.path.join(tmp, f"picture-{i}.png")
                camera_like(1600, 900, seed=i).save(p)
                paths.append(p)
            whole_process(args, paths)


if __name__ == "__main__":
    main()
