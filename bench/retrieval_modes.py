#!/usr/bin/env python3
"""The cost of each retrieval mode (issue #20, item 3), measured on the real bridge and agent.

For composite, frames and both: embeddings per window, the agent's CPU share for one camera (measured from
/proc over the run), the verdict latency after the window's last frame (the verdicts' own `latency.total_ms`), and
the search time; the index's size with and without frame vectors; and, from one embedding's time, the encoder share
one camera needs at each of the paper's rate gradations. The composite mode (the paper's) is the peer of the other
two: every JSON line has `"peer": "composite"` and the ratio to it.

    python3 bench/retrieval_modes.py --agent BIN_DIR --model MODEL.onnx --dataset DATASET --replay DIR --operation OP \\
        --rate 2.5 [--windows 4]

`bench/run.sh` runs it on a synthetic operation with the trained encoder (full) or on the bundled fixture (smoke).
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import deployment

CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid):
    """User + system CPU time of a process, from /proc/PID/stat."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def line(bench, ours, peer_value, unit):
    ratio = ours / peer_value if peer_value else None
    print(json.dumps({"bench": bench, "ours": round(ours, 3), "peer": "composite",
                      "peer_value": round(peer_value, 3), "unit": unit,
                      "ratio": None if ratio is None else round(ratio, 3)}), flush=True)


def run_mode(bins, model, index, replay, operation, rate, mode, windows, work):
    """Bridge + agent + watch for `windows` windows in `mode`; returns (verdicts, agent CPU s, wall s)."""
    prefix = f"frbench{os.getpid()}{mode[0]}_"
    camera = "bench"
    config = os.path.join(work, f"agent-{mode}.toml")
    with open(config, "w") as f:
        f.write(f'model = "{model}"\nindex = "{index}"\nipc_prefix = "{prefix}"\nthreads = 2\n'
                f'[[camera]]\nname = "{camera}"\noperation = "{operation}"\nrate_hz = {rate}\n'
                f'[operation.{operation}]\nretrieval = "{mode}"\n')
    env = dict(os.environ, FAILRAG_LOG="warn")
    with deployment.agent(bins, config, prefix, env, stderr=subprocess.PIPE, describe=f" in mode {mode}") as agent:
        clock = lambda: (cpu_seconds(agent.pid), time.monotonic())
        watch_args = ["--count", str(windows), "--timeout", str(int(60 + windows * 40 / rate))]
        verdicts, (cpu0, t0), (cpu1, t1) = deployment.replay(bins, camera, prefix, replay, rate, watch_args, env,
                                                             around=clock)
    if len(verdicts) < windows:
        sys.exit(f"mode {mode}: {len(verdicts)} verdicts of {windows}")
    return verdicts, cpu1 - cpu0, t1 - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agent", required=True, help="folder of failrag-agent and failrag-camera-bridge")
    ap.add_argument("--model", required=True)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--replay", required=True, help="a dir: source for the bridge, whole windows in order")
    ap.add_argument("--operation", required=True)
    ap.add_argument("--rate", type=float, required=True)
    ap.add_argument("--windows", type=int, default=4)
    args = ap.parse_args()
    model = os.path.abspath(args.model)
    work = tempfile.mkdtemp(prefix="frbench-")
    indexes = {}
    for name, extra in [("composite", []), ("frames", ["--frame-vectors"])]:
        path = os.path.join(work, f"{name}.fidx")
        subprocess.run([f"{args.agent}/failrag-agent", "index", "build", "--dataset", args.dataset, "--model", model,
                        "--out", path] + extra, check=True, stderr=subprocess.DEVNULL)
        indexes[name] = path
    size = {k: os.path.getsize(v) for k, v in indexes.items()}
    line("retrieval-modes-index-bytes-frames", size["frames"], size["composite"], "bytes")

    results = {}
    for mode in ["composite", "frames", "both"]:
        index = indexes["composite" if mode == "composite" else "frames"]
        verdicts, cpu, wall = run_mode(args.agent, model, index, args.replay, args.operation, args.rate, mode,
                                       args.windows, work)
        # The first window carries start-up; medians over the rest when there are enough.
        steady = [v for v in verdicts if v["revision"] == 1][1:] or verdicts
        lat = lambda key: statistics.median(v["latency"].get(key, 0.0) for v in steady)
        n = verdicts[0]["window"]["frames"]
        results[mode] = {
            "total_ms": lat("total_ms"), "embed_ms": lat("embed_ms"), "retrieve_ms": lat("retrieve_ms"),
            "cpu_share": cpu / wall, "embeddings_per_window": {"composite": 1, "frames": n, "both": n + 1}[mode],
        }
    base = results["composite"]
    for mode in ["frames", "both"]:
        r = results[mode]
        line(f"retrieval-modes-embeddings-per-window-{mode}", r["embeddings_per_window"], 1, "embeddings")
        line(f"retrieval-modes-latency-after-last-frame-{mode}", r["total_ms"], base["total_ms"], "ms")
        line(f"retrieval-modes-search-{mode}", r["retrieve_ms"], base["retrieve_ms"], "ms")
        line(f"retrieval-modes-cpu-share-{mode}", 100 * r["cpu_share"], 100 * base["cpu_share"], "% of one core")
    # One camera's share of the encoder at the paper's gradations (N = 5..25 over Table I's widest range), from the
    # composite mode's measured embedding time: composite embeds once per window, frames once per frame.
    embed_ms = base["embed_ms"]
    for rate, n in zip([0.05, 0.27, 0.5, 1.0, 2.5], [5, 10, 15, 20, 25]):
        frames_share = rate * embed_ms / 1000.0
        line(f"retrieval-modes-encoder-share-{rate}hz-n{n}-frames", 100 * frames_share, 100 * frames_share / n,
             "% of the encoder")
    print(json.dumps({"bench": "retrieval-modes-profile", "operation": args.operation, "rate_hz": args.rate,
                      "modes": results}), flush=True)


if __name__ == "__main__":
    main()
