#!/usr/bin/env python3
"""What md4all parity changes on the synthetic world (docs/parity.md, "Measured"): the baseline and
md4all-DD trained with the faithful `md4all` rules (the demo preset's narrow networks at 96×320 on
the `small` world, the synthetic reproduction's step counts: baseline 800, DD 500 with the world's
oracle translations at x = 0.66) against the same runs with the other behaviour, and against
each change alone, plus two more seeds of the faithful runs for the spread.

    python3 benches/parity_ablation.py [OUT] [--only NAME,NAME] [--seeds 0,1,2]

Needs the release binaries (`make release`). Every run skips itself when its evaluation exists, so
a killed script resumes. The other behaviour runs with the same three seeds. Prints the table (LiDAR ground truth, 80 m cap, absRel, median-scaled
and metric) and writes it to OUT/results.md.
"""
import json
import os
import subprocess
import sys
import tomllib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.join(ROOT, "target", "release")
args = [a for a in sys.argv[1:] if not a.startswith("--")]
OUT = os.path.abspath(args[0] if args else "runs/parity")
ONLY = None
SEEDS = [42, 1, 2]
for i, a in enumerate(sys.argv):
    if a == "--only":
        ONLY = set(sys.argv[i + 1].split(","))
    if a == "--seeds":
        SEEDS = [int(s) for s in sys.argv[i + 1].split(",")]
CONDITIONS = ["day-clear", "night", "day-rain", "night-rain", "fog", "snow"]
STEPS = {"baseline": 800, "dd": 500}

# The other behaviour of each field (what a config without it reads back as).
OTHER = {
    "noise": {"noise": {"probability": 0.5, "kind": "uniform"}},
    "noise-form": {"noise": {"kind": "uniform"}},
    "jitter-order": {"jitter": {"order": "random"}},
    "flip": {"flip": "sample"},
    "arithmetic": {"pixel_arithmetic": "float"},
    "intrinsics": {"intrinsics_scaling": "pixel-centre"},
    "drop-last": {"drop_last": True},
    "teacher-bn": {"teacher_bn": "eval"},
    "teacher-norm": {"teacher_normalization": "own"},
}
BASELINE_OLD = ["noise", "jitter-order", "flip", "arithmetic", "intrinsics", "drop-last"]
DD_OLD = ["noise-form", "jitter-order", "flip", "arithmetic", "drop-last", "teacher-bn", "teacher-norm"]
# Changes that cannot act on this world, run only as part of the whole other behaviour: its
# frames are rendered at the network size (the intrinsics are not rescaled) and its 228 training
# samples fill 57 batches of 4 (no last, smaller batch).
NO_OP_HERE = {"intrinsics", "drop-last"}


def run(cmd, log):
    print("+", " ".join(cmd), flush=True)
    os.makedirs(os.path.dirname(log), exist_ok=True)
    with open(log, "w") as f:
        subprocess.run(cmd, check=True, stdout=f, stderr=subprocess.STDOUT, cwd=ROOT)


def toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(v)


def toml_dump(table, prefix=""):
    """A TOML text of nested dicts of scalars and lists (what a DepthConfig holds)."""
    lines = [f"{k} = {toml_value(v)}" for k, v in table.items() if not isinstance(v, dict)]
    for k, v in table.items():
        if isinstance(v, dict):
            name = f"{prefix}{k}"
            lines.append(f"\n[{name}]")
            lines.append(toml_dump(v, name + "."))
    return "\n".join(lines)


def merge(base, patch):
    for k, v in patch.items():
        if isinstance(v, dict):
            merge(base.setdefault(k, {}), v)
        else:
            base[k] = v


def world():
    w = os.path.join(OUT, "world")
    if not os.path.exists(os.path.join(w, "test.jsonl")):
        run([f"{BIN}/md4all-data", "synth", "--preset", "small", "--seed", "0", "--out", w],
            os.path.join(OUT, "world.log"))
    return w


def resolved(method, teacher, w):
    """The faithful config of `method` as `md4all-depth train` resolves it (a 0-step run)."""
    d = os.path.join(OUT, f"config-{method}")
    if not os.path.exists(os.path.join(d, "config.toml")):
        cmd = [f"{BIN}/md4all-depth", "train", "--method", method, "--preset", "demo", "--size", "96x320",
               "--data", os.path.join(w, "train.jsonl"), "--max-steps", "0", "--run", d]
        if method == "dd":
            cmd += ["--translations", "oracle", "--mix", "0.66", "--teacher", teacher]
        run(cmd, d + ".log")
    with open(os.path.join(d, "config.toml"), "rb") as f:
        return tomllib.load(f)


def train_and_eval(name, cfg, w):
    r = os.path.join(OUT, name)
    report = os.path.join(r, "eval", "test.json")
    if os.path.exists(report):
        return r
    os.makedirs(OUT, exist_ok=True)
    path = os.path.join(OUT, f"{name}.toml")
    with open(path, "w") as f:
        f.write(toml_dump(cfg) + "\n")
    method = cfg["train"]["method"]
    steps = str(STEPS[method])
    if os.path.exists(os.path.join(r, "config.toml")):
        # A run killed before its evaluation resumes from its newest checkpoint.
        run([f"{BIN}/md4all-depth", "train", "--run", r, "--resume", "--max-steps", steps], r + ".resume.log")
    else:
        run([f"{BIN}/md4all-depth", "train", "--config", path, "--run", r, "--max-steps", steps], r + ".train.log")
    run([f"{BIN}/md4all-depth", "eval", "--run", r, "--manifest", os.path.join(w, "test.jsonl"),
         "--out", os.path.join(r, "eval", "test")], r + ".eval.log")
    return r


def variant(base, changes, seed=None, teacher=None):
    cfg = json.loads(json.dumps(base))
    for c in changes:
        merge(cfg["train"], OTHER[c])
    if seed is not None:
        cfg["train"]["seed"] = seed
    if teacher is not None:
        cfg["data"]["teacher"] = teacher
    return cfg


def wanted(name):
    return ONLY is None or name in ONLY


def latest(r):
    ck = sorted(os.listdir(os.path.join(r, "checkpoints")))
    return os.path.join(r, "checkpoints", ck[-1])


def main():
    w = world()
    rows = []  # (name, run folder)
    base = resolved("baseline", None, w)
    runs = {}
    plan = [("baseline", []), ("baseline, other", BASELINE_OLD)]
    plan += [(f"baseline, other {c}", [c]) for c in BASELINE_OLD if c not in NO_OP_HERE]
    for name, changes in plan:
        if wanted(name) or name in ("baseline", "baseline, other"):
            runs[name] = train_and_eval(name.replace(", ", "-").replace(" ", "-"), variant(base, changes), w)
            rows.append((name, runs[name]))
    for s in SEEDS[1:]:
        for name, changes, slug in [(f"baseline, seed {s}", [], f"baseline-seed-{s}"),
                                    (f"baseline, other, seed {s}", BASELINE_OLD, f"baseline-other-seed-{s}")]:
            if wanted(name):
                rows.append((name, train_and_eval(slug, variant(base, changes, seed=s), w)))
    teacher, teacher_old = latest(runs["baseline"]), latest(runs["baseline, other"])
    dd = resolved("dd", teacher, w)
    plan = [("md4all-DD", [], teacher), ("md4all-DD, other", DD_OLD, teacher_old),
            ("md4all-DD, other teacher", [], teacher_old)]
    plan += [(f"md4all-DD, other {c}", [c], teacher) for c in DD_OLD if c not in NO_OP_HERE]
    for name, changes, t in plan:
        if wanted(name) or name in ("md4all-DD", "md4all-DD, other"):
            r = train_and_eval(name.replace(", ", "-").replace(" ", "-"), variant(dd, changes, teacher=t), w)
            rows.append((name, r))
    for s in SEEDS[1:]:
        for name, changes, t, slug in [(f"md4all-DD, seed {s}", [], teacher, f"dd-seed-{s}"),
                                       (f"md4all-DD, other, seed {s}", DD_OLD, teacher_old, f"dd-other-seed-{s}")]:
            if wanted(name):
                rows.append((name, train_and_eval(slug, variant(dd, changes, seed=s, teacher=t), w)))

    lines = []
    for mode, title in [("gt", "LiDAR, median-scaled absRel"), ("raw", "LiDAR, metric absRel (raw)")]:
        lines.append(f"\n{title} (test split, 80 m cap):\n")
        lines.append("| run | " + " | ".join(CONDITIONS) + " |")
        lines.append("| --- |" + " ---: |" * len(CONDITIONS))
        values = {}
        for name, r in rows:
            rep = json.load(open(os.path.join(r, "eval", "test.json")))["report"]["results"][mode]["80"]
            values[name] = [rep[c]["metrics"]["abs_rel"] for c in CONDITIONS]
            lines.append(f"| {name} | " + " | ".join(f"{v:.3f}" for v in values[name]) + " |")
        # Mean and population std over the seeds of the faithful and the other runs.
        for first in ["baseline", "baseline, other", "md4all-DD", "md4all-DD, other"]:
            group = [values[first]] + [values[f"{first}, seed {s}"] for s in SEEDS[1:] if f"{first}, seed {s}" in values]
            if len(group) < 2:
                continue
            cells = []
            for i in range(len(CONDITIONS)):
                col = [g[i] for g in group]
                m = sum(col) / len(col)
                sd = (sum((v - m) ** 2 for v in col) / len(col)) ** 0.5
                cells.append(f"{m:.3f} ± {sd:.3f}")
            lines.append(f"| **{first}, mean ± std of {len(group)} seeds** | " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    print(text)
    with open(os.path.join(OUT, "results.md"), "w") as f:
        f.write(text)


if __name__ == "__main__":
    main()
