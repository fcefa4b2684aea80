#!/usr/bin/env python3
"""Refreshes the table at the top of docs/performance.md: clgraph against
PyTorch on this machine, one row per measurement, each with its command.

Each part runs its own comparison script, which times both sides one after
the other in one run and reports the ratio:

  step    bench/step_vs_torch.py      training step and first 20 steps, 256x320 batch 4
  infer   bench/infer_vs_torch.py     depth network per image, batch 1 and 4
  memory  bench/memory_vs_torch.sh    training peak RSS, batch 4 and 12

The latest results of every part are kept in docs/benchmarks/current_numbers.json,
so refreshing one part keeps the others' rows. PyTorch is the PyPI build in
../venv-torch where it exists (a virtual environment: python3 -m venv
../venv-torch && ../venv-torch/bin/pip install torch torchvision), else
Debian's /usr/bin/python3.

Usage: bench/current_numbers.py [--parts step,infer,memory] [--clgraph build/clgraph] [--dry-run]
"""
import argparse
import datetime
import json
import os
import platform
import re
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOC = os.path.join(ROOT, "docs", "performance.md")
STORE = os.path.join(ROOT, "docs", "benchmarks", "current_numbers.json")
BEGIN, END = "<!-- torch-numbers:begin -->", "<!-- torch-numbers:end -->"


def torch_python():
    venv = os.path.join(os.path.dirname(ROOT), "venv-torch", "bin", "python")
    return venv if os.path.exists(venv) else "/usr/bin/python3"


def machine():
    cpu = "unknown CPU"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{os.cpu_count()} cores, {cpu}"


def run_json(cmd):
    with tempfile.NamedTemporaryFile(suffix=".json") as f:
        p = subprocess.run(cmd + ["--json", f.name], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                           text=True)
        if p.returncode != 0:
            sys.exit(f"current_numbers.py: {' '.join(cmd)} failed ({p.returncode}):\n{p.stdout[-3000:]}")
        return json.load(open(f.name))


def step_rows(a, py):
    cmd = [sys.executable, "bench/step_vs_torch.py", "--clgraph", a.clgraph, "--python", py]
    j = run_json(cmd)
    rows = []
    for r in j["results"]:
        name = "MonoIndoor++" if r["model"] == "monoindoor" else "Monodepth2"
        for key, what in (("steady_step_s", "training step"), ("first_n_s", f"first {j['steps']} steps")):
            c, t = r["clgraph"][key], r["pytorch"][key]
            rows.append({"what": f"{name} {what}, {j['height']}x{j['width']} batch {j['batch']}",
                         "command": " ".join(cmd[1:]), "clgraph": f"{c:.2f} s", "pytorch": f"{t:.2f} s",
                         "torch": r["torch"], "ratio": c / t})
    return rows


def infer_rows(a, py):
    cmd = [sys.executable, "bench/infer_vs_torch.py", "--clgraph", a.clgraph, "--torch", py]
    j = run_json(cmd)
    rows = []
    for batch, row in sorted(j["batches"].items(), key=lambda kv: int(kv[0])):
        for side, ratio in row["ratios"].items():
            rows.append({"what": f"MonoIndoor++ depth network per image, 256x320 batch {batch}",
                         "command": " ".join(cmd[1:]), "clgraph": f"{row['ms_per_image']['clgraph']:.1f} ms",
                         "pytorch": f"{row['ms_per_image'][side]:.1f} ms", "torch": side.replace("torch ", ""),
                         "ratio": ratio["median"]})
    return rows


def memory_rows(a, py):
    # memory_vs_torch.sh prints a table: "model batch clgraph (N steps) MiB", then
    # "model batch torch VERSION (N steps) MiB RATIOx" per interpreter.
    cmd = ["bash", "bench/memory_vs_torch.sh", "--bin", a.clgraph]
    p = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if p.returncode != 0:
        sys.exit(f"current_numbers.py: {' '.join(cmd)} failed ({p.returncode}):\n{p.stdout[-3000:]}")
    rows, clgraph = [], {}
    for line in p.stdout.splitlines():
        m = re.match(r"(\w+)\s+(\d+)\s+clgraph \(\d+ steps\)\s+(\d+)", line)
        if m:
            clgraph[(m[1], m[2])] = int(m[3])
            continue
        m = re.match(r"(\w+)\s+(\d+)\s+torch (\S+) \(\d+ steps\)\s+(\d+)\s+([\d.]+)x", line)
        if m and (m[1], m[2]) in clgraph:
            name = "MonoIndoor++" if m[1] == "monoindoor" else "Monodepth2"
            rows.append({"what": f"{name} training peak RSS, 256x320 batch {m[2]}", "command": " ".join(cmd[1:]),
                         "clgraph": f"{clgraph[(m[1], m[2])]} MiB", "pytorch": f"{m[4]} MiB", "torch": m[3],
                         "ratio": float(m[5])})
    if not rows:
        sys.exit(f"current_numbers.py: no results in the output of {' '.join(cmd)}:\n{p.stdout[-3000:]}")
    return rows


PARTS = {"step": step_rows, "infer": infer_rows, "memory": memory_rows}


def render(store):
    lines = [BEGIN,
             "| machine | what | command | clgraph | PyTorch | ratio |",
             "| --- | --- | --- | --- | --- | --- |"]
    for part in PARTS:
        entry = store.get(part)
        if not entry:
            continue
        for r in entry["rows"]:
            lines.append(f"| {entry['machine']} ({entry['date']}) | {r['what']} | `{r['command']}` | {r['clgraph']} "
                         f"| {r['pytorch']} (torch {r['torch']}) | {r['ratio']:.2f} |")
    lines.append(END)
    return "\n".join(lines)


def write_table(table):
    text = open(DOC).read()
    pattern = re.compile(re.escape(BEGIN) + ".*?" + re.escape(END), re.S)
    if not pattern.search(text):
        sys.exit(f"current_numbers.py: {DOC} has no {BEGIN} ... {END} block")
    open(DOC, "w").write(pattern.sub(lambda _: table, text))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--parts", default=",".join(PARTS))
    ap.add_argument("--clgraph", default="build/clgraph")
    ap.add_argument("--python", default=torch_python(), help="the PyTorch interpreter")
    ap.add_argument("--dry-run", action="store_true", help="print the table, write nothing")
    a = ap.parse_args()
    parts = a.parts.split(",")
    for p in parts:
        if p not in PARTS:
            sys.exit(f"current_numbers.py: --parts: unknown part '{p}' (one of {', '.join(PARTS)})")
    store = json.load(open(STORE)) if os.path.exists(STORE) else {}
    for p in parts:
        store[p] = {"machine": machine(), "date": datetime.date.today().isoformat(),
                    "kernel": platform.release(), "rows": PARTS[p](a, a.python)}
    table = render(store)
    print(table)
    if a.dry_run:
        return
    with open(STORE, "w") as f:
        json.dump(store, f, indent=1)
    write_table(table)


if __name__ == "__main__":
    main()
