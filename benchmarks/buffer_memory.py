"""Replay-buffer memory against the raw float32 payload it stores, measured in one run.

    python benchmarks/buffer_memory.py [--transitions 1000000] [--obs-dim 60] [--action-dim 7]

Fills a TransitionRingBuffer (Lift's dims by default) with chunked episodes and prints the
resident-memory growth of this process against the raw float32 arrays (obs, next obs,
action, reward) of the same transitions:

    ratio buffer_rss/raw_float32: 1.07
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rllib_models.replay_buffer import TransitionRingBuffer  # noqa: E402


def rss_bytes() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--transitions", type=int, default=1_000_000)
    parser.add_argument("--obs-dim", type=int, default=60)
    parser.add_argument("--action-dim", type=int, default=7)
    parser.add_argument("--episode-length", type=int, default=500)
    args = parser.parse_args()
    n, d, a, length = args.transitions, args.obs_dim, args.action_dim, args.episode_length
    rng = np.random.default_rng(0)
    chunk = rng.standard_normal((length + 1, d)).astype(np.float32)
    actions = rng.uniform(-1, 1, (length, a)).astype(np.float32)
    before = rss_bytes()
    buf = TransitionRingBuffer(n, d, a)
    for episode in range(n // length):
        done = np.zeros(length, bool)
        done[-1] = True
        buf.add(chunk[:-1], actions, np.ones(length, np.float32), chunk[1:], np.zeros(length, bool),
                done, np.full(length, episode), np.arange(length))
    grown = rss_bytes() - before
    raw = n * (2 * d + a + 1) * 4
    print(f"transitions={len(buf):,} obs_dim={d} action_dim={a}")
    print(f"raw float32 payload {raw / 2**20:8.1f} MiB (obs, next obs, action, reward)")
    print(f"buffer arrays       {buf.nbytes / 2**20:8.1f} MiB (+ episode id, step, links, flags)")
    print(f"process RSS growth  {grown / 2**20:8.1f} MiB")
    print(f"ratio buffer_rss/raw_float32: {grown / raw:.2f}")


if __name__ == "__main__":
    main()
