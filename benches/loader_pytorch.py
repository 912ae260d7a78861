#!/usr/bin/env python3
"""The PyTorch reference of `md4all-data bench`: a DataLoader + PIL pipeline doing the same work
per sample as our loader (three frames decoded, Lanczos-resized, one colour-jitter parameter set
shared by all frames, noise on half the samples, a flip on half, depth/pose/teacher copies
normalized with md4all's nuScenes day statistics), with the same number of worker processes.

    md4all-data bench --workers 2                      # renders data/bench-loader-900x1600 once
    python3 benches/loader_pytorch.py data/bench-loader-900x1600/train.jsonl --workers 2
    python3 benches/loader_pytorch.py data/bench-loader-900x1600/train.jsonl --workers 2 --draft

Needs torch and torchvision (an oracle for comparison, never a dependency of the toolkit).
"""
import argparse
import json
import os
import resource
import time

import torch
import torchvision.transforms as T
import torchvision.transforms.functional as F
from PIL import Image
from torch.utils.data import DataLoader, Dataset

DAY_MEAN, DAY_STD = 0.4130, 0.2093


class Triplets(Dataset):
    def __init__(self, manifest, size, repeat, draft):
        self.root = os.path.dirname(manifest)
        with open(manifest) as f:
            self.samples = [json.loads(line) for line in f if line.strip()]
        self.h, self.w = size
        self.repeat = repeat
        self.draft = draft
        self.jitter = T.ColorJitter(0.2, 0.2, 0.2, 0.05)

    def __len__(self):
        return len(self.samples) * self.repeat

    def __getitem__(self, i):
        s = self.samples[i % len(self.samples)]
        frames = []
        for rel in (s["image"], s["prev"], s["next"]):
            img = Image.open(os.path.join(self.root, rel))
            if self.draft:
                # libjpeg's DCT scaling: the smallest of 1/1, 1/2, 1/4, 1/8 still >= the size.
                img.draft("RGB", (self.w, self.h))
            img = img.convert("RGB")
            frames.append(F.to_tensor(img.resize((self.w, self.h), Image.LANCZOS)))
        fn_idx, b, c, sat, h = T.ColorJitter.get_params(
            self.jitter.brightness, self.jitter.contrast, self.jitter.saturation, self.jitter.hue)
        aug = []
        for x in frames:
            for fn in fn_idx:
                if fn == 0:
                    x = F.adjust_brightness(x, b)
                elif fn == 1:
                    x = F.adjust_contrast(x, c)
                elif fn == 2:
                    x = F.adjust_saturation(x, sat)
                else:
                    x = F.adjust_hue(x, h)
            aug.append(x)
        if torch.rand(1).item() < 0.5:
            aug = [(x + torch.empty_like(x).uniform_(0.005, 0.05)).clamp(0, 1) for x in aug]
        depth_input = aug[0].clone()
        teacher = frames[0].clone()
        if torch.rand(1).item() < 0.5:
            frames = [x.flip(-1) for x in frames]
            aug = [x.flip(-1) for x in aug]
            depth_input = depth_input.flip(-1)
            teacher = teacher.flip(-1)
        norm = lambda x: (x - DAY_MEAN) / DAY_STD
        k = torch.tensor(s["intrinsics"], dtype=torch.float32)
        return {
            "color": torch.stack(frames),
            "pose": torch.stack([norm(x) for x in aug]),
            "depth_input": norm(depth_input),
            "teacher": norm(teacher),
            "intrinsics": k,
        }


def main():
    p = argparse.ArgumentParser()
    p.add_argument("manifest")
    p.add_argument("--size", default="320x576")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--batches", type=int, default=12)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--draft", action="store_true",
                   help="decode JPEGs at a reduced DCT scale first (PIL's Image.draft)")
    a = p.parse_args()
    h, w = (int(v) for v in a.size.split("x"))
    n = sum(1 for line in open(a.manifest) if line.strip())
    repeat = -(-a.batch * (a.batches + 1) // n)
    ds = Triplets(a.manifest, (h, w), repeat, a.draft)
    dl = DataLoader(ds, batch_size=a.batch, shuffle=True, drop_last=True, num_workers=a.workers,
                    persistent_workers=False)
    it = iter(dl)
    next(it)  # warm-up: workers started, first batch
    start = time.perf_counter()
    timed = 0
    for _ in range(a.batches):
        timed += next(it)["color"].shape[0]
    secs = time.perf_counter() - start
    del it  # shuts the workers down, so their peak memory is counted below
    rss_self = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    rss_children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(json.dumps({
        "pipeline": "pytorch DataLoader + PIL" + (" with Image.draft" if a.draft else ""),
        "torch": torch.__version__,
        "size": [h, w],
        "batch": a.batch,
        "batches_timed": a.batches,
        "workers": a.workers,
        "samples_per_second": timed / secs,
        "seconds": secs,
        "peak_rss_mb_main": rss_self,
        "peak_rss_mb_largest_worker": rss_children,  # ru_maxrss of children: the largest one
    }, indent=2))


if __name__ == "__main__":
    main()
