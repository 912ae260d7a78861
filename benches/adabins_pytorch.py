#!/usr/bin/env python3
"""The PyTorch reference of one supervised AdaBins training step, to time against the Rust (tch)
implementation (`md4all-depth bench --method supervised`) on the same CPU. Same model and losses
(docs/design/depth.md §1.6, §1.7, §2.7):

  * UnetAdaptiveBins exactly as `scripts/fixtures/adabins_reference.py` builds it (imported from
    there, the oracle our tests compare against): torchvision ResNet-18 taps, DecoderBN
    (512 → 256 → 128 → 64 → 32 → C), mViT (patch P, E, 4 heads, L layers, feed-forward F,
    learned positions), adaptive bins, hybrid regression at H/2;
  * input normalized by ImageNet's mean/std; train mode (BN batch statistics, dropout 0.1);
  * SILog (α 10, λ 0.85, bilinear align-corners upsampling to the GT, mask g > 1e-3, clamp) +
    0.1 × the bidirectional bin-centre chamfer, computed like ours (sort + searchsorted);
  * AdamW (wd 0.1) with two parameter groups (encoder at lr/10), global grad-norm clip 0.1.

Random inputs made once before timing: an image in [0, 1] and LiDAR-like sparse ground truth
(10 % of the pixels, 1–80 m). `--warmup` untimed steps, then `--steps` timed; the median is
reported as one JSON line on stdout.

    /tmp/tv/bin/python benches/adabins_pytorch.py --height 320 --width 576 --batch 1 --threads 2

Its counterpart (same networks and sizes):

    target/release/md4all-depth bench --method supervised --preset md4all --layers 18 \\
        --size 320x576 --batch 1 --steps 5

Needs torch and torchvision (an oracle for comparison, never a dependency of the toolkit).
"""
import argparse
import importlib.util
import json
import os
import resource
import statistics
import sys
import time

import torch
import torch.nn.functional as F

HERE = os.path.dirname(os.path.abspath(__file__))
spec = importlib.util.spec_from_file_location(
    "adabins_reference", os.path.join(HERE, "..", "scripts", "fixtures", "adabins_reference.py"))
ref = importlib.util.module_from_spec(spec)
spec.loader.exec_module(ref)

MIN_DEPTH = 1e-3
MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


def silog(pred, gt):
    pred = F.interpolate(pred, gt.shape[-2:], mode="bilinear", align_corners=True)
    mask = gt > MIN_DEPTH
    g = torch.log(torch.clamp(pred, min=MIN_DEPTH)[mask]) - torch.log(gt[mask])
    return 10 * torch.sqrt(torch.var(g) + 0.15 * torch.mean(g) ** 2)


def nearest_sq(x, sorted_seq):
    m = sorted_seq.numel()
    idx = torch.searchsorted(sorted_seq.detach(), x.detach())
    hi = idx.clamp(0, m - 1)
    lo = (idx - 1).clamp(0, m - 1)
    return torch.minimum((x - sorted_seq[hi]) ** 2, (x - sorted_seq[lo]) ** 2)


def chamfer(centres, gt):
    terms = []
    for c, g in zip(centres, gt.flatten(1)):
        g = g[g >= MIN_DEPTH]
        if g.numel() == 0:
            continue
        g, _ = g.sort()
        cs, _ = c.sort()
        terms.append(nearest_sq(c, g).mean() + nearest_sq(g, cs).mean())
    return torch.stack(terms).mean()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--height", type=int, default=320)
    ap.add_argument("--width", type=int, default=576)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--patch-size", type=int, default=16)
    ap.add_argument("--embedding", type=int, default=128)
    ap.add_argument("--layers", type=int, default=4)
    ap.add_argument("--feedforward", type=int, default=1024)
    ap.add_argument("--bins", type=int, default=256)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    e = args.embedding
    net = ref.UnetAdaptiveBins(n_bins=args.bins, c_out=e, n_queries=e, patch_size=args.patch_size,
                               embedding_dim=e, dim_feedforward=args.feedforward,
                               num_layers=args.layers, pos_len=500)
    net.train()
    lr = 3.57e-4
    enc = [p for n, p in net.named_parameters() if n.startswith("encoder.")]
    rest = [p for n, p in net.named_parameters() if not n.startswith("encoder.")]
    opt = torch.optim.AdamW([{"params": enc, "lr": lr / 10}, {"params": rest, "lr": lr}],
                            lr=lr, weight_decay=0.1)
    b, h, w = args.batch, args.height, args.width
    img = torch.rand(b, 3, h, w)
    keep = (torch.rand(b, 1, h, w) < 0.1).float()
    gt = (torch.rand(b, 1, h, w) * 79 + 1) * keep
    x = (img - MEAN) / STD

    def step():
        edges, pred = net(x)
        centres = 0.5 * (edges[:, 1:] + edges[:, :-1])
        loss = silog(pred, gt) + 0.1 * chamfer(centres, gt)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 0.1)
        opt.step()
        return loss.item()

    for _ in range(args.warmup):
        step()
    times, losses = [], []
    for i in range(args.steps):
        t = time.perf_counter()
        losses.append(step())
        times.append(time.perf_counter() - t)
        print(f"step {i}: {times[-1]:.3f} s", file=sys.stderr)
    med = statistics.median(times)
    print(json.dumps({
        "framework": f"pytorch {torch.__version__}",
        "method": "supervised (AdaBins)",
        "threads": torch.get_num_threads(),
        "height": h, "width": w, "batch": b,
        "tokens": (h // 2 // args.patch_size) * (w // 2 // args.patch_size),
        "step_s_median": med,
        "step_s_all": times,
        "samples_per_s": b / med,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "params": sum(p.numel() for p in net.parameters()),
        "loss_first": losses[0], "loss_last": losses[-1],
    }))


if __name__ == "__main__":
    main()
