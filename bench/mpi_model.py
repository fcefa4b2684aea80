#!/usr/bin/env python3
"""Expected data-parallel efficiency of a training step from a ring-allreduce
model (docs/distributed.md).

A ring allreduce of B bytes over N ranks sends and receives 2 (N-1)/N x B
bytes per rank in 2 (N-1) messages:

    T_comm(N) = 2 (N-1)/N x B / bandwidth + 2 (N-1) x latency

The gradient buckets are reduced while the backward pass runs (about
`backward_fraction` of a step's compute), so only what is left of T_comm
after the backward pass shows:

    exposed   = max(0, T_comm - backward_fraction x T_compute)
    efficiency = T_compute / (T_compute + exposed)

T_compute is per-rank batch x seconds per image. Communication stays hidden
from the per-rank batch b >= T_comm / (backward_fraction x seconds per image).

Usage: bench/mpi_model.py --bytes 160e6 --image-seconds 2.9 [--image-seconds 0.0064 ...]
       [--batch 12] [--ranks 8 64 512] [--gbits 10 25 100] [--latency 5e-6]
Prints a Markdown table per seconds-per-image value.
"""
import argparse
import math


def comm_seconds(n, nbytes, gbits, latency):
    if n <= 1:
        return 0.0
    return 2.0 * (n - 1) / n * nbytes / (gbits * 1e9 / 8.0) + 2.0 * (n - 1) * latency


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bytes", type=float, required=True, help="gradient bytes averaged per step")
    p.add_argument("--image-seconds", type=float, action="append", required=True,
                   help="compute seconds per image of a training step (forward + backward); repeatable")
    p.add_argument("--label", action="append", default=[], help="a name for each --image-seconds")
    p.add_argument("--batch", type=int, default=12, help="per-rank batch")
    p.add_argument("--ranks", type=int, nargs="+", default=[8, 64, 512])
    p.add_argument("--gbits", type=float, nargs="+", default=[10, 25, 100])
    p.add_argument("--latency", type=float, default=5e-6, help="seconds per message")
    p.add_argument("--backward-fraction", type=float, default=2.0 / 3.0,
                   help="share of a step's compute in its backward pass, behind which buckets are reduced")
    a = p.parse_args()
    for i, t_img in enumerate(a.image_seconds):
        label = a.label[i] if i < len(a.label) else "%.4g s per image" % t_img
        t_compute = a.batch * t_img
        print("### %s: %.1f MB of gradients, per-rank batch %d (step compute %.3f s)\n"
              % (label, a.bytes / 1e6, a.batch, t_compute))
        print("| ranks | link | allreduce | exposed | efficiency | images/s | batch that hides it |")
        print("|---|---|---|---|---|---|---|")
        for n in a.ranks:
            for g in a.gbits:
                t = comm_seconds(n, a.bytes, g, a.latency)
                exposed = max(0.0, t - a.backward_fraction * t_compute)
                eff = t_compute / (t_compute + exposed)
                ips = n * a.batch / (t_compute + exposed)
                hide = math.ceil(t / (a.backward_fraction * t_img))
                print("| %d | %g Gbit/s | %.3f s | %.3f s | %.1f%% | %.0f | %d |"
                      % (n, g, t, exposed, 100 * eff, ips, hide))
        print()


if __name__ == "__main__":
    main()
