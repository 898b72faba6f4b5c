"""The product's processes for the benchmarks that run it whole: an agent from a config, the bridge replaying a
folder into it, and the verdicts `failrag-agent watch` prints. Shared by stride.py, retrieval_modes.py and latency.py."""

import contextlib
import json
import os
import subprocess
import sys
import time


def remove_shm(prefix):
    """iceoryx2 keeps a per-prefix node counter in /dev/shm after every process has gone: remove this run's files."""
    for name in os.listdir("/dev/shm"):
        if name.startswith(prefix):
            os.remove(os.path.join("/dev/shm", name))


@contextlib.contextmanager
def agent(bins, config, prefix, env, stderr=subprocess.DEVNULL, describe=""):
    """`failrag-agent run --config CONFIG`, given 3 s to open its services; stopped (SIGTERM) and its shared memory
    removed on the way out. An agent that exits at once ends the benchmark with its log."""
    process = subprocess.Popen([f"{bins}/failrag-agent", "run", "--config", config], env=env, stderr=stderr, text=True)
    try:
        time.sleep(3.0)
        if process.poll() is not None:
            log = process.stderr.read() if process.stderr else ""
            sys.exit(f"the agent exited{describe}: {log}")
        yield process
    finally:
        process.terminate()
        try:
            # An overloaded agent finishes what its queues hold before it exits: give it a minute, then kill it.
            process.wait(60)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(10)
        remove_shm(prefix)


def replay(bins, camera, prefix, folder, fps, watch_args, env, around=None):
    """The bridge replays `folder` (looping, at `fps`) while a watch prints verdicts until its `watch_args` (--count,
    --timeout) end it. Returns the verdicts, and `around()` called when the bridge has started and when the watch
    ended (for a CPU or clock reading)."""
    watch = subprocess.Popen([f"{bins}/failrag-agent", "watch", "--camera", camera, "--ipc-prefix", prefix, *watch_args],
                             stdout=subprocess.PIPE, env=env, text=True)
    time.sleep(0.5)
    bridge = subprocess.Popen([f"{bins}/failrag-camera-bridge", "--camera", camera, "--source", f"dir:{folder}",
                               "--fps", str(fps), "--loop", "--wait-for-subscriber", "10", "--ipc-prefix", prefix],
                              env=env, stderr=subprocess.DEVNULL)
    before = around() if around else None
    out, _ = watch.communicate()
    after = around() if around else None
    bridge.terminate()
    bridge.wait(10)
    return [json.loads(l) for l in out.splitlines() if l.strip()], before, after
