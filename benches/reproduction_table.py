#!/usr/bin/env python3
"""The README's synthetic-reproduction table from the files the pipeline wrote: absRel per
condition (test split, 80 m cap) of every run of pipelines/synthetic-reproduction.toml, against
the exact dense depth and the LiDAR, metric (raw) and median-scaled (gt); mean ± sample sd over
the file's `seeds` where it has them, and the constant-depth row of the pipeline's own tables
(results-<gt>-gt.md).

    python3 benches/reproduction_table.py [runs/reproduction] [pipelines/synthetic-reproduction.toml]
"""
import json
import re
import statistics
import sys
import tomllib

out = sys.argv[1] if len(sys.argv) > 1 else "runs/reproduction"
pipeline = sys.argv[2] if len(sys.argv) > 2 else "pipelines/synthetic-reproduction.toml"
spec = tomllib.load(open(pipeline, "rb"))
runs = [r["name"] for r in spec["depth"]]
seeds = spec.get("seeds", [])
conds = ["day-clear", "night", "day-rain", "night-rain", "fog", "snow"]
CONSTANT = "constant depth, median-scaled"


def slug(name):
    return "-".join(w for w in re.split(r"[^a-z0-9]+", name.lower()) if w)


def reports(name, gt):
    """The eval reports of one row, one per seed that has finished."""
    stems = [f"{slug(name)}-seed-{s}" for s in seeds] if seeds else [slug(name)]
    found = []
    for stem in stems:
        try:
            found.append(json.load(open(f"{out}/eval/{stem}-{gt}.json"))["report"]["results"])
        except FileNotFoundError:
            pass  # not run yet (the pipeline resumes where it stopped)
    return found


def constant_row(gt):
    """The pipeline table's constant-depth absRel per condition (its first cell per condition)."""
    try:
        lines = open(f"{out}/results-{gt}-gt.md").read().splitlines()
    except FileNotFoundError:
        return None
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    for line in lines:
        cells = [c.strip() for c in line.strip("|").split("|")]
        if cells[0] == CONSTANT:
            return [float(cells[header.index(f"{c} absRel")]) for c in conds]
    return None


def cell(values):
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{statistics.mean(values):.3f} ± {statistics.stdev(values):.3f}"


spread_note = f" (mean ± sd, n = {len(seeds)})" if seeds else ""
print("| run | " + " | ".join(conds) + " |")
print("| --- |" + " ---: |" * len(conds))
for gt, mode, title in [
    ("dense", "gt", "dense depth, median-scaled"),
    ("dense", "raw", "dense depth, metric (raw)"),
    ("lidar", "gt", "LiDAR, median-scaled"),
    ("lidar", "raw", "LiDAR, metric (raw)"),
]:
    print(f"| *{title}{spread_note}* |" + " |" * len(conds))
    rows = {}
    for name in runs:
        found = reports(name, gt)
        if found:
            rows[name] = [[r[mode]["80"][c]["metrics"]["abs_rel"] for r in found] for c in conds]
    # The best mean of each column in bold, within the self-supervised and the supervised rows.
    groups = [[n for n in rows if "AdaBins" not in n and "supervised" not in n],
              [n for n in rows if "AdaBins" in n or "supervised" in n]]
    best = {(g, i): min(statistics.mean(rows[n][i]) for n in group)
            for g, group in enumerate(groups) if group for i in range(len(conds))}
    for name in rows:
        g = 0 if name in groups[0] else 1
        cells = []
        for i, values in enumerate(rows[name]):
            c = cell(values)
            cells.append(f"**{c}**" if statistics.mean(values) == best[(g, i)] else c)
        print(f"| {name} | " + " | ".join(cells) + " |")
    constant = constant_row(gt)
    if constant is not None and mode == "gt":
        print(f"| {CONSTANT} | " + " | ".join(f"{v:.3f}" for v in constant) + " |")
