#!/usr/bin/env python3
"""How many cameras one PC serves (issue #35, item 1): the real agent with K cameras, each fed by its own bridge
replaying a synthetic recording at the camera's rate, for each retrieval mode, rate and model precision.

A trial runs one agent with K cameras (one operation and rate, the mode under test; `encoder_budget = "warn"` so the
agent serves even what its start-up check would refuse), K bridges (`--fps` = the rate, looping the recording) and
a `watch` per camera, for a warm-up window and `--windows` more. It passes when every camera's every window after
the warm-up had its first revision within the budget — the window period N / rate (a window's verdict before the
next one closes) — without its latency climbing from window to window (a backlog: see `judge`), no window is
missing (window ids without gaps) and the agent's dropped-item counters stayed 0.
K doubles from 1 until a trial fails (or `--max-cameras`), then bisects: the largest passing K is the capacity.
For it the table gives p50 and p99 of the first-revision latency (last frame to verdict), the agent's CPU (cores)
and peak memory, and beside it what the agent's start-up check says: from the encoder share the agent logs for
one camera (one embedding timed at start, and a full batch where frames go in batches), the most cameras it accepts (80 % of the encoder) and the most the
encoder could take (100 %). The tighter column "K at p99 <= BOUND" is the largest passing K whose p99 also stays
under `--bound-ms`.

    python3 bench/capacity.py --bins target/release --model M.onnx --dataset D --replay R --operation moma_transport \\
        [--modes composite,frames,both] [--rates 0.5,2.5] [--precisions f32,int8] [--windows 3] [--max-cameras 16] \\
        [--isa best|avx2] [--embed-batch 1|2|4|8] [--tract-matmul]

(the CI smoke is `--windows 1 --max-cameras 2`: see bench/run.sh)

One JSON line per (precision, mode, rate) — `{"bench": "capacity", ..., "cameras", "p50_ms", "p99_ms", "cpu_cores",
"peak_rss_mb", "check_accepts", "check_saturates"}` — then a Markdown table for BENCHMARKS.md. The model's weights
matter only through their cost: a random-init ViT-B/32 runs exactly as fast as a trained one.
"""

import argparse
import json
import os
import re
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request

import deployment
from machine import cpu_name

CLK_TCK = os.sysconf("SC_CLK_TCK")
ISA_ENV = {
    "best": {},
    "avx2": {"FAILRAG_DENSE_ISA": "avx2", "FAILRAG_RESIZE_ISA": "avx2",
             "TRACT_CPU_ISA": "-avx512f,-avx512vnni,-avx512fp16,-amx-int8,-amx-bf16"},
}



def cpu_flags():
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("flags"):
                have = set(line.split(":", 1)[1].split())
                return [f for f in ("avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni", "amx_int8") if f in have]
    except OSError:
        pass
    return []


def cpu_seconds(pid):
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def peak_rss_mb(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return 0.0


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pct(values, q):
    s = sorted(values)
    return s[min(len(s) - 1, int(round(q / 100.0 * (len(s) - 1))))] if s else float("nan")


def dropped_items(port):
    """Sum of the agent's `..._dropped_total` counters over cameras and items (0 when nothing fell behind)."""
    body = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    return sum(float(l.rsplit(" ", 1)[1]) for l in body.splitlines()
               if not l.startswith("#") and re.match(r"^\w*dropped_total\{", l))


def frames_per_window(dataset, operation, rate):
    """N at this rate, from the dataset's operation.toml (`[frames_per_rate]`, else `frames_per_window`)."""
    text = open(os.path.join(dataset, operation, "operation.toml")).read()
    for key, n in re.findall(r'^"?([0-9.]+hz)"?\s*=\s*(\d+)', text, re.M):
        if abs(float(key[:-2]) - rate) < 1e-3:
            return int(n)
    return int(re.search(r"^frames_per_window\s*=\s*(\d+)", text, re.M).group(1))


def trial(args, model, index, mode, rate, k, n, work, env):
    """One agent with `k` cameras in `mode` at `rate`: the verdicts and the agent's CPU, memory and log."""
    prefix = f"cap{os.getpid()}_{k}_{mode[0]}_"
    port = free_port()
    config = os.path.join(work, f"agent-{mode}-{rate}-{k}.toml")
    with open(config, "w") as f:
        f.write(f'model = "{model}"\nindex = "{index}"\nipc_prefix = "{prefix}"\nthreads = {args.threads}\n'
                f'encoder_budget = "warn"\nembed_batch = {args.embed_batch}\ntract_matmul = {str(args.tract_matmul).lower()}\n'
                f'stats_every_s = 3600\n'
                f'[metrics]\nlisten = "127.0.0.1:{port}"\n')
        for c in range(k):
            f.write(f'[[camera]]\nname = "cam{c}"\noperation = "{args.operation}"\nrate_hz = {rate}\n')
        f.write(f'[operation.{args.operation}]\nretrieval = "{mode}"\n')
    period = n / rate
    log_path = os.path.join(work, f"agent-{mode}-{rate}-{k}.log")
    run_env = dict(env, FAILRAG_LOG="info", FAILRAG_LOG_FORMAT="json")
    with open(log_path, "w") as log, deployment.agent(args.bins, config, prefix, run_env, stderr=log,
                                                      describe=f" ({k} cameras, {mode}, {rate} Hz)") as agent:
        timeout = int(period * (args.windows + 1) + period / 2 + 5)
        watches, bridges = [], []
        # However the trial ends (the agent gone mid-run makes the metrics read raise), no watch or bridge outlives it.
        try:
            watches = [subprocess.Popen([f"{args.bins}/failrag-agent", "watch", "--camera", f"cam{c}", "--ipc-prefix",
                                         prefix, "--timeout", str(timeout)], stdout=subprocess.PIPE, env=env, text=True)
                       for c in range(k)]
            time.sleep(0.5)
            bridges = [subprocess.Popen([f"{args.bins}/failrag-camera-bridge", "--camera", f"cam{c}", "--source",
                                         f"dir:{args.replay}", "--fps", str(rate), "--loop", "--wait-for-subscriber",
                                         "10", "--ipc-prefix", prefix], env=env, stderr=subprocess.DEVNULL)
                       for c in range(k)]
            cpu0, t0 = cpu_seconds(agent.pid), time.monotonic()
            outputs = [w.communicate()[0] for w in watches]
            cpu1, t1 = cpu_seconds(agent.pid), time.monotonic()
            rss = peak_rss_mb(agent.pid)
            dropped = dropped_items(port)
        finally:
            for p in bridges + watches:
                if p.poll() is None:
                    p.terminate()
            for p in bridges + watches:
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    share = None
    for line in open(log_path):
        if "encoder_share" in line:
            record = json.loads(line)
            share = record.get("encoder_share", record.get("fields", {}).get("encoder_share"))
    verdicts = [[json.loads(l) for l in out.splitlines() if l.strip()] for out in outputs]
    return verdicts, (cpu1 - cpu0) / (t1 - t0), rss, dropped, share


def judge(verdicts, windows, budget_ms):
    """(passed, why, first-revision latencies after each camera's warm-up window). Besides the budget, the latency
    must not climb from the first measured window to the last by more than a tenth of the budget: an encoder that
    cannot keep up grows a backlog (the frame queues hold 2N frames before they drop any), which a short run shows
    as a rising latency long before one exceeds the window period. A backlog delays every camera, so what is judged
    is each window's least latency over the cameras: one camera's own latency also moves with the order in which
    the encoder takes the cameras whose windows closed at the same moment (up to K embeddings apart), which is not
    a backlog."""
    latencies, why, by_window = [], [], []
    for c, vs in enumerate(verdicts):
        first = sorted((v for v in vs if v["revision"] == 1), key=lambda v: v["window_id"])[1:]
        ids = [v["window_id"] for v in first]
        if len(first) < windows:
            why.append(f"cam{c}: {len(first)} of {windows} windows")
        if ids and ids != list(range(ids[0], ids[0] + len(ids))):
            why.append(f"cam{c}: windows missing ({ids})")
        own = [v["latency"]["total_ms"] for v in first]
        for i, latency in enumerate(own):
            if i == len(by_window):
                by_window.append([])
            by_window[i].append(latency)
        latencies += own
    least = [min(w) for w in by_window]
    if len(least) >= 2 and least[-1] - least[0] > budget_ms / 10:
        why.append(f"latency climbing: every camera's ({least[0]:.0f} → {least[-1]:.0f} ms at the least)")
    late = [l for l in latencies if l > budget_ms]
    if late:
        why.append(f"{len(late)} windows over {budget_ms:.0f} ms (worst {max(late):.0f} ms)")
    return not why, "; ".join(why), latencies


def capacity(args, model, index, mode, rate, env, work):
    n = frames_per_window(args.dataset, args.operation, rate)
    budget_ms = 1000.0 * n / rate
    results = {}

    def run(k):
        verdicts, cpu, rss, dropped, share = trial(args, model, index, mode, rate, k, n, work, env)
        ok, why, lat = judge(verdicts, args.windows, budget_ms)
        if dropped:
            ok, why = False, (why + "; " if why else "") + f"{dropped:.0f} items dropped"
        results[k] = {"ok": ok, "why": why, "lat": lat, "cpu": cpu, "rss": rss, "share": share}
        print(json.dumps({"trial": {"mode": mode, "rate_hz": rate, "cameras": k, "passed": ok, "why": why,
                                    "p99_ms": round(pct(lat, 99), 1) if lat else None}}), flush=True)
        return ok

    good, bad, k = 0, None, 1
    while k <= args.max_cameras:
        if run(k):
            good, k = k, k * 2
        else:
            bad = k
            break
    if bad is None and good < args.max_cameras:
        if run(args.max_cameras):
            good = args.max_cameras
        else:
            bad = args.max_cameras
    while bad is not None and bad - good > 1:
        mid = (good + bad) // 2
        if run(mid):
            good = mid
        else:
            bad = mid
    # The check's share for one camera: the agent's logged share over its K cameras, median over the trials.
    shares = [r["share"] / k for k, r in results.items() if r["share"]]
    share1 = statistics.median(shares) if shares else None
    tight = max([k for k, r in results.items() if r["ok"] and pct(r["lat"], 99) <= args.bound_ms], default=0)
    best = results.get(good)
    row = {"bench": "capacity", "mode": mode, "rate_hz": rate, "frames_per_window": n, "budget_ms": budget_ms,
           "cameras": good, "capped": bad is None, f"cameras_p99_under_{int(args.bound_ms)}ms": tight,
           "p50_ms": round(pct(best["lat"], 50), 1) if best else None,
           "p99_ms": round(pct(best["lat"], 99), 1) if best else None,
           "cpu_cores": round(best["cpu"], 2) if best else None,
           "peak_rss_mb": round(best["rss"], 0) if best else None,
           "encoder_share_per_camera": round(share1, 5) if share1 else None,
           "check_accepts": int(0.8 / share1) if share1 else None,
           "check_saturates": int(1.0 / share1) if share1 else None,
           "first_failure": results[bad]["why"] if bad is not None else None}
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bins", required=True, help="folder of failrag-agent and failrag-camera-bridge")
    ap.add_argument("--model", required=True, help="the f32 ONNX image encoder (int8: `model quantize` makes it)")
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--replay", required=True, help="a folder of frames the bridges loop")
    ap.add_argument("--operation", required=True)
    ap.add_argument("--modes", default="composite,frames,both")
    ap.add_argument("--rates", default="0.5,2.5", help="the operation's rate gradations to run (in the dataset)")
    ap.add_argument("--precisions", default="f32,int8")
    ap.add_argument("--windows", type=int, default=3, help="windows per camera after the warm-up one")
    ap.add_argument("--max-cameras", type=int, default=16)
    ap.add_argument("--bound-ms", type=float, default=1000.0, help="the tighter latency bound of the second column")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--embed-batch", type=int, choices=(1, 2, 4, 8), default=1,
                    help="the agent's `embed_batch`: most queued frames embedded in one pass (frame modes)")
    ap.add_argument("--tract-matmul", action="store_true",
                    help="the agent's `tract_matmul = true`: the matmuls on tract's kernels (what an aarch64 PC runs)")
    ap.add_argument("--isa", choices=sorted(ISA_ENV), default="best", help="avx2: the AVX2 kernels on a CPU with more")
    args = ap.parse_args()
    env = dict(os.environ, FAILRAG_LOG="warn", **ISA_ENV[args.isa])
    work = tempfile.mkdtemp(prefix="capacity-")
    print(json.dumps({"cpu": cpu_name(), "flags": cpu_flags(), "cores": os.cpu_count(), "isa": args.isa}), flush=True)
    rows = []
    for precision in args.precisions.split(","):
        model = os.path.abspath(args.model)
        if precision == "int8":
            q = os.path.join(work, "model-int8.onnx")
            subprocess.run([f"{args.bins}/failrag-agent", "model", "quantize", model, "--output", q], check=True,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
            model = q
        index = os.path.join(work, f"{precision}.fidx")
        subprocess.run([f"{args.bins}/failrag-agent", "index", "build", "--dataset", args.dataset, "--model", model,
                        "--out", index, "--frame-vectors"], check=True, stderr=subprocess.DEVNULL, env=env)
        for mode in args.modes.split(","):
            for rate in (float(r) for r in args.rates.split(",")):
                row = dict(capacity(args, model, index, mode, rate, env, work), precision=precision, isa=args.isa,
                           embed_batch=args.embed_batch, tract_matmul=args.tract_matmul)
                print(json.dumps(row), flush=True)
                rows.append(row)
    shutil.rmtree(work, ignore_errors=True)
    bound = f"cameras_p99_under_{int(args.bound_ms)}ms"
    print(f"\n| precision | mode | rate (N) | cameras | K at p99 ≤ {args.bound_ms / 1000:g} s | p50 / p99 | CPU | peak RSS "
          f"| check accepts / saturates |\n|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        cams = f"{r['cameras']}{'+' if r['capped'] else ''}"
        rss = f"{r['peak_rss_mb']:.0f} MB" if r["peak_rss_mb"] is not None else "–"
        print(f"| {r['precision']} | {r['mode']} | {r['rate_hz']:g} Hz ({r['frames_per_window']}) | {cams} | "
              f"{r[bound]} | {r['p50_ms']} / {r['p99_ms']} ms | {r['cpu_cores']} cores | {rss} | "
              f"{r['check_accepts']} / {r['check_saturates']} |")


if __name__ == "__main__":
    main()
