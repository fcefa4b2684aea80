#!/usr/bin/env python3
"""Training step against PyTorch: the same network, configuration, initial
weights and batch, one after the other on the same machine.

clgraph runs `clgraph train --steps N --no-eval` (its data loader included);
PyTorch runs tools/torch_reference.py's model with torch.optim.Adam on the
batch clgraph's first step used (`train --dump-steps`), so PyTorch loads no
data. Both run on the same number of threads. For each model it prints:

  steady step   median seconds of a step after the first five (clgraph) or
                three (PyTorch)
  first N       seconds from process start to the end of step N: start-up,
                kernel builds (clgraph) or imports (PyTorch), and N steps

and the ratio clgraph / PyTorch (under 1: clgraph is faster). PyTorch is
timed only after a warm-up step, with glibc's mmap and trim off (as in
bench/conv_vs_torch.py), so that its large outputs do not page-fault.

Usage:
  bench/step_vs_torch.py [--clgraph build/clgraph] [--height 256 --width 320 --batch 4] [--steps 20]
                         [--models monoindoor,monodepth2] [--python PY[,PY...]] [--cold] [--json FILE]
--python defaults to /work/venv-torch/bin/python (PyPI torch) where it exists,
else /usr/bin/python3 (Debian's torch). --cold gives clgraph empty kernel caches.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def default_pythons():
    venv = os.path.join(os.path.dirname(ROOT), "venv-torch", "bin", "python")
    return [venv] if os.path.exists(venv) else ["/usr/bin/python3"]


def model_flags(model):
    return ["--monodepth2"] if model == "monodepth2" else []


def run(cmd, env=None):
    p = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if p.returncode != 0:
        sys.exit(f"step_vs_torch.py: {' '.join(cmd)} failed ({p.returncode}):\n{p.stderr[-2000:]}")
    return p.stdout


def size_flags(a):
    return ["--height", str(a.height), "--width", str(a.width), "--batch", str(a.batch)]


def dump_batch(a, model, folder):
    run([a.clgraph, "train", "--steps", "1", "--no-eval", "--dump-steps", folder, "--out", os.path.join(folder, "run")]
        + size_flags(a) + model_flags(model))


def time_clgraph(a, model, folder):
    env = dict(os.environ)
    if a.cold:
        env["POCL_CACHE_DIR"] = tempfile.mkdtemp(dir=folder)
        env["CLGRAPH_CACHE_DIR"] = tempfile.mkdtemp(dir=folder)
    out = os.path.join(folder, "clgraph_run")
    t0 = time.perf_counter()
    run([a.clgraph, "train", "--steps", str(a.steps), "--no-eval", "--out", out] + size_flags(a) + model_flags(model),
        env)
    total = time.perf_counter() - t0
    ends = [json.loads(line)["seconds"] for line in open(os.path.join(out, "log.jsonl")) if '"seconds"' in line]
    steps = [b - e for e, b in zip([0.0] + ends, ends)]
    return {"first_n_s": total, "steady_step_s": statistics.median(steps[5:]), "steps_s": steps}


def time_torch(a, python, folder):
    out = run([python, os.path.abspath(__file__), "--torch-worker", folder, "--steps", str(a.steps),
               "--threads", str(a.threads)])
    return json.loads(out.strip().splitlines()[-1])


def torch_worker(a):
    """Runs inside the PyTorch interpreter: N steps on the dumped batch."""
    t0 = time.perf_counter()
    import ctypes

    libc = ctypes.CDLL("libc.so.6")
    M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4
    libc.mallopt(M_MMAP_MAX, 0)
    libc.mallopt(M_TRIM_THRESHOLD, 1 << 30)
    sys.path.insert(0, os.path.join(ROOT, "tools"))
    import torch
    import torch_reference as ref

    torch.set_num_threads(a.threads)
    folder = a.torch_worker
    cfg = ref.load_config(os.path.join(folder, "config.json"))
    model = ref.MonoIndoor(cfg)
    ref.load_weights(model, os.path.join(folder, "initial.safetensors"), torch.float32)
    inputs = ref.load_inputs(os.path.join(folder, "step_000001.safetensors"), torch.float32, ref.INPUT_NAMES)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    model.train()
    steps = []
    for _ in range(a.steps):
        s0 = time.perf_counter()
        opt.zero_grad(set_to_none=False)
        model.training_step(inputs)["loss"].sum().backward()
        opt.step()
        steps.append(time.perf_counter() - s0)
    print(json.dumps({"first_n_s": time.perf_counter() - t0, "steady_step_s": statistics.median(steps[3:]),
                      "steps_s": steps, "torch": torch.__version__}))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clgraph", default=os.path.join(ROOT, "build", "clgraph"))
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--models", default="monoindoor,monodepth2")
    ap.add_argument("--python", help="PyTorch interpreters, comma-separated")
    ap.add_argument("--cold", action="store_true", help="clgraph starts with empty kernel caches")
    ap.add_argument("--json", help="also write the results here")
    ap.add_argument("--torch-worker", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.steps < 8:
        sys.exit("step_vs_torch.py: --steps must be at least 8 (the steady step is a median after the first five)")
    if a.torch_worker:
        return torch_worker(a)
    models = a.models.split(",")
    for m in models:
        if m not in ("monoindoor", "monodepth2"):
            sys.exit(f"step_vs_torch.py: --models: unknown model '{m}' (monoindoor or monodepth2)")
    pythons = a.python.split(",") if a.python else default_pythons()
    results = []
    with tempfile.TemporaryDirectory(prefix="step_vs_torch_") as tmp:
        for m in models:
            folder = os.path.join(tmp, m)
            dump_batch(a, m, folder)
            clg = time_clgraph(a, m, folder)
            for py in pythons:
                tor = time_torch(a, py, folder)
                results.append({"model": m, "python": py, "torch": tor["torch"], "clgraph": clg, "pytorch": tor})
    print(f"training step {a.height}x{a.width}, batch {a.batch}, {a.threads} threads, {a.steps} steps "
          f"({'cold' if a.cold else 'warm'} kernel caches)")
    print("| model | PyTorch | what | clgraph (s) | PyTorch (s) | ratio |\n| --- | --- | --- | --- | --- | --- |")
    for r in results:
        for key, what in (("steady_step_s", "steady step"), ("first_n_s", f"first {a.steps} steps")):
            c, t = r["clgraph"][key], r["pytorch"][key]
            print(f"| {r['model']} | {r['torch']} | {what} | {c:.2f} | {t:.2f} | {c / t:.2f} |")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"height": a.height, "width": a.width, "batch": a.batch, "steps": a.steps, "cold": a.cold,
                       "results": results}, f, indent=1)


if __name__ == "__main__":
    sys.exit(main())
