#!/usr/bin/python3
"""clgraph and the PyTorch reference trained side by side on the same steps.

Runs `clgraph train --dump-steps` for N steps (dropout and the automask noise
off, the two things the sides cannot draw alike), then
`tools/torch_reference.py --mode train-steps` on the dumped initial weights
and batches with torch.optim.Adam and the same learning-rate schedule, and
prints both loss curves side by side:

  tools/side_by_side.py --steps 200 --height 64 --width 96 --batch 4 \\
      --lr 5e-4 --warmup-steps 50 --synthetic-frames 200 [--monodepth2]

OUT (--out, default runs/side_by_side) receives clgraph.jsonl, torch.jsonl,
curves.csv and curves.png (when PIL is there). The dumps (~100-160 MB of
initial weights plus ~1 MB a step) go under OUT/dump and are removed at the
end unless --keep-dumps. --compare-state also compares the final weights,
BatchNorm statistics and Adam moments of the two sides tensor by tensor.

Two float32 runs of the same maths separate within tens of steps (the
training is chaotic), so a difference means little without the floor:
--reuse-dumps --ref-name NAME with --threads 1 or --double adds another
reference run to OUT, and every such log is compared with the first one.
--swap-at K lets each side continue the other's state after step K, to tell
an engine's difference from a trajectory's. docs/results.md has the runs.
"""

import argparse
import csv
import json
import math
import os
import shutil
import subprocess
import sys

sys.dont_write_bytecode = True
HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
import safetensors_io  # noqa: E402

TERMS = ["loss", "photometric", "smoothness", "consistency"]


def read_log(path):
    """Per-step records of a JSON-lines log (validation records left out)."""
    out = {}
    with open(path) as f:
        for line in f:
            r = json.loads(line)
            if "loss" in r:
                out[r["step"]] = r
    return out


def rel(a, b):
    """|a - b| relative to the larger of the two: bounded by 1 where one side's
    term falls to ~0 (a smoothness of a collapsed, constant disparity)."""
    return abs(a - b) / max(abs(a), abs(b), 1e-30)


def mean(v):
    return sum(v) / len(v) if v else float("nan")


def run(cmd, log_path):
    print("+ " + " ".join(cmd), flush=True)
    with open(log_path, "w") as log:
        rc = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT)
    if rc != 0:
        with open(log_path) as f:
            sys.stdout.write(f.read()[-4000:])
        raise SystemExit(f"{cmd[0]} failed (exit {rc}); its output: {log_path}")


def compare_state(cg_path, ref_path):
    """Relative difference ||a - b|| / ||b|| per tensor, summarised by kind."""
    cg, _ = safetensors_io.read(cg_path)
    ref, _ = safetensors_io.read(ref_path)
    kinds = {}
    for name, b in ref.items():
        if name not in cg:
            continue
        a = cg[name].astype("float64").ravel()
        b = b.astype("float64").ravel()
        nb = math.sqrt(float((b * b).sum()))
        e = math.sqrt(float(((a - b) ** 2).sum())) / max(nb, 1e-30)
        kind = (
            "adam exp_avg" if name.endswith(".exp_avg")
            else "adam exp_avg_sq" if name.endswith(".exp_avg_sq")
            else "bn running stats" if ".running_" in name
            else "parameters"
        )
        kinds.setdefault(kind, []).append((e, name))
    print("\nfinal state, ||clgraph - torch|| / ||torch|| per tensor:")
    for kind, errs in sorted(kinds.items()):
        errs.sort()
        worst = ", ".join(f"{n} {e:.3g}" for e, n in errs[-3:][::-1])
        print(f"  {kind:17s} {len(errs):4d} tensors, median {errs[len(errs) // 2][0]:.3g}, worst: {worst}")


def plot(path, steps, cg, ref, ref_name):
    """Both total-loss curves (log scale) as a PNG; skipped without PIL."""
    try:
        from PIL import Image, ImageDraw
    except ImportError:
        return False
    W, H, M = 900, 420, 60
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    vals = [math.log10(v) for v in cg + ref if v > 0]
    lo, hi = min(vals), max(vals)
    hi = hi if hi > lo else lo + 1
    s0, s1 = steps[0], max(steps[-1], steps[0] + 1)

    def xy(s, v):
        return (M + (W - 2 * M) * (s - s0) / (s1 - s0), H - M - (H - 2 * M) * (math.log10(v) - lo) / (hi - lo))

    d.rectangle([M, M, W - M, H - M], outline=(180, 180, 180))
    for series, colour, label, y in ((cg, (200, 40, 40), "clgraph", 20), (ref, (40, 40, 200), ref_name, 36)):
        d.line([xy(s, v) for s, v in zip(steps, series) if v > 0], fill=colour, width=1)
        d.text((M, y), label, fill=colour)
    d.text((W - M - 260, 20), f"total loss (log10 {lo:.2f} .. {hi:.2f})", fill=(0, 0, 0))
    d.text((M, H - M + 10), f"step {s0}", fill=(0, 0, 0))
    d.text((W - M - 60, H - M + 10), f"step {s1}", fill=(0, 0, 0))
    img.save(path)
    return True


def clgraph_cmd(a, steps, out, extra):
    # Dropout masks and the automask noise come from different generators on
    # the two sides: both are off, so the sides see the same maths.
    cfg_path = os.path.join(a.out, "train_config.json")
    with open(cfg_path, "w") as f:
        json.dump({"model": {"scale_dropout": 0.0, "automask_noise": False}}, f)
    cmd = [a.clgraph, "train", "--config", cfg_path, "--data", a.data, "--height", str(a.height),
           "--width", str(a.width), "--batch", str(a.batch), "--steps", str(steps), "--lr", str(a.lr),
           "--warmup-steps", str(a.warmup_steps), "--seed", str(a.seed), "--no-eval", "--out", out] + extra
    if a.data == "synthetic":
        cmd += ["--synthetic-frames", str(a.synthetic_frames)]
    return cmd + (["--monodepth2"] if a.monodepth2 else [])


def reference_cmd(a, dump, steps, log):
    return [sys.executable, os.path.join(HERE, "torch_reference.py"), "--mode", "train-steps", "--steps-dir", dump,
            "--steps", str(steps), "--lr", str(a.lr), "--warmup-steps", str(a.warmup_steps),
            "--threads", str(a.threads), "--out-log", log]


def swap(a, dump):
    """Each side continues the other's weights and Adam moments after step K
    on the remaining dumped steps: where an outcome (a collapse, a falling
    loss) follows the state and not the engine, it is the trajectory's."""
    k, work = a.swap_at, os.path.join(a.out, "swap")
    os.makedirs(work, exist_ok=True)
    cg_k, ref_k = os.path.join(work, f"clgraph_{k}"), os.path.join(work, f"torch_{k}.safetensors")
    # Both sides are deterministic: these reruns retrace the first K steps.
    run(clgraph_cmd(a, k, cg_k, []), cg_k + ".txt")
    run(reference_cmd(a, dump, k, os.devnull) + ["--save-state", ref_k], ref_k + ".txt")
    run(reference_cmd(a, dump, a.steps, os.path.join(a.out, "swap_torch_from_clgraph.jsonl"))
        + ["--resume-state", os.path.join(cg_k, "checkpoint.safetensors"), "--first-step", str(k + 1)],
        os.path.join(work, "torch_from_clgraph.txt"))
    # The reference's state as a clgraph checkpoint: its tensors under the
    # same names, the step counters and configuration of clgraph's own.
    cg_ckpt, meta = safetensors_io.read(os.path.join(cg_k, "checkpoint.safetensors"))
    ref_state, _ = safetensors_io.read(ref_k)
    ckpt = os.path.join(work, f"torch_{k}_checkpoint.safetensors")
    safetensors_io.write(ckpt, {n: ref_state.get(n, t) for n, t in cg_ckpt.items()}, meta)
    out = os.path.join(work, "clgraph_from_torch")
    run(clgraph_cmd(a, a.steps, out, ["--resume", ckpt]), out + ".txt")
    shutil.copy(os.path.join(out, "log.jsonl"), os.path.join(a.out, "swap_clgraph_from_torch.jsonl"))
    for f in (ref_k, ckpt):
        os.remove(f)
    for d in (cg_k, out):
        for f in ("checkpoint.safetensors", "weights.safetensors"):
            if os.path.exists(os.path.join(d, f)):
                os.remove(os.path.join(d, f))


def print_swap(a, cg, ref, ref_name):
    """Per-epoch means after the swap step of the four runs."""
    logs = [("clgraph", cg), (ref_name, ref)]
    for name in ("swap_torch_from_clgraph", "swap_clgraph_from_torch"):
        if os.path.exists(os.path.join(a.out, name + ".jsonl")):
            logs.append((name[5:], read_log(os.path.join(a.out, name + ".jsonl"))))
    k = min(min(r) for _, r in logs[2:]) - 1 if len(logs) > 2 else 0
    if not k:
        return
    epoch = {s: r.get("epoch", 0) for s, r in cg.items()}
    print(f"\nafter step {k}, each side continuing its own and the other's state (mean per epoch):")
    for t in ("loss", "smoothness"):
        for name, r in logs:
            by = {}
            for s in r:
                if s > k and s in epoch:
                    by.setdefault(epoch[s], []).append(r[s][t])
            print(f"  {t:10s} {name:20s} " + "  ".join(f"{e}: {mean(v):.4f}" for e, v in sorted(by.items())))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--height", type=int, default=64)
    ap.add_argument("--width", type=int, default=96)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--warmup-steps", type=int, default=50)
    ap.add_argument("--monodepth2", action="store_true", help="every MonoIndoor++ switch off")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", default="synthetic")
    ap.add_argument("--synthetic-frames", type=int, default=200)
    ap.add_argument("--every", type=int, default=10, help="table row every N steps")
    ap.add_argument("--out", default=os.path.join(ROOT, "runs", "side_by_side"))
    ap.add_argument("--clgraph", default=os.path.join(ROOT, "build", "clgraph"))
    ap.add_argument("--threads", type=int, default=2, help="torch threads")
    ap.add_argument("--keep-dumps", action="store_true", help="keep OUT/dump (config, initial weights, step inputs)")
    ap.add_argument("--reuse-dumps", action="store_true", help="skip clgraph; use OUT/dump and OUT/clgraph.jsonl")
    ap.add_argument("--compare-only", action="store_true", help="run nothing; compare the logs already in OUT")
    ap.add_argument("--compare-state", action="store_true", help="compare final weights and Adam moments")
    ap.add_argument("--swap-at", type=int, default=0, metavar="K",
                    help="also run each side on from the other's state after step K (weights and Adam moments)")
    ap.add_argument("--double", action="store_true", help="the reference in float64: the exact steps")
    ap.add_argument("--ref-name", help="name of the reference's log in OUT (default torch, or torch_f64 with "
                    "--double): another reference run (other --threads, --double) beside the first one")
    a = ap.parse_args(argv)

    os.makedirs(a.out, exist_ok=True)
    dump, cg_out = os.path.join(a.out, "dump"), os.path.join(a.out, "clgraph")
    ref_name = a.ref_name or ("torch_f64" if a.double else "torch")
    cg_log, ref_log = os.path.join(a.out, "clgraph.jsonl"), os.path.join(a.out, ref_name + ".jsonl")
    if not (a.reuse_dumps or a.compare_only):
        shutil.rmtree(dump, ignore_errors=True)
        run(clgraph_cmd(a, a.steps, cg_out, ["--dump-steps", dump]), os.path.join(a.out, "clgraph.txt"))
        shutil.copy(os.path.join(cg_out, "log.jsonl"), cg_log)
    ref_cmd = reference_cmd(a, dump, a.steps, ref_log) + (["--double"] if a.double else [])
    ref_state = os.path.join(a.out, ref_name + "_state.safetensors")
    if a.compare_state:
        ref_cmd += ["--save-state", ref_state]
    if not a.compare_only:
        run(ref_cmd, os.path.join(a.out, ref_name + ".txt"))
    if a.swap_at and not a.compare_only:
        swap(a, dump)

    cg, ref = read_log(cg_log), read_log(ref_log)
    steps = sorted(set(cg) & set(ref))
    if not steps:
        raise SystemExit("no step in both logs")
    terms = [t for t in TERMS if t in cg[steps[0]] and t in ref[steps[0]]]
    lr_gap = max(rel(cg[s]["lr"], ref[s]["lr"]) for s in steps)
    if lr_gap > 1e-9:
        print(f"warning: the learning rates differ (by up to {lr_gap:.3g} relative): an epoch drop inside the run?")

    with open(os.path.join(a.out, "curves.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "lr"] + [f"{side}_{t}" for t in terms for side in ("clgraph", ref_name)])
        for s in steps:
            w.writerow([s, cg[s]["lr"]] + [r[s][t] for t in terms for r in (cg, ref)])
    png = plot(os.path.join(a.out, "curves.png"), steps, [cg[s]["loss"] for s in steps],
               [ref[s]["loss"] for s in steps], ref_name)

    print(f"\n{'step':>6} {'lr':>9} {'clgraph loss':>13} {'torch loss':>11} {'rel diff':>9}"
          f" {'clgraph photo':>14} {'torch photo':>12}")
    for s in steps:
        if s == 1 or s % a.every == 0 or s == steps[-1]:
            c, r = cg[s], ref[s]
            print(f"{s:6d} {c['lr']:9.2e} {c['loss']:13.6f} {r['loss']:11.6f} {rel(c['loss'], r['loss']):9.2e}"
                  f" {c['photometric']:14.6f} {r['photometric']:12.6f}")
    print()
    for t in terms:
        d10 = mean([rel(cg[s][t], ref[s][t]) for s in steps if s <= 10])
        d100 = mean([rel(cg[s][t], ref[s][t]) for s in steps if s <= 100])
        dall = mean([rel(cg[s][t], ref[s][t]) for s in steps])
        print(f"{t:12s} mean relative difference, clgraph against {ref_name}: first 10 steps {d10:.2e}, "
              f"first 100 {d100:.2e}, all {len(steps)} {dall:.2e}")
    # The batches of an epoch are the same frames in another order (with
    # other augmentation): per-epoch means show whether the loss falls.
    print("\nmean per epoch (clgraph / " + ref_name + "):")
    for t in ("loss", "smoothness"):
        epochs = {}
        for s in steps:
            epochs.setdefault(cg[s].get("epoch", 0), []).append(s)
        full = max(len(v) for v in epochs.values())
        cells = [f"{e}: {mean([cg[s][t] for s in v]):.4f} / {mean([ref[s][t] for s in v]):.4f}"
                 + (f" ({len(v)} steps)" if len(v) < full else "") for e, v in sorted(epochs.items())]
        print(f"  {t:10s} " + ", ".join(cells))
    # Rounding alone separates two runs of the same maths (float32 against
    # float64, or another thread count): where other reference logs are in
    # OUT, their distance from this one is the floor to judge clgraph by.
    for other in sorted(f for f in os.listdir(a.out) if f.startswith("torch") and f.endswith(".jsonl")):
        if other == ref_name + ".jsonl":
            continue
        o = read_log(os.path.join(a.out, other))
        common = [s for s in steps if s in o]
        for n in sorted({min(100, common[-1]), common[-1]} if common else []):
            part = [s for s in common if s <= n]
            print(f"loss, mean relative difference over steps 1-{n}: {other[:-6]} against {ref_name} "
                  f"{mean([rel(o[s]['loss'], ref[s]['loss']) for s in part]):.2e}, clgraph against {ref_name} "
                  f"{mean([rel(cg[s]['loss'], ref[s]['loss']) for s in part]):.2e}")
    print_swap(a, cg, ref, ref_name)
    print(f"\ncurves: {os.path.join(a.out, 'curves.csv')}" + (f", {os.path.join(a.out, 'curves.png')}" if png else ""))

    if a.compare_state and os.path.exists(ref_state):
        compare_state(os.path.join(cg_out, "checkpoint.safetensors"), ref_state)
    if not (a.keep_dumps or a.compare_only):
        shutil.rmtree(dump, ignore_errors=True)
    # The checkpoints are large (weights and both Adam moments).
    if not a.compare_state:
        for f in ("checkpoint.safetensors", "weights.safetensors"):
            if os.path.exists(os.path.join(cg_out, f)):
                os.remove(os.path.join(cg_out, f))
    return 0


if __name__ == "__main__":
    sys.exit(main())
