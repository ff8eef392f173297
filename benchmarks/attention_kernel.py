"""The fusion's attention on the CPU: torch's SDPA against the written-out softmax(Q K^T) V,
in one process, alternating (the choice in ``rllib_models/fusion.py``).

    python benchmarks/attention_kernel.py [--batch 256] [--tokens 32] [--embed 16] [--rounds 9]

Times forward+backward (the critic step's fusion) and forward without gradients (the TD
target's two fusions) in process CPU time, medians over the rounds:

    ratio explicit/sdpa cpu_ms (forward+backward): 0.78
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import torch
import torch.nn.functional as F


def sdpa(q, k, v):
    return F.scaled_dot_product_attention(q, k, v)


def sdpa_4d(q, k, v):
    return F.scaled_dot_product_attention(q[:, None], k[:, None], v[:, None])[:, 0]


def explicit(q, k, v):
    return torch.softmax(q @ k.transpose(1, 2) / math.sqrt(q.shape[-1]), dim=-1) @ v


KERNELS = {"sdpa": sdpa, "sdpa_4d": sdpa_4d, "explicit": explicit}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--tokens", type=int, default=32)
    parser.add_argument("--embed", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=9)
    parser.add_argument("--calls", type=int, default=20)
    args = parser.parse_args()
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(args.batch, args.tokens, args.embed, generator=g, requires_grad=True)
               for _ in range(3))
    grad_out = torch.randn(args.batch, args.tokens, args.embed, generator=g)
    reference = explicit(q, k, v)
    for fn in KERNELS.values():
        torch.testing.assert_close(fn(q, k, v), reference, rtol=1e-5, atol=1e-5)
    print(f"batch {args.batch}, {args.tokens} tokens, embed {args.embed}, 1 thread")
    for mode in ("forward+backward", "forward, no grad"):
        ms: dict[str, list[float]] = {name: [] for name in KERNELS}
        for _ in range(args.rounds):
            for name, fn in KERNELS.items():
                c0 = time.process_time()
                for _ in range(args.calls):
                    if mode == "forward+backward":
                        (fn(q, k, v) * grad_out).sum().backward()
                    else:
                        with torch.no_grad():
                            fn(q, k, v)
                ms[name].append(1e3 * (time.process_time() - c0) / args.calls)
        med = {name: statistics.median(x) for name, x in ms.items()}
        print(f"{mode}: " + ", ".join(f"{n} {m:.2f} ms" for n, m in med.items()))
        print(f"ratio explicit/sdpa cpu_ms ({mode}): {med['explicit'] / med['sdpa']:.2f}")


if __name__ == "__main__":
    main()
