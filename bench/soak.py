#!/usr/bin/env python3
"""Soak with fault injection: the real bridge, agent and Ollama emulator for M minutes, faults on a schedule.

Faults: the VLM host flapping (its fault switched among healthy, busy, hanging, garbage answers, stalls) and killed
and restarted; the bridge killed with SIGKILL and restarted; the index hot-swapped by rename; bursts of 30 fps.
Every 10 s it samples the agent's resident memory, file descriptors and threads and the deployment's /dev/shm
entries. At the end it accounts for every window: each window id seen has a final revision, and ids missing entirely
are at most what the agent counted as dropped or discarded. Prints JSON lines (the summary last), writes
samples.csv and, with matplotlib, soak.png into --out. Exit status 1 when a goal is missed:
RSS growth after warm-up >= 5 %, fd/thread/shm growth, a window without its final revision, an unexplained gap.

  python3 bench/soak.py --bins $CARGO_TARGET_DIR/debug --minutes 60 --out soak-60
"""
import argparse, csv, json, os, re, shutil, signal, socket, subprocess, sys, tempfile, time, urllib.request

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FAULTS = ["none", "busy", "none", "hang", "none", "malformed-json", "none", "stall", "none", "crash", "none"]


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def proc_status(pid, key):
    try:
        for line in open(f"/proc/{pid}/status"):
            if line.startswith(key + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def fds(pid):
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None


def shm(prefix):
    return sum(1 for n in os.listdir("/dev/shm") if n.startswith(prefix))


class Deployment:
    def __init__(self, args, work):
        self.args, self.work = args, work
        self.prefix = f"frsoak{os.getpid()}_"
        self.camera = f"soak{os.getpid() % 100000}"
        bins = os.path.join(work, "bin")
        os.makedirs(bins)
        # Copies: a rebuild during a long soak must not swap the binaries a restart picks up.
        for b in ["failrag-agent", "failrag-camera-bridge", "failrag-ollama-emulator"]:
            shutil.copy2(os.path.join(args.bins, b), bins)
        self.bin = lambda name: os.path.join(bins, name)
        model = os.path.join(ROOT, "tests/fixtures/models/clip-vit-tiny-untrained-random-init.onnx")
        dataset = os.path.join(ROOT, "tests/fixtures/dataset")
        self.index = os.path.join(work, "live.fidx")
        self.variants = [os.path.join(work, "a.fidx"), os.path.join(work, "b.fidx")]
        for out, extra in zip(self.variants, [[], ["--f16"]]):
            subprocess.run([self.bin("failrag-agent"), "index", "build", "--dataset", dataset, "--model", model,
                            "--out", out] + extra, check=True, stderr=subprocess.DEVNULL)
        shutil.copy(self.variants[0], self.index)
        self.port = free_port()
        self.config = os.path.join(work, "agent.toml")
        with open(self.config, "w") as f:
            f.write(f'model = "{model}"\nindex = "{self.index}"\nipc_prefix = "{self.prefix}"\nstats_every_s = 10\n'
                    f'[vlm]\nurl = "http://127.0.0.1:{self.port}"\nmodel = "qwen2.5vl:7b"\ndeadline_s = 3\n'
                    f'first_byte_timeout_s = 1.5\nchunk_timeout_s = 1\nretry_initial_s = 1\nretry_max_s = 5\n'
                    f'[[camera]]\nname = "{self.camera}"\noperation = "pick_place"\nrate_hz = 2.5\ntop_k = 3\n'
                    f'unknown_margin = 0.00005\n')
        self.logs = {n: open(os.path.join(work, f"{n}.log"), "ab") for n in ["agent", "bridge", "emulator"]}
        self.emulator = self.agent = self.bridge = self.watch = None

    def start_emulator(self):
        self.emulator = subprocess.Popen([self.bin("failrag-ollama-emulator"), "--listen", f"127.0.0.1:{self.port}",
                                          "--delay-first-byte", "4", "--stall", "3"],
                                         stdout=subprocess.DEVNULL, stderr=self.logs["emulator"])
        deadline = time.time() + 10
        while time.time() < deadline:
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=0.5).close()
                return
            except OSError:
                time.sleep(0.1)

    def set_fault(self, fault):
        req = urllib.request.Request(f"http://127.0.0.1:{self.port}/emulator/fault",
                                     data=json.dumps({"fault": fault}).encode(), method="POST")
        try:
            urllib.request.urlopen(req, timeout=2).read()
        except OSError:
            pass  # the host is down at the moment: that is a fault too

    def start_agent(self):
        env = dict(os.environ, FAILRAG_LOG="info")
        self.agent = subprocess.Popen([self.bin("failrag-agent"), "run", "--config", self.config],
                                      stdout=subprocess.DEVNULL, stderr=self.logs["agent"], env=env)

    def start_watch(self, out):
        self.watch = subprocess.Popen([self.bin("failrag-agent"), "watch", "--camera", self.camera, "--ipc-prefix",
                                       self.prefix], stdout=open(out, "w"), stderr=subprocess.DEVNULL)

    def start_bridge(self, fps):
        replay = os.path.join(ROOT, "tests/fixtures/replay/pick_place")
        self.bridge = subprocess.Popen([self.bin("failrag-camera-bridge"), "--camera", self.camera, "--source",
                                        f"dir:{replay}", "--fps", str(fps), "--loop", "--ipc-prefix", self.prefix],
                                       stdout=subprocess.DEVNULL, stderr=self.logs["bridge"])

    def stop(self):
        for p in [self.bridge, self.watch, self.agent, self.emulator]:
            if p and p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in [self.bridge, self.watch, self.agent, self.emulator]:
            if p:
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()


def schedule(minutes):
    """Periods in seconds: (VLM fault rotation, emulator restart, bridge SIGKILL, index swap, 30 fps burst)."""
    if minutes < 10:
        return dict(fault=15, host=100, kill=60, swap=40, burst=130, burst_len=15)
    return dict(fault=30, host=240, kill=180, swap=120, burst=300, burst_len=20)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bins", required=True, help="folder with failrag-agent, failrag-camera-bridge, failrag-ollama-emulator")
    ap.add_argument("--minutes", type=float, default=3)
    ap.add_argument("--out", default=None, help="where samples.csv, soak.png and the logs go (default: a temp dir)")
    ap.add_argument("--warmup-s", type=float, default=None, help="seconds before memory is taken as the baseline")
    args = ap.parse_args()
    work = tempfile.mkdtemp(prefix="failrag-soak-")
    out = args.out or work
    os.makedirs(out, exist_ok=True)
    d = Deployment(args, work)
    period = schedule(args.minutes)
    warmup = args.warmup_s if args.warmup_s is not None else min(120.0, args.minutes * 60 * 0.2)
    verdicts = os.path.join(work, "verdicts.jsonl")
    events = []
    samples = []
    try:
        d.start_emulator()
        d.start_agent()
        time.sleep(3)
        d.start_watch(verdicts)
        time.sleep(0.5)
        d.start_bridge(2.5)
        start = time.time()
        end = start + args.minutes * 60
        next_sample = start
        last = {k: start for k in period}
        fault_i, swap_i, burst_until, host_down_until = 0, 0, None, None
        while time.time() < end:
            now = time.time()
            t = now - start
            if d.agent.poll() is not None:
                events.append((t, f"agent exited with {d.agent.returncode}"))
                break
            if now - last["fault"] >= period["fault"]:
                last["fault"] = now
                fault_i += 1
                d.set_fault(FAULTS[fault_i % len(FAULTS)])
                events.append((t, f"vlm fault {FAULTS[fault_i % len(FAULTS)]}"))
            if host_down_until is None and now - last["host"] >= period["host"]:
                last["host"] = now
                d.emulator.kill()
                d.emulator.wait()
                host_down_until = now + 20
                events.append((t, "vlm host killed"))
            if host_down_until is not None and now >= host_down_until:
                host_down_until = None
                d.start_emulator()
                events.append((t, "vlm host back"))
            if now - last["kill"] >= period["kill"] and burst_until is None:
                last["kill"] = now
                d.bridge.kill()
                d.bridge.wait()
                time.sleep(1)
                d.start_bridge(2.5)
                events.append((t, "bridge SIGKILL and restart"))
            if now - last["swap"] >= period["swap"]:
                last["swap"] = now
                swap_i += 1
                tmp = d.index + ".next"
                shutil.copy(d.variants[swap_i % 2], tmp)
                os.rename(tmp, d.index)
                events.append((t, f"index swapped to {os.path.basename(d.variants[swap_i % 2])}"))
            if burst_until is None and now - last["burst"] >= period["burst"]:
                last["burst"] = now
                d.bridge.send_signal(signal.SIGTERM)
                d.bridge.wait()
                d.start_bridge(30)
                burst_until = now + period["burst_len"]
                events.append((t, "burst of 30 fps"))
            if burst_until is not None and now >= burst_until:
                burst_until = None
                d.bridge.send_signal(signal.SIGTERM)
                d.bridge.wait()
                d.start_bridge(2.5)
                events.append((t, "burst over"))
            if now >= next_sample:
                next_sample += 10
                pid = d.agent.pid
                samples.append(dict(t_s=round(t, 1), rss_kb=proc_status(pid, "VmRSS"), fds=fds(pid),
                                    threads=proc_status(pid, "Threads"), shm=shm(d.prefix)))
            time.sleep(0.2)
    finally:
        d.stop()
    agent_alive_to_end = not any("agent exited" in e[1] for e in events)
    with open(os.path.join(out, "samples.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["t_s", "rss_kb", "fds", "threads", "shm"])
        w.writeheader()
        w.writerows(samples)
    with open(os.path.join(out, "events.txt"), "w") as f:
        f.writelines(f"{t:8.1f} s  {e}\n" for t, e in events)
    for name in ["agent.log", "bridge.log", "emulator.log"]:
        if out != work:
            shutil.copy(os.path.join(work, name), os.path.join(out, name))

    # Every window: a final revision; ids never seen at all are what the agent dropped or discarded.
    finals, seen = set(), set()
    for line in open(verdicts):
        try:
            v = json.loads(line)
        except ValueError:
            continue
        seen.add(v["window_id"])
        if v.get("final"):
            finals.add(v["window_id"])
    # The last windows may still be in the VLM when the soak stops: they are not counted against it.
    last_id = max(seen) if seen else 0
    without_final = sorted(i for i in seen if i not in finals and i < last_id - 2)
    missing = sorted(set(range(1, last_id + 1)) - seen) if seen else []
    agent_log = open(os.path.join(work, "agent.log"), errors="replace").read()
    counters = re.findall(r"pipeline counters.*", agent_log)
    def field(line, key):
        m = re.search(rf"\b{key}=(\d+)", line)
        return int(m.group(1)) if m else 0
    dropped = field(counters[-1], "dropped_windows") if counters else 0
    discarded = field(counters[-1], "windows_discarded") if counters else 0
    unexplained = max(0, len(missing) - dropped)

    after = [s for s in samples if s["t_s"] >= warmup and s["rss_kb"]]
    summary = dict(bench="soak", minutes=args.minutes, windows=last_id, windows_with_final=len(finals),
                   without_final=len(without_final), missing=len(missing), dropped=dropped, discarded=discarded,
                   unexplained_gaps=unexplained, faults=len(events), agent_alive=agent_alive_to_end)
    ok = agent_alive_to_end and not without_final and unexplained == 0 and last_id > 0
    if len(after) >= 6:
        third = len(after) // 3
        median = lambda vals: sorted(vals)[len(vals) // 2]
        first_rss = median([s["rss_kb"] for s in after[:third]])
        last_rss = median([s["rss_kb"] for s in after[-third:]])
        summary["rss_mb_after_warmup"] = round(first_rss / 1024, 1)
        summary["rss_mb_end"] = round(last_rss / 1024, 1)
        summary["rss_growth_pct"] = round(100 * (last_rss - first_rss) / first_rss, 2)
        ok &= summary["rss_growth_pct"] < 5
        for key in ["fds", "threads", "shm"]:
            # A leak is a trend: the last third's median above the first third's highest (a VLM call thread or
            # socket alive at one sample and not the next is not one).
            first_max = max(s[key] for s in after[:third])
            last_median = median([s[key] for s in after[-third:]])
            summary[f"{key}_first_third_max"], summary[f"{key}_last_third_median"] = first_max, last_median
            ok &= last_median <= first_max
    else:
        ok = False
        summary["error"] = "too few samples after warm-up"
    summary["ok"] = ok
    for t, e in events:
        print(json.dumps({"t_s": round(t, 1), "event": e}))
    print(json.dumps(summary))
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, axes = plt.subplots(4, 1, figsize=(9, 8), sharex=True)
        ts = [s["t_s"] / 60 for s in samples]
        for ax, key, label in zip(axes, ["rss_kb", "fds", "threads", "shm"],
                                  ["resident MB", "open fds", "threads", "/dev/shm entries"]):
            vals = [(s[key] or 0) / (1024 if key == "rss_kb" else 1) for s in samples]
            ax.plot(ts, vals)
            ax.set_ylabel(label)
            for t, e in events:
                if "SIGKILL" in e or "host killed" in e or "burst of" in e:
                    ax.axvline(t / 60, color="grey", alpha=0.25, lw=0.8)
        axes[-1].set_xlabel("minutes (grey: bridge killed, VLM host killed, 30 fps burst)")
        fig.suptitle(f"failrag soak, {args.minutes:g} min: agent resources under fault injection")
        fig.tight_layout()
        fig.savefig(os.path.join(out, "soak.png"), dpi=90)
    except ImportError:
        print("matplotlib not installed: no soak.png", file=sys.stderr)
    shutil.rmtree(work, ignore_errors=True)
    # iceoryx2's per-prefix node counter outlives the processes by design; this run's prefix is its own.
    for n in os.listdir("/dev/shm"):
        if n.startswith(d.prefix):
            try:
                os.remove(os.path.join("/dev/shm", n))
            except OSError:
                pass
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
