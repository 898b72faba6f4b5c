#!/usr/bin/env python3
"""From a window's last frame to its first verdict (issue #21, item 2), on the real bridge and agent.

For each camera resolution and frames-per-window N: generated frames replayed by the bridge (`dir:` source) into the
agent (stride 1, so every sampled frame closes a window), and per verdict the agent's own stage times: compose (at
window close: placing the tiles made as the frames arrived), embed (the forward pass with the encoder's resize) and
total (from the last frame's capture to the publish call). Prints one JSON line per case with p50 and p99 of each,
the intake's time per frame to tile it (from the shared-memory sample) and each frame's mean lag from its capture by
the bridge to its tile being ready (both from the agent's counters), and the goal's ratio: total p50 / (embed p50 +
20 ms) (≤ 1 meets it).

    python3 bench/latency.py --bins BIN_DIR --model MODEL.onnx [--sizes 640x480,...] [--frames 5,15,25] [--windows 20]
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile

import deployment

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FPS = 2.0
TEMPLATE = {"overall_operation": {"status": "normal | anomalous | unknown", "sub_failure": "none | fault",
                                  "reason": "free text"}}


def frames_for(size, count, cache):
    """`count` distinct camera-like PNG frames of `size`, made once (numpy and Pillow)."""
    import numpy as np
    from PIL import Image
    w, h = map(int, size.split("x"))
    folder = os.path.join(cache, f"frames-{size}")
    os.makedirs(folder, exist_ok=True)
    paths = []
    yy, xx = np.mgrid[0:h, 0:w]
    for i in range(count):
        p = os.path.join(folder, f"{i:03d}.png")
        if not os.path.exists(p):
            # A gradient, a moving box and a little noise: what a cell camera sees, at a PNG size that decodes fast.
            img = np.zeros((h, w, 3), np.uint8)
            img[..., 0] = (xx * 255 // w).astype(np.uint8)
            img[..., 1] = (yy * 255 // h).astype(np.uint8)
            img[..., 2] = 90
            x0 = int((i * 0.04 % 0.8) * w)
            img[h // 3: h // 3 + h // 4, x0: x0 + w // 6] = (220, 40, 40)
            Image.fromarray(img).save(p, compress_level=1)
        paths.append(p)
    return paths


def make_index(bins, model, frames, n, work):
    """A dataset of one operation with two scenarios of N of these frames, and its index."""
    ds = os.path.join(work, f"dataset-{n}")
    op = os.path.join(ds, "lat")
    os.makedirs(op, exist_ok=True)
    with open(os.path.join(op, "operation.toml"), "w") as f:
        f.write(f"frames_per_window = {n}\n")
    with open(os.path.join(op, "template.json"), "w") as f:
        json.dump(TEMPLATE, f)
    for name, chosen, status in [("normal", frames[:n], "normal"), ("fault", frames[:n][::-1], "anomalous")]:
        inst = os.path.join(op, name, f"{FPS:g}hz", "i0")
        os.makedirs(inst, exist_ok=True)
        with open(os.path.join(op, name, "ground_truth.json"), "w") as f:
            json.dump({"overall_operation": {"status": status, "sub_failure": "none" if status == "normal" else "fault",
                                             "reason": name}}, f)
        for k, p in enumerate(chosen):
            dst = os.path.join(inst, f"{k:03d}.png")
            if not os.path.exists(dst):
                os.symlink(p, dst)
    index = os.path.join(work, f"lat-{n}.fidx")
    subprocess.run([f"{bins}/failrag-agent", "index", "build", "--dataset", ds, "--model", model, "--out", index],
                   check=True, stderr=subprocess.DEVNULL)
    return index


def pct(values, q):
    v = sorted(values)
    return v[min(len(v) - 1, int(round(q * (len(v) - 1))))]


def run_case(bins, model, size, n, windows, frames, work):
    index = make_index(bins, model, frames, n, work)
    prefix = f"frlat{os.getpid()}{size.replace('x', '_')}n{n}_"
    config = os.path.join(work, f"agent-{size}-{n}.toml")
    with open(config, "w") as f:
        f.write(f'model = "{model}"\nindex = "{index}"\nipc_prefix = "{prefix}"\nthreads = 2\nstats_every_s = 1\n'
                f'[[camera]]\nname = "lat"\noperation = "lat"\nrate_hz = {FPS}\nstride = 1\n')
    env = dict(os.environ, FAILRAG_LOG="info")
    log_path = os.path.join(work, f"agent-{size}-{n}.log")
    quiet = dict(env, FAILRAG_LOG="warn")
    # The first window is a warm-up (caches, the thread pool): one more than asked, the first dropped.
    watch_args = ["--count", str(windows + 1), "--timeout", str(n / FPS + windows / FPS + 60)]
    with open(log_path, "w") as log, deployment.agent(bins, config, prefix, env, stderr=log, describe=f" ({log_path})"):
        verdicts, _, _ = deployment.replay(bins, "lat", prefix, os.path.dirname(frames[0]), FPS, watch_args, quiet)
    verdicts = verdicts[1:]
    if len(verdicts) < max(1, windows // 2):
        tail = "".join(open(log_path).readlines()[-8:])
        sys.exit(f"{size} N={n}: only {len(verdicts)} verdicts; the agent's log ends:\n{tail}")
    tile_ms = lag_ms = float("nan")
    for line in open(log_path):
        if " tile_ms_per_frame=" in line:
            tile_ms = float(line.split(" tile_ms_per_frame=")[1].split()[0])
        if "capture_to_tile_ms_per_frame=" in line:
            lag_ms = float(line.split("capture_to_tile_ms_per_frame=")[1].split()[0])
    if tile_ms != tile_ms or lag_ms != lag_ms:
        sys.exit(f"{size} N={n}: the agent's counters line (tile_ms_per_frame, capture_to_tile_ms_per_frame) is "
                 f"missing from {log_path}")
    lat = {k: [v["latency"][f"{k}_ms"] for v in verdicts] for k in ("compose", "embed", "total")}
    row = {"bench": "window_latency", "isa": "avx2" if os.environ.get("FAILRAG_DENSE_ISA") == "avx2" else "best",
           "size": size, "frames_per_window": n, "windows": len(verdicts),
           "tile_ms_per_frame": tile_ms, "capture_to_tile_ms_per_frame": lag_ms}
    for k, vals in lat.items():
        row[f"{k}_p50_ms"] = round(statistics.median(vals), 2)
        row[f"{k}_p99_ms"] = round(pct(vals, 0.99), 2)
    row["goal_ratio"] = round(row["total_p50_ms"] / (row["embed_p50_ms"] + 20.0), 3)
    row["goal_met_p99"] = row["total_p99_ms"] <= row["embed_p99_ms"] + 20.0
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bins", required=True, help="folder of the built failrag-agent and failrag-camera-bridge")
    ap.add_argument("--model", required=True)
    ap.add_argument("--sizes", default="640x480,1280x720,1920x1080,3840x2160")
    ap.add_argument("--frames", default="5,15,25")
    ap.add_argument("--windows", type=int, default=20)
    ap.add_argument("--cache", default=os.path.expanduser("~/.cache/failrag-bench/latency"))
    ap.add_argument("--isa", choices=["best", "avx2"], default="best",
                    help="avx2: the agent's kernel, tract's and the resize on their AVX2 paths (what most industrial "
                         "PCs have) on a CPU with AVX-512")
    args = ap.parse_args()
    ns = [int(n) for n in args.frames.split(",")]
    model = os.path.abspath(args.model)  # the agent resolves config paths against the config's folder
    if args.isa == "avx2":
        os.environ.update(FAILRAG_DENSE_ISA="avx2", FAILRAG_RESIZE_ISA="avx2",
                          TRACT_CPU_ISA="-avx512f,-avx512vnni,-avx512fp16,-amx-int8,-amx-bf16")
    with tempfile.TemporaryDirectory(prefix="failrag-latency-") as work:
        for size in args.sizes.split(","):
            frames = frames_for(size, max(ns) + 5, args.cache)
            for n in ns:
                print(json.dumps(run_case(args.bins, model, size, n, args.windows, frames, work)), flush=True)


if __name__ == "__main__":
    main()
