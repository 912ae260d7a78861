#!/usr/bin/env python3
"""The PyTorch reference of `forkgan bench`: the same ForkGAN (md4all preset: the port's
generator with demodulated convs, dilated residual blocks and bilinear up-sampling; ms-PatchGAN
discriminators for 3 image kinds × 2 domains; the domain classifier) doing the same training
step (one forward; generator step; three discriminator-kind steps on detached fakes; classifier
step), timed the same way (one warm-up step, then the mean of N steps), fp32, same threads.

    forkgan bench --preset md4all --size 256x512 --steps 3
    python3 benches/forkgan_pytorch.py --size 256x512 --steps 3

Needs torch (an oracle for comparison, never a dependency of the toolkit).
"""
import argparse
import json
import resource
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


class Demod(nn.Module):
    def __init__(self, cin, cout, k, stride=1, padding=0, dilation=1):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(1, cout, cin, k, k) * 0.02)
        self.stride, self.padding, self.dilation = stride, padding, dilation

    def forward(self, x):
        w = self.weight[0]
        w = w * torch.rsqrt(w.pow(2).sum(dim=(1, 2, 3), keepdim=True) + 1e-8)
        return F.conv2d(x, w, None, self.stride, self.padding, self.dilation)


class Block(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.c1, self.c2 = Demod(d, d, 3, dilation=2), Demod(d, d, 3, dilation=2)

    def forward(self, x):
        h = F.relu(self.c1(F.pad(x, (3, 3, 3, 3), mode="reflect")))
        return x + self.c2(F.pad(h, (1, 1, 1, 1), mode="reflect"))


class Decoder(nn.Module):
    def __init__(self, g, k, plain_final, noise):
        super().__init__()
        self.blocks = nn.ModuleList([Block(4 * g) for _ in range(k)])
        self.up1, self.up2 = Demod(4 * g, 2 * g, 3), Demod(2 * g, g, 3)
        self.final = nn.Conv2d(g, 3, 7) if plain_final else Demod(g, 3, 7)
        self.noise = noise

    def forward(self, z, train=True):
        h = z + torch.randn_like(z) * 0.02 if (train and self.noise) else z
        for i, b in enumerate(self.blocks):
            h = b(h)
            if i == 0 and train and self.noise:
                h = h + torch.randn_like(h) * 0.02
        for up in (self.up1, self.up2):
            h = F.interpolate(h, scale_factor=2, mode="bilinear", align_corners=False)
            h = F.relu(up(F.pad(h, (1, 1, 1, 1), mode="reflect")))
        return torch.tanh(self.final(F.pad(h, (3, 3, 3, 3), mode="reflect")))


class Generator(nn.Module):
    def __init__(self, g=64, n_blocks=9):
        super().__init__()
        self.stem, self.d1, self.d2 = Demod(3, g, 7), Demod(g, 2 * g, 3, 2, 1), Demod(2 * g, 4 * g, 3, 2, 1)
        self.enc = nn.ModuleList([Block(4 * g) for _ in range((n_blocks + 1) // 2)])
        self.trans = Decoder(g, n_blocks // 2, False, False)
        self.rec = Decoder(g, n_blocks // 2, True, True)

    def encode(self, x):
        h = F.relu(self.stem(F.pad(x, (3, 3, 3, 3), mode="reflect")))
        h = F.relu(self.d2(F.relu(self.d1(h))))
        for b in self.enc:
            h = b(h)
        return h


def patch_gan(ndf=64):
    return nn.Sequential(
        nn.Conv2d(3, ndf, 4, 2, 1), nn.LeakyReLU(0.2),
        nn.Conv2d(ndf, 2 * ndf, 4, 2, 1, bias=False), nn.LeakyReLU(0.2),
        nn.Conv2d(2 * ndf, 4 * ndf, 4, 2, 1, bias=False), nn.LeakyReLU(0.2),
        nn.Conv2d(4 * ndf, 8 * ndf, 4, 1, 1, bias=False), nn.LeakyReLU(0.2),
        nn.Conv2d(8 * ndf, 1, 4, 1, 1))


class MultiScale(nn.Module):
    def __init__(self, ndf=64, n=3):
        super().__init__()
        self.layers = nn.ModuleList([patch_gan(ndf) for _ in range(n)])

    def forward(self, x):
        out = []
        for i, d in enumerate(reversed(self.layers)):
            out.append(d(x))
            if i + 1 < len(self.layers):
                x = F.avg_pool2d(x, 3, 2, 1, count_include_pad=False)
        return out


class Classifier(nn.Module):
    def __init__(self, g=64):
        super().__init__()
        self.c = nn.ModuleList([nn.Conv2d(4 * g, 4 * g, 3, 2), nn.Conv2d(4 * g, 2 * g, 3, 2), nn.Conv2d(2 * g, 2 * g, 3, 2)])
        self.head = nn.Conv2d(2 * g, 1, 1)

    def forward(self, z):
        for c in self.c:
            z = F.leaky_relu(F.instance_norm(c(z)), 0.2)
        return self.head(z).mean(dim=(1, 2))


def lsgan(preds, target):
    return sum(((p - target) ** 2).mean() for p in preds)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--size", default="256x512")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--device", default="cpu", help="cpu or cuda[:N] (every tensor and module is made there)")
    a = p.parse_args()
    h, w = (int(v) for v in a.size.split("x"))
    cuda = a.device.startswith("cuda")
    torch.set_default_device(a.device)
    torch.manual_seed(0)
    gxy, gyx = Generator(), Generator()
    ds = [MultiScale() for _ in range(6)]
    c = Classifier()
    adam = lambda ps: torch.optim.Adam(ps, lr=1e-4, betas=(0.5, 0.999), eps=1e-4)
    opt_g = adam(list(gxy.parameters()) + list(gyx.parameters()))
    opt_d = [adam(list(ds[2 * k].parameters()) + list(ds[2 * k + 1].parameters())) for k in range(3)]
    opt_c = adam(c.parameters())
    x = torch.rand(a.batch, 3, h, w) * 2 - 1
    y = torch.rand(a.batch, 3, h, w) * 2 - 1
    bce = lambda l, t: F.binary_cross_entropy_with_logits(l, torch.full_like(l, t))

    def step():
        zx = gxy.encode(x); fy = gxy.trans(zx); rx = gxy.rec(zx)
        zy = gyx.encode(y); fx = gyx.trans(zy); ry = gyx.rec(zy)
        ztx = gyx.encode(fy); cx = gyx.trans(ztx); refy = gyx.rec(ztx)
        zty = gxy.encode(fx); cy = gxy.trans(zty); refx = gxy.rec(zty)
        for m in ds + [c]:
            m.requires_grad_(False)
        fakes = [fy, fx, ry, rx, refy, refx]
        adv = sum(lsgan(d(f), 1.0) for d, f in zip(ds, fakes))
        cyc = 10 * ((cx - x).abs().mean() + (cy - y).abs().mean())
        rec = 10 * ((rx - x).abs().mean() + (ry - y).abs().mean())
        m = lambda z: z.mean(dim=1, keepdim=True)
        perc = 20 * ((m(zx) - m(ztx)).abs().mean() + (m(zy) - m(zty)).abs().mean())
        cls = 0.25 * sum(bce(c(z), t) for z, t in zip([zx, zy, ztx, zty], [1.0, 0.0, 0.0, 1.0]))
        opt_g.zero_grad()
        (adv + cyc + rec + perc + cls).backward()
        opt_g.step()
        for m_ in ds + [c]:
            m_.requires_grad_(True)
        reals = [y, x, y, x, y, x]
        for k in range(3):
            loss = sum(0.5 * (lsgan(ds[i](reals[i]), 1.0) + lsgan(ds[i](fakes[i].detach()), 0.0)) for i in (2 * k, 2 * k + 1))
            opt_d[k].zero_grad()
            loss.backward()
            opt_d[k].step()
        lc = 0.25 * sum(bce(c(z.detach()), t) for z, t in zip([zx, zy, ztx, zty], [0.0, 1.0, 1.0, 0.0]))
        opt_c.zero_grad()
        lc.backward()
        opt_c.step()

    sync = torch.cuda.synchronize if cuda else (lambda: None)
    step()
    sync()
    t0 = time.perf_counter()
    for _ in range(a.steps):
        step()
    sync()
    per = (time.perf_counter() - t0) / a.steps
    out = {
        "pipeline": "pytorch eager", "torch": torch.__version__, "threads": torch.get_num_threads(),
        "device": a.device, "size": [h, w], "batch": a.batch, "train_steps": a.steps,
        "train_seconds_per_step": per, "train_steps_per_second": 1 / per,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    if cuda:
        out["peak_gpu_mb"] = torch.cuda.max_memory_allocated() / 2**20
        out["gpu"] = torch.cuda.get_device_name()
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
