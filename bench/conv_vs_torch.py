#!/usr/bin/python3
"""ResNet-18 convolutions at 256x320 input, batch 4: clgraph against PyTorch.

For every shape, runs `clgraph bench conv --json` (forward, input gradient,
weight gradient through the graph executor) and times the same three passes
with torch.nn.functional.conv2d and autograd on the same machine in the same
run, then prints the clgraph/PyTorch time ratio per shape and pass (below 1:
clgraph is faster).

Like for like: PyTorch's side times one call repeated back to back, so its
inputs are in cache; the ratio uses clgraph's looped timing of each pass
(its launches replayed back to back, `looped_seconds` of `clgraph bench
conv --json`). clgraph's timing of the same pass inside whole training-graph
steps, where inputs come from wherever the step left them, is printed
beside it ("step ms") with its own total.

Shared machines drift by 2x and more within a minute, so a single pair of
timings can say anything. Each shape is measured in --rounds rounds, the two
sides back to back in each (in alternating order); a round's ratio compares
timings taken seconds apart, and the table shows the median ratio over the
rounds with its range (lowest-highest): a range that straddles 1 says the
two are not told apart on this machine today. The "best" column divides
clgraph's fastest round by PyTorch's fastest: a slow phase only adds time,
so each side's minimum over the rounds is its least disturbed timing, and
this ratio moves less between runs than a single round's.

With --pairs P (default 16) it then alternates turns of both sides, P
pairs per pass (`clgraph bench conv --serve`), and prints the median pair
ratio with its quartiles ("paired"): slow phases that outlast a pair (about
0.7 s) slow both sides alike. Each turn runs its pass for 0.3 s before
timing it: after the other process's turn, or any pause, PyTorch's calls
ran 13-25% slower for the first 20 ms and 7-12% for the first 100 ms than
back to back, clgraph's within 3% (docs/performance_conv.md, "How to measure").

usage: /usr/bin/python3 bench/conv_vs_torch.py [--clgraph build/clgraph]
           [--repeat R] [--rounds N] [--pairs P] [--threads 2] [--batch 4] [--json out.json]
"""
import argparse
import ctypes
import ctypes.util
import json
import subprocess
import sys
import time

# (name, C, K, H, W, kernel, stride, padding): inputs of the ResNet-18 encoder
# convolutions for a 256x320 image.
SHAPES = [
    ("conv1 7x7 s2", 3, 64, 256, 320, 7, 2, 3),
    ("layer1 64 3x3", 64, 64, 64, 80, 3, 1, 1),
    ("layer2 64->128 s2", 64, 128, 64, 80, 3, 2, 1),
    ("layer2 down 1x1 s2", 64, 128, 64, 80, 1, 2, 0),
    ("layer2 128 3x3", 128, 128, 32, 40, 3, 1, 1),
    ("layer3 128->256 s2", 128, 256, 32, 40, 3, 2, 1),
    ("layer3 down 1x1 s2", 128, 256, 32, 40, 1, 2, 0),
    ("layer3 256 3x3", 256, 256, 16, 20, 3, 1, 1),
    ("layer4 256->512 s2", 256, 512, 16, 20, 3, 2, 1),
    ("layer4 down 1x1 s2", 256, 512, 16, 20, 1, 2, 0),
    ("layer4 512 3x3", 512, 512, 8, 10, 3, 1, 1),
]
PASSES = ["forward", "input_grad", "weight_grad"]
# Both sides run each pass this long before timing it: short kernels on cores
# that were idle run up to 3x slower for the first ~0.2 s.
WARMUP_SECONDS = 0.3
# Timed runs per side and pair (their median), after untimed runs for
# TURN_WARMUP_SECONDS (at least one): after the other side's turn, or any
# pause, PyTorch's next calls ran slower than back to back (layer 3's
# 128->256 stride-2 input gradient and layer 1's: 1.21-1.26 with 20 ms of
# untimed runs, 1.07-1.12 with 100 ms, against 300 ms), clgraph's within 3%
# whatever the warm-up: turns warmed for 20 ms would favour clgraph's paired
# ratio by about that much.
PAIR_RUNS = 3
TURN_WARMUP_SECONDS = 0.3


def median(v):
    v = sorted(v)
    return v[len(v) // 2]


def torch_calls(torch, F, n, c, k, h, w, ks, s, p):
    """One call of each pass on fixed inputs, by pass name."""
    g = torch.Generator().manual_seed(0)
    x = torch.rand(n, c, h, w, generator=g) * 2 - 1
    wt = (torch.rand(k, c, ks, ks, generator=g) * 2 - 1) * 0.1

    def forward():
        with torch.no_grad():
            F.conv2d(x, wt, stride=s, padding=p)

    xg = x.clone().requires_grad_(True)
    y = F.conv2d(xg, wt, stride=s, padding=p)
    gy = torch.rand(y.shape, generator=g) * 2 - 1
    wg = wt.clone().requires_grad_(True)
    y2 = F.conv2d(x, wg, stride=s, padding=p)
    return {"forward": forward,
            "input_grad": lambda: torch.autograd.grad(y, xg, gy, retain_graph=True),
            "weight_grad": lambda: torch.autograd.grad(y2, wg, gy, retain_graph=True)}


def warm(fn):
    # The same warm-up as clgraph bench conv --warmup: the call runs for
    # WARMUP_SECONDS (at least twice) before it is timed.
    t_end = time.perf_counter() + WARMUP_SECONDS
    fn()
    fn()
    while time.perf_counter() < t_end:
        fn()


def time_torch(calls, repeat):
    out = {}
    for ps in PASSES:
        warm(calls[ps])
        ts = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            calls[ps]()
            ts.append(time.perf_counter() - t0)
        out[ps] = median(ts)
    return out


def quantile(v, q):
    v = sorted(v)
    return v[min(len(v) - 1, int(q * len(v)))]


def time_pairs(cmd, calls, pairs):
    """Per pass, `pairs` pairs of turns, one clgraph's (looped runs, from
    `clgraph bench conv --serve`) and one PyTorch's, in alternating order, a
    turn's timed runs (their median) after TURN_WARMUP_SECONDS of untimed
    ones: the other side's turn has just gone through the caches. A slow
    phase of the machine that lasts longer than a pair (under a second)
    then slows both sides of it alike, so the pair ratios spread less than
    whole rounds'."""
    proc = subprocess.Popen(cmd + ["--serve"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)

    def ask(ps, runs):
        proc.stdin.write("%s %d\n" % (ps, runs))
        proc.stdin.flush()
        line = proc.stdout.readline()
        if not line:
            sys.exit("%s --serve ended early (%s)" % (" ".join(cmd), proc.wait()))
        answer = json.loads(line)
        if "error" in answer:
            sys.exit("%s --serve: %s" % (" ".join(cmd), answer["error"]))
        return answer["seconds"]

    if not proc.stdout.readline():
        sys.exit("%s --serve failed (%s)" % (" ".join(cmd), proc.wait()))
    out = {}
    for ps in PASSES:
        fn = calls[ps]
        warm(fn)
        t_end = time.perf_counter() + WARMUP_SECONDS
        while time.perf_counter() < t_end:
            ask(ps, 4)
        cs, ts = [], []
        # Untimed runs of clgraph's turn that fill TURN_WARMUP_SECONDS.
        c_warm = max(1, int(TURN_WARMUP_SECONDS / max(median(ask(ps, 3)), 1e-5)))

        def torch_turn():
            t_end = time.perf_counter() + TURN_WARMUP_SECONDS
            fn()
            while time.perf_counter() < t_end:
                fn()
            runs = []
            for _ in range(PAIR_RUNS):
                t0 = time.perf_counter()
                fn()
                runs.append(time.perf_counter() - t0)
            return median(runs)

        for i in range(pairs):
            if i % 2 == 0:
                c = median(ask(ps, c_warm + PAIR_RUNS)[c_warm:])
                t = torch_turn()
            else:
                t = torch_turn()
                c = median(ask(ps, c_warm + PAIR_RUNS)[c_warm:])
            cs.append(c)
            ts.append(t)
        ratios = [c / t for c, t in zip(cs, ts)]
        out[ps] = {"ratio": median(ratios), "ratio_q25": quantile(ratios, 0.25), "ratio_q75": quantile(ratios, 0.75),
                   "clgraph_seconds": median(cs), "torch_seconds": median(ts)}
    proc.stdin.close()
    proc.wait()
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clgraph", default="build/clgraph", help="the clgraph executable")
    ap.add_argument("--repeat", type=int, default=10, help="timed runs per pass (median)")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of both sides per shape (median ratio, range)")
    ap.add_argument("--pairs", type=int, default=16,
                    help="alternated pairs of single runs per pass (median pair ratio, quartiles); 0: none")
    ap.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--only", default="", help="run the shapes whose name contains this")
    ap.add_argument("--json", default="", help="also write the results here")
    a = ap.parse_args()
    if a.rounds < 1 or a.repeat < 1 or a.pairs < 0:
        sys.exit("--rounds and --repeat must be at least 1, --pairs at least 0")
    try:
        import torch
        import torch.nn.functional as F
    except ImportError as e:
        sys.exit("PyTorch is needed (/usr/bin/python3 -c 'import torch'): %s" % e)
    torch.set_num_threads(a.threads)
    # glibc malloc serves large blocks (PyTorch's outputs) by mmap until a
    # freed one raises its threshold, and every fresh mapping page-faults:
    # conv1's forward (a 21 MB output, as large as the warm-up's below)
    # took PyTorch 16.9 ms in one run and 5.6 in another. No mmap, no trim:
    # PyTorch's memory is reused as in a long training run.
    libc = ctypes.CDLL(ctypes.util.find_library("c"))
    M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4
    if not (libc.mallopt(M_MMAP_MAX, 0) and libc.mallopt(M_TRIM_THRESHOLD, 1 << 30)):
        print("warning: mallopt failed; PyTorch's first large outputs may page-fault", file=sys.stderr)
    # Warm-up: the first fresh large outputs page-fault in glibc malloc and
    # would make the first timings several times slower.
    with torch.no_grad():
        for _ in range(3):
            F.conv2d(torch.rand(a.batch, 64, 128, 160), torch.rand(64, 64, 3, 3), padding=1)

    results = []
    hdr = "%-20s %-11s %9s %9s %7s %11s %6s %7s %11s %9s %7s %9s" % (
        "shape", "pass", "clg ms", "torch ms", "ratio", "range", "best", "paired", "quartiles", "clg GF/s", "% peak",
        "step ms")
    print("torch %s, %d threads; ratio = clgraph time / PyTorch time, median of %d rounds (range: lowest-highest);"
          " paired: median over %d alternated pairs of turns, each after 0.3 s of untimed runs (quartiles)" %
          (torch.__version__, a.threads, a.rounds, a.pairs))
    print(hdr)
    print("-" * len(hdr))
    for name, c, k, h, w, ks, s, p in SHAPES:
        if a.only and a.only not in name:
            continue
        cmd = [a.clgraph, "bench", "conv", "--json", "--n", str(a.batch), "--c", str(c), "--k", str(k), "--h", str(h),
               "--w", str(w), "--kernel", str(ks), "--stride", str(s), "--padding", str(p), "--repeat", str(a.repeat)]

        def run_clgraph():
            r = subprocess.run(cmd, capture_output=True, text=True)
            if r.returncode != 0:
                sys.exit("%s failed (%d):\n%s%s" % (" ".join(cmd), r.returncode, r.stdout, r.stderr))
            return json.loads(r.stdout)

        calls = torch_calls(torch, F, a.batch, c, k, h, w, ks, s, p)
        rounds = []
        for i in range(a.rounds):
            if i % 2 == 0:
                clg = run_clgraph()
                tt = time_torch(calls, a.repeat)
            else:
                tt = time_torch(calls, a.repeat)
                clg = run_clgraph()
            rounds.append({"clgraph": clg, "torch_seconds": tt})
        pairs = time_pairs(cmd, calls, a.pairs) if a.pairs else {}
        row = {"shape": name, "command": " ".join(cmd), "rounds": rounds, "passes": {}, "pairs": pairs}
        for ps in PASSES:
            cs = [r["clgraph"]["passes"][ps]["looped_seconds"] for r in rounds]
            steps = [r["clgraph"]["passes"][ps]["seconds"] for r in rounds]
            ts = [r["torch_seconds"][ps] for r in rounds]
            ratios = [x / y for x, y in zip(cs, ts)]
            mid = sorted(range(len(cs)), key=lambda i: cs[i])[len(cs) // 2]
            best = rounds[mid]["clgraph"]["passes"][ps]
            row["passes"][ps] = {"clgraph_seconds": median(cs), "torch_seconds": median(ts), "ratio": median(ratios),
                                 "ratio_low": min(ratios), "ratio_high": max(ratios),
                                 "ratio_of_best": min(cs) / min(ts), "clgraph_step_seconds": median(steps)}
            pr = pairs.get(ps)
            paired = ("%7.2f %5.2f-%-5.2f" % (pr["ratio"], pr["ratio_q25"], pr["ratio_q75"])) if pr else "%7s %11s" % (
                "-", "-")
            print("%-20s %-11s %9.3f %9.3f %7.2f %5.2f-%-5.2f %6.2f %s %9.1f %6.1f%% %9.3f" %
                  (name, ps, median(cs) * 1e3, median(ts) * 1e3, median(ratios), min(ratios), max(ratios),
                   min(cs) / min(ts), paired, best["looped_gflops"], 100 * best["looped_share_of_peak"],
                   median(steps) * 1e3))
        results.append(row)
        sys.stdout.flush()
    if results:
        # Per round, the sum over shapes and passes: the ratio of the whole
        # encoder's convolutions, with its spread.
        def totals(key):
            return [(sum(r["rounds"][i]["clgraph"]["passes"][ps][key] for r in results for ps in PASSES),
                     sum(r["rounds"][i]["torch_seconds"][ps] for r in results for ps in PASSES))
                    for i in range(a.rounds)]

        peaks = [r["rounds"][i]["clgraph"]["peak_gflops"] for r in results for i in range(a.rounds)]
        for label, key in (("total (looped, like for like)", "looped_seconds"), ("total (clgraph in step)", "seconds")):
            tot = totals(key)
            ratios = [x / y for x, y in tot]
            print("%s: clgraph %.1f ms, PyTorch %.1f ms (medians over rounds), ratio %.2f (range %.2f-%.2f), "
                  "best %.2f" % (label, median([x for x, _ in tot]) * 1e3, median([y for _, y in tot]) * 1e3,
                                 median(ratios), min(ratios), max(ratios),
                                 min(x for x, _ in tot) / min(y for _, y in tot)))
        if a.pairs:
            pc = sum(r["pairs"][ps]["clgraph_seconds"] for r in results for ps in PASSES)
            pt = sum(r["pairs"][ps]["torch_seconds"] for r in results for ps in PASSES)
            print("total (paired, medians of the pairs' runs): clgraph %.1f ms, PyTorch %.1f ms, ratio %.2f" %
                  (pc * 1e3, pt * 1e3, pc / pt))
        passes = [r["passes"][ps] for r in results for ps in PASSES]
        behind = "passes behind PyTorch: %d of %d by the median ratio, %d by the best-of-rounds ratio" % (
            sum(q["ratio"] > 1 for q in passes), len(passes), sum(q["ratio_of_best"] > 1 for q in passes))
        if a.pairs:
            paired = [r["pairs"][ps] for r in results for ps in PASSES]
            behind += ", %d by the paired ratio (%d with its lower quartile above 1)" % (
                sum(q["ratio"] > 1 for q in paired), sum(q["ratio_q25"] > 1 for q in paired))
        print(behind)
        print("peak measured by clgraph %.0f-%.0f GFLOP/s" % (min(peaks), max(peaks)))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
