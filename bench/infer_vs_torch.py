#!/usr/bin/python3
"""Depth inference: clgraph's depth network against the same network in PyTorch.

The network is MonoIndoor++'s depth path at 256x320 (ResNet-18 encoder,
depth decoder to disp_0, and the scale network where depth factorisation
is on; --monodepth2: encoder and decoder only), in evaluation mode, as
`clgraph infer` runs it. clgraph's side is `clgraph bench infer --serve
--batch B` (the network alone: its input set, the run, disp and depth read
back); PyTorch's is tools/torch_reference.py's MonoIndoor under
torch.no_grad() in eval mode, computing the same outputs (disp_0, depth_0,
the scale), with --threads threads. Weights are each side's seeded initial
ones: the time does not depend on their values.

Every side (clgraph, and each PyTorch interpreter of --torch) runs in its
own process and times runs on request; the script alternates turns of all
sides, --pairs times per batch size, rotating which side goes first. A turn
runs the network for TURN_WARMUP_SECONDS untimed, then RUNS timed runs
(their median): after another process's turn the caches hold its data. A
slow phase of the shared machine that outlasts a round (a few seconds)
slows every side of it alike, so the per-round ratios spread less than
separate runs would. Printed: ms per image for every side and batch
(median over rounds), and clgraph / PyTorch per round (median and
quartiles).

PyTorch's processes set glibc malloc to serve large blocks without mmap and
never trim (as bench/conv_vs_torch.py: fresh mappings page-fault, and a
forward's outputs are large), then warm up with a large convolution and
forward passes before the first turn.

usage: python3 bench/infer_vs_torch.py [--clgraph build/clgraph] [--batches 1,4]
           [--pairs 8] [--threads 2] [--monodepth2] [--height 256 --width 320]
           [--torch /usr/bin/python3,/work/venv-torch/bin/python] [--json out.json]
"""
import argparse
import ctypes
import ctypes.util
import json
import os
import subprocess
import sys
import time

sys.dont_write_bytecode = True
HERE = os.path.dirname(os.path.abspath(__file__))
# Untimed runs before each turn's timed ones, and the timed runs per turn.
TURN_WARMUP_SECONDS = 0.5
RUNS = 3
DEFAULT_TORCH = ["/usr/bin/python3", "/work/venv-torch/bin/python"]


from stats import median, quantile  # noqa: E402  (bench/ is the script's own folder)


# --------------------------------------------------------------------------- PyTorch side


def torch_serve(a):
    """Answers 'B R' lines with R timed depth forwards at batch B."""
    libc = ctypes.CDLL(ctypes.util.find_library("c"))
    M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4
    if not (libc.mallopt(M_MMAP_MAX, 0) and libc.mallopt(M_TRIM_THRESHOLD, 1 << 30)):
        print("warning: mallopt failed; PyTorch's first large outputs may page-fault", file=sys.stderr)
    import torch
    import torch.nn.functional as F

    torch.set_num_threads(a.threads)
    sys.path.insert(0, os.path.join(HERE, "..", "tools"))
    import torch_reference as ref

    overrides = {"height": a.height, "width": a.width}
    if a.monodepth2:
        overrides.update(ref.MONODEPTH2)
    cfg = ref.load_config(None, overrides)
    torch.manual_seed(0)
    model = ref.MonoIndoor(cfg).eval()

    def forward(image):
        # predict_depth's scale-0 outputs, without the coarse dispconvs that
        # inference does not read (clgraph's depth graph leaves them out).
        feats = ref.resnet_features(model.encoder, ref.normalise(image))
        mods, x = model.decoder, feats[4]
        for k, i in enumerate(range(4, -1, -1)):
            x = mods[2 * k](x)
            x = F.interpolate(x, scale_factor=2, mode="nearest")
            if i > 0:
                x = torch.cat([x, feats[i - 1]], 1)
            x = mods[2 * k + 1](x)
        disp = torch.sigmoid(mods[10](x))
        if cfg["depth_factorization"]:
            scale = model.scale(feats[4])
            depth = scale * ref.disp_to_depth(disp, cfg["relative_min_depth"], 1.0)[1]
        else:
            depth = ref.disp_to_depth(disp, cfg["min_depth"], cfg["max_depth"])[1]
        return disp, depth

    images = {}

    def image(b):
        if b not in images:
            g = torch.Generator().manual_seed(b)
            images[b] = torch.rand(b, 3, a.height, a.width, generator=g)
        return images[b]

    with torch.no_grad():
        # The first fresh large outputs page-fault; the first forwards pick
        # their kernels.
        for _ in range(3):
            F.conv2d(torch.rand(4, 64, 128, 160), torch.rand(64, 64, 3, 3), padding=1)
        for b in a.warm_batches:
            for _ in range(2):
                forward(image(b))
    print(json.dumps({"ready": True, "torch": torch.__version__, "threads": torch.get_num_threads()}), flush=True)
    for line in sys.stdin:
        try:
            b, runs = (int(v) for v in line.split())
        except ValueError:
            print(json.dumps({"error": "expected 'B R', got %r" % line.strip()}), flush=True)
            continue
        x = image(b)
        secs = []
        with torch.no_grad():
            for _ in range(runs):
                t0 = time.perf_counter()
                forward(x)
                secs.append(time.perf_counter() - t0)
        print(json.dumps({"seconds": secs}), flush=True)
    return 0


# --------------------------------------------------------------------------- driver


class Server:
    """A process answering one JSON line per request line."""

    def __init__(self, label, cmd, env=None):
        self.label, self.cmd = label, cmd
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1, env=env)
        self.hello = self.answer()

    def answer(self):
        line = self.proc.stdout.readline()
        if not line:
            sys.exit("%s: %s ended early (%s)" % (self.label, " ".join(self.cmd), self.proc.wait()))
        j = json.loads(line)
        if "error" in j:
            sys.exit("%s: %s" % (self.label, j["error"]))
        return j

    def ask(self, request):
        self.proc.stdin.write(request + "\n")
        self.proc.stdin.flush()
        return self.answer()["seconds"]

    def close(self):
        self.proc.stdin.close()
        self.proc.wait()


class Side:
    """One implementation's turns at every batch size."""

    def __init__(self, name, request_of):
        self.name, self.request_of = name, request_of  # request_of(batch, runs) -> (server, line)

    def turn(self, batch):
        server, line = self.request_of(batch, 1)
        one = median(server.ask(line))
        warm = max(1, int(TURN_WARMUP_SECONDS / max(one, 1e-4)))
        server, line = self.request_of(batch, warm + RUNS)
        return median(server.ask(line)[warm:])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clgraph", default="build/clgraph", help="the clgraph executable")
    ap.add_argument("--baseline", default="",
                    help="another clgraph executable (with bench infer --serve) to alternate with, e.g. a build of "
                         "the commit before a change: its ratio to --clgraph is printed too")
    ap.add_argument("--no-torch", action="store_true", help="clgraph sides only (with --baseline)")
    ap.add_argument("--omp-passive", action="store_true",
                    help="PyTorch's OpenMP threads wait passively (OMP_WAIT_POLICY=PASSIVE): on a machine shared "
                         "with other work, spinning threads that lose their core made its forwards several times "
                         "slower; on an idle one, spinning is faster")
    ap.add_argument("--batches", default="1,4", help="batch sizes, comma-separated")
    ap.add_argument("--pairs", type=int, default=8, help="rounds of turns of every side, per batch")
    ap.add_argument("--threads", type=int, default=2, help="PyTorch's threads (torch.set_num_threads)")
    ap.add_argument("--monodepth2", action="store_true", help="Monodepth2's depth network (no scale network)")
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--torch", default="",
                    help="Python interpreters with torch, comma-separated (default: /usr/bin/python3, and "
                         "/work/venv-torch/bin/python where it exists)")
    ap.add_argument("--json", default="", help="also write the results here")
    ap.add_argument("--torch-serve", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--warm-batches", default="", help=argparse.SUPPRESS)
    a = ap.parse_args()
    batches = [int(b) for b in a.batches.split(",") if b]
    if a.torch_serve:
        a.warm_batches = [int(b) for b in a.warm_batches.split(",") if b]
        return torch_serve(a)
    if not batches or min(batches) < 1 or a.pairs < 1:
        sys.exit("--batches needs sizes of at least 1, --pairs at least 1")
    pythons = [p for p in a.torch.split(",") if p] if a.torch else [p for p in DEFAULT_TORCH if os.path.exists(p)]
    model = ["--model", "monodepth2"] if a.monodepth2 else []
    size = ["--height", str(a.height), "--width", str(a.width)]
    servers = []
    clg = {}
    for b in batches:
        clg[b] = Server("clgraph batch %d" % b,
                        [a.clgraph, "bench", "infer", "--serve", "--batch", str(b)] + model + size)
        servers.append(clg[b])
    sides = [Side("clgraph", lambda b, r: (clg[b], str(r)))]
    if a.baseline:
        base = {}
        for b in batches:
            base[b] = Server("baseline batch %d" % b,
                             [a.baseline, "bench", "infer", "--serve", "--batch", str(b)] + model + size)
            servers.append(base[b])
        sides.append(Side("baseline", lambda b, r: (base[b], str(r))))
    torch_env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE") if a.omp_passive else None
    for py in ([] if a.no_torch else pythons):
        s = Server(py, [py, os.path.abspath(__file__), "--torch-serve", "--threads", str(a.threads),
                        "--warm-batches", a.batches] + (["--monodepth2"] if a.monodepth2 else []) + size, torch_env)
        servers.append(s)
        sides.append(Side("torch %s" % s.hello["torch"], lambda b, r, s=s: (s, "%d %d" % (b, r))))
    if len(sides) < 2:
        sys.exit("nothing to compare with: no PyTorch interpreter found (give --torch) and no --baseline")
    print("depth network %s at %dx%d; PyTorch with %d threads%s; %d rounds per batch, every side's turn %d runs "
          "(median) after %.1f s of untimed ones, the first side rotating" %
          ("Monodepth2" if a.monodepth2 else "MonoIndoor++", a.height, a.width, a.threads,
           " (OMP_WAIT_POLICY=PASSIVE)" if a.omp_passive else "", a.pairs, RUNS,
           TURN_WARMUP_SECONDS))
    results = {}
    for b in batches:
        times = {s.name: [] for s in sides}
        for i in range(a.pairs):
            k = i % len(sides)
            for s in sides[k:] + sides[:k]:
                times[s.name].append(s.turn(b) / b)
        row = {"ms_per_image": {n: 1e3 * median(v) for n, v in times.items()}, "rounds": times, "ratios": {}}
        for s in sides[1:]:
            r = [c / t for c, t in zip(times["clgraph"], times[s.name])]
            row["ratios"][s.name] = {"median": median(r), "q25": quantile(r, 0.25), "q75": quantile(r, 0.75)}
        results[b] = row
        print("batch %d, ms per image: %s" % (b, ", ".join("%s %.1f" % (n, ms) for n, ms in row["ms_per_image"].items())))
        for n, r in row["ratios"].items():
            print("  clgraph / %s: %.2f (quartiles %.2f-%.2f)" % (n, r["median"], r["q25"], r["q75"]))
        sys.stdout.flush()
    if len(batches) > 1 and 1 in results:
        for s in sides[1:]:
            for b in batches:
                if b == 1:
                    continue
                c = results[b]["ms_per_image"]["clgraph"]
                t1 = results[1]["ms_per_image"][s.name]
                print("clgraph at batch %d per image / %s at batch 1: %.2f" % (b, s.name, c / t1))
    for s in servers:
        s.close()
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"batches": results, "threads": a.threads, "monodepth2": a.monodepth2}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
