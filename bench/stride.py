#!/usr/bin/env python3
"""Overlapping windows against tumbling ones (issue #19, item 4), on the real bridge and agent.

For stride N (tumbling, the paper's) and stride 1: verdicts per minute, and the time from an event on camera — the
first frame of a replayed failure scenario — to the first verdict that names that scenario (publish time minus the
event frame's capture time). The replay is the bundled one (three scenarios of N frames each, looping, at the
sampling rate), so the event times are known from the frames' sequence numbers. Stride N is the peer.

    python3 bench/stride.py --bins BIN_DIR [--seconds 40]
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
SCENARIOS = ["normal", "box_dropped", "box_upside_down"]
N, RATE = 6, 2.5


def run(bins, index, stride, seconds, work):
    prefix = f"frstride{os.getpid()}s{stride}_"
    config = os.path.join(work, f"agent-{stride}.toml")
    model = os.path.join(ROOT, "tests/fixtures/models/clip-vit-tiny-untrained-random-init.onnx")
    with open(config, "w") as f:
        f.write(f'model = "{model}"\nindex = "{index}"\nipc_prefix = "{prefix}"\nthreads = 2\n'
                f'[[camera]]\nname = "bench"\noperation = "pick_place"\nrate_hz = {RATE}\nstride = {stride}\n')
    env = dict(os.environ, FAILRAG_LOG="warn")
    replay = os.path.join(ROOT, "tests/fixtures/replay/pick_place")
    with deployment.agent(bins, config, prefix, env, describe=f" at stride {stride}"):
        verdicts, _, _ = deployment.replay(bins, "bench", prefix, replay, RATE, ["--timeout", str(seconds)], env)
    if len(verdicts) < 3:
        sys.exit(f"stride {stride}: only {len(verdicts)} verdicts")
    return verdicts


def measure(verdicts, seconds):
    """(verdicts per minute, median and max seconds from a failure's first frame to the first verdict naming it)."""
    first_seq = verdicts[0]["window"]["first_sequence"]  # the replay's first frame: scenario 0's first
    span_s = (verdicts[-1]["window"]["end_wall_ns"] - verdicts[0]["window"]["end_wall_ns"]) / 1e9
    per_minute = (len(verdicts) - 1) / span_s * 60 if span_s > 0 else float("nan")
    delays = []
    last_seq = max(v["window"]["last_sequence"] for v in verdicts)
    block = 0
    while first_seq + (block + 1) * N <= last_seq:
        scenario = SCENARIOS[block % 3]
        event_seq = first_seq + block * N
        block += 1
        if scenario == "normal":
            continue
        for v in verdicts:
            w = v["window"]
            winner = (v.get("retrieval") or {}).get("winner")
            if w["last_sequence"] >= event_seq and winner == scenario:
                # The event frame was captured (last_sequence - event_seq) periods before the window's last frame.
                published_after_last_s = v["latency"]["total_ms"] / 1e3
                delays.append((w["last_sequence"] - event_seq) / RATE + published_after_last_s)
                break
    if not delays:
        return per_minute, float("nan"), float("nan"), 0
    return per_minute, statistics.median(delays), max(delays), len(delays)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bins", required=True)
    ap.add_argument("--seconds", type=float, default=40)
    args = ap.parse_args()
    work = tempfile.mkdtemp(prefix="frstride-")
    index = os.path.join(work, "fixture.fidx")
    subprocess.run([f"{args.bins}/failrag-agent", "index", "build", "--dataset",
                    os.path.join(ROOT, "tests/fixtures/dataset"), "--model",
                    os.path.join(ROOT, "tests/fixtures/models/clip-vit-tiny-untrained-random-init.onnx"),
                    "--out", index], check=True, stderr=subprocess.DEVNULL)
    results = {}
    for stride in [N, 1]:
        results[stride] = measure(run(args.bins, index, stride, args.seconds, work), args.seconds)
    (peer_pm, peer_med, peer_max, peer_n), (ours_pm, ours_med, ours_max, ours_n) = results[N], results[1]
    for bench, ours, peer, unit in [("stride-1-verdicts-per-minute", ours_pm, peer_pm, "verdicts/min"),
                                    ("stride-1-event-to-verdict-median", ours_med, peer_med, "s"),
                                    ("stride-1-event-to-verdict-max", ours_max, peer_max, "s")]:
        print(json.dumps({"bench": bench, "ours": round(ours, 3), "peer": f"stride {N}", "peer_value": round(peer, 3),
                          "unit": unit, "ratio": round(ours / peer, 3) if peer else None,
                          "events": {"ours": ours_n, "peer": peer_n}}), flush=True)


if __name__ == "__main__":
    main()
