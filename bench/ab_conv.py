#!/usr/bin/python3
"""Two clgraph builds on one convolution, pass by pass, in alternating turns.

Runs `clgraph bench conv --serve` of both builds side by side and, per pass,
alternates turns of a few looped runs each (their median, after untimed
runs that refill the caches), `--pairs` times, in alternating order. Each
pair's ratio B/A compares timings taken some tens of milliseconds apart, so
a slow phase of a shared machine slows both of its sides alike; whole runs
of `clgraph bench conv` minutes apart differ by 30-50% on such a machine for
the same build. Prints the median ratio with its quartiles; A against
itself gives the method's own spread (docs/performance_conv.md).

usage: bench/ab_conv.py --a BUILD_A/clgraph --b BUILD_B/clgraph [--n 4 --c 64 --k 64 --h 64 --w 80
           --kernel 3 --stride 1 --padding P --mode zeros|reflect] [--pairs 40] [--runs 3] [--env-b VAR=VALUE ...] [--json]
"""
import argparse
import json
import os
import subprocess
import sys
import time

PASSES = ["forward", "input_grad", "weight_grad"]


from stats import median, quantile  # noqa: E402  (bench/ is the script's own folder)


class Server:
    """One `clgraph bench conv --serve` process: ask(pass, runs) -> seconds."""

    def __init__(self, cmd, env):
        self.cmd = cmd
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1,
                                     env=env)
        line = self.proc.stdout.readline()
        if not line:
            sys.exit("%s failed (exit %s)" % (" ".join(cmd), self.proc.wait()))
        self.results = json.loads(line)

    def ask(self, ps, runs):
        self.proc.stdin.write("%s %d\n" % (ps, runs))
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            sys.exit("%s ended early (exit %s)" % (" ".join(self.cmd), self.proc.wait()))
        answer = json.loads(line)
        if "error" in answer:
            sys.exit("%s: %s" % (" ".join(self.cmd), answer["error"]))
        return answer["seconds"]

    def close(self):
        self.proc.stdin.close()
        self.proc.wait()


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--a", required=True, help="build A's clgraph")
    ap.add_argument("--b", required=True, help="build B's clgraph (may be A's, with --env-b)")
    for flag, default in (("n", 4), ("c", 64), ("k", 64), ("h", 64), ("w", 80), ("kernel", 3), ("stride", 1)):
        ap.add_argument("--" + flag, type=int, default=default)
    ap.add_argument("--padding", type=int, default=-1, help="default: kernel/2")
    ap.add_argument("--mode", choices=("zeros", "reflect"), default="zeros", help="padding mode")
    ap.add_argument("--pairs", type=int, default=40)
    ap.add_argument("--runs", type=int, default=3, help="timed looped runs per turn (their median)")
    ap.add_argument("--turn-warmup", type=float, default=0.02, help="untimed seconds at the start of each turn")
    ap.add_argument("--env-b", action="append", default=[], help="VAR=VALUE for build B's process only")
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    a = ap.parse_args()
    if a.pairs < 1 or a.runs < 1:
        sys.exit("--pairs and --runs must be at least 1")
    pad = a.padding if a.padding >= 0 else a.kernel // 2
    shape = ["--n", str(a.n), "--c", str(a.c), "--k", str(a.k), "--h", str(a.h), "--w", str(a.w), "--kernel",
             str(a.kernel), "--stride", str(a.stride), "--padding", str(pad), "--mode", a.mode, "--repeat", "3"]
    env_b = dict(os.environ)
    for kv in a.env_b:
        if "=" not in kv:
            sys.exit("--env-b takes VAR=VALUE, got '%s'" % kv)
        k, v = kv.split("=", 1)
        env_b[k] = v
    servers = [Server([a.a, "bench", "conv"] + shape + ["--serve"], dict(os.environ)),
               Server([a.b, "bench", "conv"] + shape + ["--serve"], env_b)]
    out = {"shape": " ".join(shape), "a": a.a, "b": a.b, "env_b": a.env_b, "passes": {}}
    if not a.json:
        print("conv %s: B/A per pair of turns, %d pairs of %d runs each" % (" ".join(shape[:-2]), a.pairs, a.runs))
        print("%-12s %9s %9s %7s %11s" % ("pass", "A ms", "B ms", "B/A", "quartiles"))
    for ps in PASSES:
        # Warm both sides up together, then size each turn's untimed runs.
        t_end = time.perf_counter() + 0.3
        while time.perf_counter() < t_end:
            for s in servers:
                s.ask(ps, 4)
        warm = [max(1, int(a.turn_warmup / max(median(s.ask(ps, 3)), 1e-5))) for s in servers]
        times = [[], []]
        for i in range(a.pairs):
            for side in ((0, 1) if i % 2 == 0 else (1, 0)):
                times[side].append(median(servers[side].ask(ps, warm[side] + a.runs)[warm[side]:]))
        ratios = [b / x for x, b in zip(times[0], times[1])]
        r = {"a_seconds": median(times[0]), "b_seconds": median(times[1]), "ratio": median(ratios),
             "ratio_q25": quantile(ratios, 0.25), "ratio_q75": quantile(ratios, 0.75)}
        out["passes"][ps] = r
        if not a.json:
            print("%-12s %9.3f %9.3f %7.3f %5.3f-%-5.3f" % (ps, r["a_seconds"] * 1e3, r["b_seconds"] * 1e3, r["ratio"],
                                                        r["ratio_q25"], r["ratio_q75"]))
            sys.stdout.flush()
    for s in servers:
        s.close()
    if a.json:
        print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
