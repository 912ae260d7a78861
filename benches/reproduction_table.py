#!/usr/bin/env python3
"""The README's synthetic-reproduction table from the files the pipeline wrote: absRel per
condition (test split, 80 m cap) of every run of pipelines/synthetic-reproduction.toml, against
the exact dense depth and the LiDAR, metric (raw) and median-scaled (gt).

    python3 benches/reproduction_table.py [runs/reproduction] [pipelines/synthetic-reproduction.toml]
"""
import json
import re
import sys
import tomllib

out = sys.argv[1] if len(sys.argv) > 1 else "runs/reproduction"
pipeline = sys.argv[2] if len(sys.argv) > 2 else "pipelines/synthetic-reproduction.toml"
runs = [r["name"] for r in tomllib.load(open(pipeline, "rb"))["depth"]]
conds = ["day-clear", "night", "day-rain", "night-rain", "fog", "snow"]


def slug(name):
    return "-".join(w for w in re.split(r"[^a-z0-9]+", name.lower()) if w)


print("| run | " + " | ".join(conds) + " |")
print("| --- |" + " ---: |" * len(conds))
for gt, mode, title in [
    ("dense", "gt", "dense depth, median-scaled"),
    ("dense", "raw", "dense depth, metric (raw)"),
    ("lidar", "gt", "LiDAR, median-scaled"),
]:
    print(f"| *{title}* |" + " |" * len(conds))
    rows = {}
    for name in runs:
        try:
            r = json.load(open(f"{out}/eval/{slug(name)}-{gt}.json"))["report"]["results"][mode]["80"]
        except FileNotFoundError:
            continue  # not run yet: the row is left out (the pipeline resumes where it stopped)
        rows[name] = [r[c]["metrics"]["abs_rel"] for c in conds]
    # The best of each column in bold, within the self-supervised and the supervised rows.
    groups = [[n for n in rows if "AdaBins" not in n and "supervised" not in n],
              [n for n in rows if "AdaBins" in n or "supervised" in n]]
    best = {(g, i): min(rows[n][i] for n in group)
            for g, group in enumerate(groups) if group for i in range(len(conds))}
    for name in rows:
        g = 0 if name in groups[0] else 1
        cells = [f"**{v:.3f}**" if v == best[(g, i)] else f"{v:.3f}" for i, v in enumerate(rows[name])]
        print(f"| {name} | " + " | ".join(cells) + " |")
