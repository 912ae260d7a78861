#!/usr/bin/env python3
"""Checks a nuScenes-format export against the official nuScenes devkit.

What it checks:
  1. `NuScenes(version, dataroot)` of the official devkit loads the export (every table, the
     reverse indexes, a map mask for every map record).
  2. For every sample of each manifest written by our reader (`md4all-data manifest nuscenes`),
     the devkit's `NuScenesExplorer.map_pointcloud_to_image(LIDAR_TOP, CAM_FRONT)` (its defaults,
     min_dist 1.0) gives the projected LiDAR points and their depths; each point's pixel is taken
     with md4all's truncating cast (`points.astype(np.int32)`, md4all/md4all
     data/nuscenes_dataset.py `generate_image_from_points`: floor, as the devkit keeps only
     coordinates above 1). A point matches when our 16-bit ground-truth PNG (metres x 256,
     docs/design/data.md §5.5 and crates/dataset/src/depth_png.rs) holds its depth at that pixel
     within the PNG's quantization (half a step, 1/512 m) plus 1e-4 relative, or the depth of
     another devkit point on the same pixel (our reader, like md4all's numpy assignment, keeps
     the last point in the devkit's order; several points can share one pixel).
     Also compared pixel by pixel against md4all's rule (the last point wins): pixels that agree,
     pixels only the devkit fills, pixels only our map fills.
  It prints the samples checked, the points projected, the share of points matched and the worst
  mismatches, and exits 1 when the share is under --min-share (default 0.99) or no sample was
  checked.

Python packages (a venv): nuscenes-devkit (1.2.0 checked), "numpy<2", and what the devkit imports
(opencv-python-headless, matplotlib, pyquaternion, Pillow come with it):

  python3 -m venv /tmp/devkit-venv
  /tmp/devkit-venv/bin/pip install nuscenes-devkit "numpy<2"

Making the inputs (CARGO_TARGET_DIR as for any build; the manifests keep the ground truth at the
camera's native size, the default `--gt-size native`, with or without `--size`):

  md4all-data synth --preset tiny --out W
  md4all-data export nuscenes --world W --out NUS          # v1.0-trainval by default
  md4all-data manifest nuscenes --root NUS --version v1.0-trainval --split val --out M
  md4all-data manifest nuscenes --root NUS --version v1.0-trainval --split train --out M

Running it:

  /tmp/devkit-venv/bin/python scripts/check_nuscenes_devkit.py --root NUS \\
      --version v1.0-trainval M/val.jsonl M/train.jsonl
"""
import argparse
import json
import os
import sys

import numpy as np
from PIL import Image
from nuscenes.nuscenes import NuScenes, NuScenesExplorer

# The depth PNG's scale (KITTI convention: value = round(metres * 256), 0 = no depth).
DEPTH_SCALE = 256.0
# The largest depth the 16-bit PNG holds (m); deeper points cannot be stored.
MAX_DEPTH = 65535.0 / DEPTH_SCALE


def tolerance(depth):
    """How far a stored depth may lie from the devkit's: half a quantization step, plus 1e-4
    relative for float32-versus-float64 differences in the transform chain."""
    return 0.5 / DEPTH_SCALE + 1e-4 * np.abs(depth)


def read_depth_png(path):
    """A 16-bit greyscale depth PNG as metres (0 = no depth)."""
    img = Image.open(path)
    if img.mode not in ("I;16", "I;16B", "I"):
        raise SystemExit(f"{path}: a depth map must be a 16-bit grey PNG, this one is mode {img.mode}")
    return np.asarray(img, dtype=np.float64) / DEPTH_SCALE


def read_manifest(path):
    """The samples of a manifest (one JSON object a line) and the folder its paths are relative to."""
    with open(path) as f:
        samples = [json.loads(line) for line in f if line.strip()]
    return samples, os.path.dirname(os.path.abspath(path))


def check_sample(nusc, explorer, sample, base):
    """Compares one manifest sample with the devkit. Returns a dict of counts and mismatches."""
    sample_token = sample["id"].rsplit("/", 1)[-1]
    rec = nusc.get("sample", sample_token)
    cam_token, lidar_token = rec["data"]["CAM_FRONT"], rec["data"]["LIDAR_TOP"]
    cam = nusc.get("sample_data", cam_token)
    # The manifest's image is the devkit's CAM_FRONT key frame of the sample (unless resized).
    image = os.path.realpath(os.path.join(base, sample["image"]))
    if not sample["image"].startswith("images/") and image != os.path.realpath(
        os.path.join(nusc.dataroot, cam["filename"])
    ):
        raise SystemExit(f"{sample['id']}: manifest image {image} is not the devkit's {cam['filename']}")
    points, depths, im = explorer.map_pointcloud_to_image(pointsensor_token=lidar_token, camera_token=cam_token)
    gt = read_depth_png(os.path.join(base, sample["depth"]))
    if gt.shape != (im.size[1], im.size[0]):
        raise SystemExit(
            f"{sample['id']}: ground truth is {gt.shape[1]}x{gt.shape[0]}, the image {im.size[0]}x{im.size[1]}: "
            f"write the manifest with --gt-size native"
        )
    u = points[0].astype(np.int32)
    v = points[1].astype(np.int32)
    depths = np.asarray(depths, dtype=np.float64)
    stored = gt[v, u]
    # md4all's rule: the last point on a pixel wins (numpy fancy assignment in order).
    reference = np.zeros_like(gt)
    reference[v, u] = depths
    # A point matches its own depth or the depth of any other point on its pixel.
    pixel = v.astype(np.int64) * gt.shape[1] + u
    order = np.argsort(pixel, kind="stable")
    matched = np.abs(stored - depths) <= tolerance(depths)
    ps, ds, ss = pixel[order], depths[order], stored[order]
    starts = np.flatnonzero(np.r_[True, ps[1:] != ps[:-1]])
    ends = np.r_[starts[1:], len(ps)]
    for a, b in zip(starts, ends):
        if b - a > 1:
            hit = bool(np.any(np.abs(ss[a] - ds[a:b]) <= tolerance(ds[a:b])))
            matched[order[a:b]] |= hit
    too_deep = depths > MAX_DEPTH
    # Pixel by pixel against md4all's rule.
    ref_on, gt_on = reference > 0, gt > 0
    # A reference depth beyond the PNG's range reads as empty in our map: expected.
    ref_storable = ref_on & (reference <= MAX_DEPTH)
    both = ref_storable & gt_on
    pixel_ok = np.abs(gt[both] - reference[both]) <= tolerance(reference[both])
    bad = np.flatnonzero(~matched & ~too_deep)
    worst = sorted(
        (
            (abs(stored[i] - depths[i]), sample["id"], int(u[i]), int(v[i]), float(depths[i]), float(stored[i]))
            for i in bad
        ),
        reverse=True,
    )[:20]
    return {
        "points": len(depths),
        "matched": int(np.count_nonzero(matched & ~too_deep)),
        "too_deep": int(np.count_nonzero(too_deep)),
        "pixels_devkit": int(np.count_nonzero(ref_storable)),
        "pixels_agree": int(np.count_nonzero(pixel_ok)),
        "pixels_differ": int(np.count_nonzero(~pixel_ok)),
        "pixels_only_devkit": int(np.count_nonzero(ref_storable & ~gt_on)),
        "pixels_only_ours": int(np.count_nonzero(gt_on & ~ref_on)),
        "max_abs_diff": float(np.max(np.abs(gt[both] - reference[both]), initial=0.0)),
        "worst": worst,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", required=True, help="the export (holds VERSION/, samples/, sweeps/, maps/)")
    ap.add_argument("--version", default="v1.0-trainval")
    ap.add_argument("--min-share", type=float, default=0.99, help="fail below this share of matched points")
    ap.add_argument("--worst", type=int, default=10, help="how many of the worst mismatches to print")
    ap.add_argument("manifests", nargs="+", help="SPLIT.jsonl files written by md4all-data manifest nuscenes")
    args = ap.parse_args()

    nusc = NuScenes(version=args.version, dataroot=args.root, verbose=False)
    explorer = NuScenesExplorer(nusc)
    print(
        f"devkit loaded {args.root} ({args.version}): {len(nusc.scene)} scenes, {len(nusc.sample)} samples, "
        f"{len(nusc.sample_data)} sample_data, {len(nusc.map)} map(s) with masks "
        + ", ".join(f"{m['mask'].mask().shape[1]}x{m['mask'].mask().shape[0]}" for m in nusc.map)
    )
    total = {k: 0 for k in ("samples", "points", "matched", "too_deep", "pixels_devkit", "pixels_agree",
                            "pixels_differ", "pixels_only_devkit", "pixels_only_ours")}
    max_abs_diff, worst = 0.0, []
    for path in args.manifests:
        samples, base = read_manifest(path)
        split = {k: 0 for k in ("points", "matched", "too_deep")}
        for sample in samples:
            r = check_sample(nusc, explorer, sample, base)
            for k in total:
                if k != "samples":
                    total[k] += r[k]
            for k in split:
                split[k] += r[k]
            max_abs_diff = max(max_abs_diff, r["max_abs_diff"])
            worst.extend(r["worst"])
        total["samples"] += len(samples)
        checked = split["points"] - split["too_deep"]
        share = split["matched"] / checked if checked else float("nan")
        print(f"{path}: {len(samples)} samples, {split['points']} points projected, "
              f"{split['matched']}/{checked} matched ({100 * share:.3f} %)")
    checked = total["points"] - total["too_deep"]
    share = total["matched"] / checked if checked else 0.0
    print(f"samples checked: {total['samples']}")
    print(f"points projected by the devkit: {total['points']} "
          f"({total['too_deep']} beyond the PNG's {MAX_DEPTH:.2f} m, not counted)")
    print(f"points matched: {total['matched']}/{checked} = {100 * share:.3f} %")
    print(f"pixels vs md4all's last-point rule: {total['pixels_agree']}/{total['pixels_devkit']} agree, "
          f"{total['pixels_differ']} differ, {total['pixels_only_devkit']} only in the devkit's, "
          f"{total['pixels_only_ours']} only in ours; max |ours - devkit| {max_abs_diff:.6f} m")
    worst.sort(reverse=True)
    if worst:
        print(f"worst mismatches of {checked - total['matched']} points (|ours - devkit| m, sample, "
              f"pixel (u, v), devkit depth m, ours m):")
        for w in worst[: args.worst]:
            print(f"  {w[0]:.4f}  {w[1]}  ({w[2]}, {w[3]})  {w[4]:.4f}  {w[5]:.4f}")
    else:
        print("worst mismatches: none")
    ok = total["samples"] > 0 and share >= args.min_share
    print("OK" if ok else f"FAIL: share under {100 * args.min_share:.1f} %")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
