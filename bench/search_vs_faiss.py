#!/usr/bin/env python3
"""Exact top-k search: failrag-index against faiss-cpu (IndexFlatIP / IndexFlatL2) and numpy, same vectors, same
queries, same run, one thread each, in alternating rounds (medians over all queries of all rounds). For each
comparison one JSON line:
{"bench": ..., "ours": X, "peer": ..., "peer_value": Y, "unit": "ms", "ratio": X/Y}  (ratio < 1: ours is faster).

    python3 bench/search_vs_faiss.py --example target/debug/examples/search_bench [--sizes 10000,100000,1000000]
"""
import argparse
import json
import os
import statistics
import subprocess
import tempfile
import time

import numpy as np


def timed(fn, queries):
    fn(queries[0])
    times = []
    results = []
    for q in queries:
        t = time.perf_counter()
        results.append(fn(q))
        times.append((time.perf_counter() - t) * 1e3)
    return times, results


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--example", required=True, help="path to the search_bench example binary")
    ap.add_argument("--sizes", default="10000,100000,1000000")
    ap.add_argument("--dim", type=int, default=512)
    ap.add_argument("--k", type=int, default=5)
    ap.add_argument("--queries", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds of all engines")
    a = ap.parse_args()
    import faiss
    faiss.omp_set_num_threads(1)
    try:
        from threadpoolctl import threadpool_limits
        threadpool_limits(1)
    except ImportError:
        pass
    rng = np.random.default_rng(11)
    rows = []
    for n in [int(s) for s in a.sizes.split(",")]:
        x = rng.standard_normal((n, a.dim), dtype=np.float32)
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        q = rng.standard_normal((a.queries, a.dim), dtype=np.float32)
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        with tempfile.TemporaryDirectory() as tmp:
            xf, qf = os.path.join(tmp, "x.f32"), os.path.join(tmp, "q.f32")
            x.astype("<f4").tofile(xf)
            q.astype("<f4").tofile(qf)
            ip, l2 = faiss.IndexFlatIP(a.dim), faiss.IndexFlatL2(a.dim)
            ip.add(x)
            l2.add(x)
            norms2 = (x * x).sum(axis=1)
            k = a.k

            def np_ip(v):
                s = x @ v
                top = np.argpartition(-s, k)[:k]
                return top[np.argsort(-s[top])]

            def np_l2(v):
                d = norms2 - 2.0 * (x @ v)
                top = np.argpartition(d, k)[:k]
                return top[np.argsort(d[top])]

            peer_fns = {"cosine": {"faiss-cpu": lambda v: ip.search(v[None, :], k)[1][0], "numpy": np_ip},
                        "l2": {"faiss-cpu": lambda v: l2.search(v[None, :], k)[1][0], "numpy": np_l2}}
            ours_procs = {e: subprocess.Popen([a.example, xf, qf, str(a.dim), e, str(k), tmp], stdin=subprocess.PIPE,
                                              stdout=subprocess.PIPE, text=True) for e in ("f32", "f16")}
            # Rounds alternate the engines so that the machine's drift (memory bandwidth moves by tens of percent
            # over minutes on shared hosts) hits them alike; medians over all queries of all rounds.
            times = {}
            results = {}
            for _ in range(a.rounds):
                for metric in ("cosine", "l2"):
                    for peer, fn in peer_fns[metric].items():
                        t, r = timed(fn, q)
                        times.setdefault((metric, peer), []).extend(t)
                        results[(metric, peer)] = r
                    for element, proc in ours_procs.items():
                        proc.stdin.write(metric + "\n")
                        proc.stdin.flush()
                        reply = json.loads(proc.stdout.readline())
                        times.setdefault((metric, element), []).extend(reply["times_ms"])
                        results[(metric, element)] = reply["results"]
            for proc in ours_procs.values():
                proc.stdin.close()
                if proc.wait() != 0:
                    raise SystemExit("search_bench failed")
            for element in ("f32", "f16"):
                for metric in ("cosine", "l2"):
                    ours = statistics.median(times[(metric, element)])
                    # Agreement with faiss on the nearest entry (f16 rounding may reorder near-ties further down).
                    faiss_first = [int(r[0]) for r in results[(metric, "faiss-cpu")]]
                    agree = sum(1 for o, f in zip(results[(metric, element)], faiss_first) if o and o[0] == f) / len(faiss_first)
                    for peer in ("faiss-cpu", "numpy"):
                        value = statistics.median(times[(metric, peer)])
                        row = {"bench": f"search_{element}_{metric}_n{n}_k{k}", "ours": round(ours, 4),
                               "peer": peer, "peer_value": round(value, 4), "unit": "ms",
                               "ratio": round(ours / value, 3), "top1_agreement": agree}
                        print(json.dumps(row), flush=True)
                        rows.append(row)
            # f16 reads half the bytes: how much of the f32 time it takes.
            for metric in ("cosine", "l2"):
                f16, f32 = statistics.median(times[(metric, "f16")]), statistics.median(times[(metric, "f32")])
                print(json.dumps({"bench": f"search_f16_vs_f32_{metric}_n{n}_k{k}", "ours": round(f16, 4),
                                  "peer": "failrag-index-f32", "peer_value": round(f32, 4), "unit": "ms",
                                  "ratio": round(f16 / f32, 3)}), flush=True)
        del x
    return rows


if __name__ == "__main__":
    main()
