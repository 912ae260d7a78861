#!/usr/bin/env python3
"""The PyTorch reference of one md4all self-supervised depth training step (the md4all
"baseline": Monodepth2 networks + PackNet-style warping + weak velocity supervision), to time
against the Rust (tch) implementation on the same CPU. It follows docs/design/depth.md §1–§2 and
the public md4all code (`models/{depth_net,pose_net}.py`, `models/md2/*`, `utils/camera.py`,
`utils/pose_utils.py`, `losses/{MultiViewPhotometricLoss,SmoothnessLoss,VelocityLoss,
TotalLoss}.py`):

  * depth net: ResNet-18/50 encoder (torchvision structure and parameter names, from scratch)
    on (x − 0.45)/0.225, Monodepth2 DepthDecoder (reflection-pad 3×3 convs with bias + ELU,
    nearest ×2, skips, sigmoid disparities at 4 scales), disp_to_depth with depth in [0.1, 80];
  * pose net: a separate ResNet with a 6-channel conv1 on [key, ref] (always key first),
    Monodepth2 PoseDecoder, first 6-vector only: Euler angles (R = Rx·Ry·Rz) + translation,
    M = T(t)·R used directly as the key→ref transform;
  * losses: each scale's d_s nearest-upsampled to H×W, backproject with K⁻¹, project with K·M
    (no epsilon), grid_sample bilinear / zeros / align_corners=True; photometric
    0.85·SSIM + 0.15·L1 with per-pixel min over [warp(−1), id(−1), warp(+1), id(+1)];
    edge-aware smoothness 1e-3/2^s on the mean-normalized upsampled d with the full-res image;
    velocity 0.02·mean|‖t̂‖ − ‖t‖|;
  * Adam, two parameter groups (depth, pose), lr 2e-4, betas (0.9, 0.999); fp32.

Random inputs are made once before timing (no data loading): a smooth random texture, with the
previous / next frames as horizontally shifted crops of it, a KITTI-like K at network size and
random GT translation norms. `--warmup` untimed steps, then `--steps` timed steps; the median is
reported. One JSON line goes to stdout, progress to stderr.

    python3 benches/depth_pytorch.py --height 192 --width 640 --batch 2 --steps 5 --warmup 1
    python3 benches/depth_pytorch.py --layers 50 --threads 2
    python3 benches/depth_pytorch.py --width-mult 32 --decoder-channels 8,16,32,64,128

Needs torch (an oracle for comparison, never a dependency of the toolkit).
"""
import argparse
import json
import resource
import statistics
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

MIN_DEPTH, MAX_DEPTH = 0.1, 80.0
SCALES = (0, 1, 2, 3)


# ---------------------------------------------------------------------------------------------
# ResNet (torchvision structure and names; base width w scales every stage: w, 2w, 4w, 8w)
# ---------------------------------------------------------------------------------------------

def conv3x3(cin, cout, stride=1):
    return nn.Conv2d(cin, cout, 3, stride, 1, bias=False)


def conv1x1(cin, cout, stride=1):
    return nn.Conv2d(cin, cout, 1, stride, bias=False)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin, planes, stride=1, downsample=None):
        super().__init__()
        self.conv1, self.bn1 = conv3x3(cin, planes, stride), nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2, self.bn2 = conv3x3(planes, planes), nn.BatchNorm2d(planes)
        self.downsample = downsample

    def forward(self, x):
        idt = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + idt)


class Bottleneck(nn.Module):
    """torchvision v1.5 bottleneck: the stride sits on the 3×3 conv."""
    expansion = 4

    def __init__(self, cin, planes, stride=1, downsample=None):
        super().__init__()
        self.conv1, self.bn1 = conv1x1(cin, planes), nn.BatchNorm2d(planes)
        self.conv2, self.bn2 = conv3x3(planes, planes, stride), nn.BatchNorm2d(planes)
        self.conv3, self.bn3 = conv1x1(planes, planes * 4), nn.BatchNorm2d(planes * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x):
        idt = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + idt)


class ResNetEncoder(nn.Module):
    """torchvision ResNet without avgpool/fc; returns the five Monodepth2 taps f0..f4.

    With width 64 the parameters (names and shapes) equal torchvision's resnet18/resnet50 minus
    `fc`; `in_ch` = 6 gives Monodepth2's ResNetMultiImageInput for the pose net.
    """

    def __init__(self, layers=18, width=64, in_ch=3):
        super().__init__()
        block, counts = {18: (BasicBlock, [2, 2, 2, 2]), 50: (Bottleneck, [3, 4, 6, 3])}[layers]
        self.inplanes = width
        self.conv1 = nn.Conv2d(in_ch, width, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = self._make_layer(block, width, counts[0])
        self.layer2 = self._make_layer(block, 2 * width, counts[1], 2)
        self.layer3 = self._make_layer(block, 4 * width, counts[2], 2)
        self.layer4 = self._make_layer(block, 8 * width, counts[3], 2)
        e = block.expansion
        self.num_ch_enc = [width, width * e, 2 * width * e, 4 * width * e, 8 * width * e]
        # torchvision's init (and Monodepth2's for the multi-image encoder)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.constant_(m.weight, 1)
                nn.init.constant_(m.bias, 0)

    def _make_layer(self, block, planes, blocks, stride=1):
        downsample = None
        if stride != 1 or self.inplanes != planes * block.expansion:
            downsample = nn.Sequential(conv1x1(self.inplanes, planes * block.expansion, stride),
                                       nn.BatchNorm2d(planes * block.expansion))
        mods = [block(self.inplanes, planes, stride, downsample)]
        self.inplanes = planes * block.expansion
        mods += [block(self.inplanes, planes) for _ in range(1, blocks)]
        return nn.Sequential(*mods)

    def forward(self, x):
        f0 = self.relu(self.bn1(self.conv1(x)))
        f1 = self.layer1(self.maxpool(f0))
        f2 = self.layer2(f1)
        f3 = self.layer3(f2)
        f4 = self.layer4(f3)
        return [f0, f1, f2, f3, f4]


# ---------------------------------------------------------------------------------------------
# Monodepth2 decoders
# ---------------------------------------------------------------------------------------------

class Conv3x3(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.pad = nn.ReflectionPad2d(1)
        self.conv = nn.Conv2d(cin, cout, 3)

    def forward(self, x):
        return self.conv(self.pad(x))


class ConvBlock(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.conv = Conv3x3(cin, cout)
        self.nonlin = nn.ELU(inplace=True)

    def forward(self, x):
        return self.nonlin(self.conv(x))


class DepthDecoder(nn.Module):
    """Monodepth2 DepthDecoder; `decoder.0..9` = upconv(4,0), upconv(4,1), …, upconv(0,1),
    `decoder.10..13` = dispconv(0..3), as in the reference state dicts."""

    def __init__(self, num_ch_enc, ch_dec=(16, 32, 64, 128, 256)):
        super().__init__()
        self.ch_dec = list(ch_dec)
        mods = []
        for i in range(4, -1, -1):
            cin = num_ch_enc[-1] if i == 4 else self.ch_dec[i + 1]
            mods.append(ConvBlock(cin, self.ch_dec[i]))
            cin = self.ch_dec[i] + (num_ch_enc[i - 1] if i > 0 else 0)
            mods.append(ConvBlock(cin, self.ch_dec[i]))
        mods += [Conv3x3(self.ch_dec[s], 1) for s in SCALES]
        self.decoder = nn.ModuleList(mods)

    def forward(self, feats):
        out = {}
        x = feats[-1]
        for k, i in enumerate(range(4, -1, -1)):
            x = self.decoder[2 * k](x)
            x = F.interpolate(x, scale_factor=2, mode="nearest")
            if i > 0:
                x = torch.cat([x, feats[i - 1]], 1)
            x = self.decoder[2 * k + 1](x)
            if i in SCALES:
                out[i] = torch.sigmoid(self.decoder[10 + i](x))
        return out


class PoseDecoder(nn.Module):
    """Monodepth2 PoseDecoder (one input feature set, 2 frames to predict for)."""

    def __init__(self, c_enc, frames=2):
        super().__init__()
        self.frames = frames
        self.net = nn.ModuleList([
            nn.Conv2d(c_enc, 256, 1),              # squeeze
            nn.Conv2d(256, 256, 3, 1, 1),          # pose 0
            nn.Conv2d(256, 256, 3, 1, 1),          # pose 1
            nn.Conv2d(256, 6 * frames, 1),         # pose 2
        ])

    def forward(self, f4):
        out = F.relu(self.net[0](f4))
        out = F.relu(self.net[1](out))
        out = F.relu(self.net[2](out))
        out = self.net[3](out)
        out = out.mean(3).mean(2)
        return 0.01 * out.view(-1, self.frames, 1, 6)


def normalize(x):
    """md4all `Dataset` normalization (= Monodepth2's): one scalar for all channels."""
    return (x - 0.45) / 0.225


def disp_to_depth_scaled(sigma):
    """The scaled inverse depth d in [1/80, 10] (what md4all calls "disp")."""
    min_disp, max_disp = 1.0 / MAX_DEPTH, 1.0 / MIN_DEPTH
    return min_disp + (max_disp - min_disp) * sigma


def euler2mat(angle):
    """PackNet convention: R = Rx(x)·Ry(y)·Rz(z)."""
    x, y, z = angle[:, 0], angle[:, 1], angle[:, 2]
    zeros, ones = torch.zeros_like(x), torch.ones_like(x)
    cz, sz, cy, sy, cx, sx = z.cos(), z.sin(), y.cos(), y.sin(), x.cos(), x.sin()
    zmat = torch.stack([cz, -sz, zeros, sz, cz, zeros, zeros, zeros, ones], 1).view(-1, 3, 3)
    ymat = torch.stack([cy, zeros, sy, zeros, ones, zeros, -sy, zeros, cy], 1).view(-1, 3, 3)
    xmat = torch.stack([ones, zeros, zeros, zeros, cx, -sx, zeros, sx, cx], 1).view(-1, 3, 3)
    return xmat.bmm(ymat).bmm(zmat)


def warp(ref, depth, K, R, t, rays):
    """Warp `ref` into the key view: X = D·K⁻¹p (`rays` = K⁻¹p, [B,3,HW]), X′ = K·(R·X + t),
    (u′, v′) = X′_xy / X′_z (no epsilon, as md4all's PackNet-style camera), normalized with the
    align-corners-true convention, bilinear grid_sample with zero padding."""
    b, _, h, w = ref.shape
    X = rays * depth.reshape(b, 1, -1)                                          # backproject
    Xc = (K @ R) @ X + K @ t.unsqueeze(-1)                                      # project, K·M
    u, v = Xc[:, 0] / Xc[:, 2], Xc[:, 1] / Xc[:, 2]
    grid = torch.stack([2 * u / (w - 1) - 1, 2 * v / (h - 1) - 1], -1).view(b, h, w, 2)
    return F.grid_sample(ref, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


# ---------------------------------------------------------------------------------------------
# Losses
# ---------------------------------------------------------------------------------------------

def ssim_dissim(x, y, c1=0.01 ** 2, c2=0.03 ** 2):
    x, y = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = F.avg_pool2d(x, 3, 1), F.avg_pool2d(y, 3, 1)
    mu_xy, mu_x2, mu_y2 = mu_x * mu_y, mu_x.pow(2), mu_y.pow(2)
    sig_x = F.avg_pool2d(x.pow(2), 3, 1) - mu_x2
    sig_y = F.avg_pool2d(y.pow(2), 3, 1) - mu_y2
    sig_xy = F.avg_pool2d(x * y, 3, 1) - mu_xy
    ssim = (2 * mu_xy + c1) * (2 * sig_xy + c2) / ((mu_x2 + mu_y2 + c1) * (sig_x + sig_y + c2))
    return torch.clamp((1 - ssim) / 2, 0, 1)


def photometric(est, target):
    """pe = 0.85·mean_c SSIM-dissimilarity + 0.15·mean_c L1, shape [B,1,H,W]."""
    return (0.85 * ssim_dissim(est, target).mean(1, True)
            + 0.15 * (est - target).abs().mean(1, True))


def smoothness(d, img):
    """Edge-aware smoothness of one (upsampled) scaled inverse depth map with the full-res image.
    md4all's normalization: d / clamp(mean_hw d, min=1e-6)."""
    d = d / d.mean(2, True).mean(3, True).clamp(min=1e-6)
    dx, dy = d[:, :, :, :-1] - d[:, :, :, 1:], d[:, :, :-1, :] - d[:, :, 1:, :]
    ix = (img[:, :, :, :-1] - img[:, :, :, 1:]).abs().mean(1, True)
    iy = (img[:, :, :-1, :] - img[:, :, 1:, :]).abs().mean(1, True)
    return (dx * torch.exp(-ix)).abs().mean() + (dy * torch.exp(-iy)).abs().mean()


# ---------------------------------------------------------------------------------------------
# Bench
# ---------------------------------------------------------------------------------------------

def make_batch(b, h, w, shift=4):
    """A smooth random texture; prev / next are crops shifted by ∓`shift` pixels."""
    wide = w + 2 * shift
    low = torch.rand(b, 3, max(h // 8, 2), max(wide // 8, 2))
    tex = F.interpolate(low, size=(h, wide), mode="bilinear", align_corners=False)
    tex = (0.8 * tex + 0.2 * torch.rand(b, 3, h, wide)).clamp(0, 1)
    key = tex[:, :, :, shift:shift + w].contiguous()
    prev = tex[:, :, :, :w].contiguous()
    nxt = tex[:, :, :, 2 * shift:].contiguous()
    k = torch.tensor([[0.58 * w, 0.0, 0.5 * w], [0.0, 1.92 * h, 0.5 * h], [0.0, 0.0, 1.0]])
    k = k.unsqueeze(0).repeat(b, 1, 1)
    gt_norm = 0.3 + 1.2 * torch.rand(b, 2)         # ‖t_{0→−1}‖, ‖t_{0→+1}‖ in metres
    return key, prev, nxt, k, gt_norm


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--height", type=int, default=192)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    p.add_argument("--layers", type=int, default=18, choices=[18, 50])
    p.add_argument("--width-mult", type=int, default=64, help="ResNet base width (64 = torchvision)")
    p.add_argument("--decoder-channels", default="16,32,64,128,256")
    p.add_argument("--pose-batched", action="store_true",
                   help="run both [key,ref] pairs as one batch of 2B through the pose net "
                        "(md4all calls it once per pair, the default here)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu", help="cpu or cuda[:N] (every tensor and module is made there)")
    a = p.parse_args()
    cuda = a.device.startswith("cuda")
    torch.set_default_device(a.device)
    h, w, b = a.height, a.width, a.batch
    assert h % 32 == 0 and w % 32 == 0, "H and W must be multiples of 32"
    ch_dec = [int(v) for v in a.decoder_channels.split(",")]
    assert len(ch_dec) == 5
    if a.threads is not None:
        torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)

    depth_enc = ResNetEncoder(a.layers, a.width_mult, 3)
    depth_dec = DepthDecoder(depth_enc.num_ch_enc, ch_dec)
    pose_enc = ResNetEncoder(a.layers, a.width_mult, 6)
    pose_dec = PoseDecoder(pose_enc.num_ch_enc[-1])
    depth_params = list(depth_enc.parameters()) + list(depth_dec.parameters())
    pose_params = list(pose_enc.parameters()) + list(pose_dec.parameters())
    for m in (depth_enc, depth_dec, pose_enc, pose_dec):
        m.train()                                   # BatchNorm uses batch statistics
    opt = torch.optim.Adam([{"params": depth_params}, {"params": pose_params}],
                           lr=2e-4, betas=(0.9, 0.999), weight_decay=0.0)

    key, prev, nxt, K, gt_norm = make_batch(b, h, w)
    refs = [prev, nxt]                              # frame −1, frame +1

    # Constant geometry: pixel grid p = (u, v, 1) and the rays K⁻¹p (md4all's analytic K⁻¹).
    vv, uu = torch.meshgrid(torch.arange(h, dtype=torch.float32),
                            torch.arange(w, dtype=torch.float32), indexing="ij")
    pix = torch.stack([uu.reshape(-1), vv.reshape(-1), torch.ones(h * w)], 0)   # [3,HW]
    fx, fy, cx, cy = K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]
    kinv = torch.zeros_like(K)
    kinv[:, 0, 0], kinv[:, 1, 1], kinv[:, 2, 2] = 1 / fx, 1 / fy, 1.0
    kinv[:, 0, 2], kinv[:, 1, 2] = -cx / fx, -cy / fy
    rays = kinv @ pix                                                           # [B,3,HW]

    def pose_net(pairs):
        """pairs: [N,6,H,W] normalized → (R [N,3,3], t [N,3]) from the first 6-vector."""
        v = pose_dec(pose_enc(pairs)[-1])[:, 0, 0]                              # [N,6]
        return euler2mat(v[:, :3]), v[:, 3:]

    def step():
        # depth net on the normalized key image
        sig = depth_dec(depth_enc(normalize(key)))
        d = [disp_to_depth_scaled(sig[s]) for s in SCALES]
        d_up = [F.interpolate(ds, size=(h, w), mode="nearest") for ds in d]    # md4all DEPTH_UPSAMPLE
        depth = [1.0 / ds for ds in d_up]

        # pose net, always [key, ref]; normalized per frame as in md4all's PoseNet
        nk = normalize(key)
        pairs = [torch.cat([nk, normalize(r)], 1) for r in refs]
        if a.pose_batched:
            # one call with both pairs as a batch of 2B (BatchNorm then sees 2B samples)
            R, t = pose_net(torch.cat(pairs, 0))
            poses = [(R[:b], t[:b]), (R[b:], t[b:])]
        else:
            # md4all (models/pose_net.py) calls the pose net once per frame pair
            poses = [pose_net(pr) for pr in pairs]

        # photometric loss: the identity terms do not depend on the scale (full-res images), so
        # they are computed once here (md4all recomputes them per scale: same values)
        ident = [photometric(r, key) for r in refs]
        photo = 0.0
        for s in SCALES:
            terms = []
            for c, (R, t) in enumerate(poses):
                warped = warp(refs[c], depth[s], K, R, t, rays)
                terms += [photometric(warped, key), ident[c]]                  # [warp(c), id(c)]
            photo = photo + torch.cat(terms, 1).min(1, True)[0].mean()
        photo = photo / len(SCALES)

        smooth = 1e-3 * sum(smoothness(d_up[s], key) / 2 ** s for s in SCALES) / len(SCALES)
        vel = 0.02 * sum((t.norm(dim=-1) - gt_norm[:, c]).abs().mean()
                         for c, (_, t) in enumerate(poses)) / len(poses)
        loss = photo + smooth + vel

        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss.item(), photo.item(), smooth.item(), vel.item()

    print(f"depth bench: {a.layers} layers, width {a.width_mult}, {h}x{w}, batch {b}, "
          f"threads {torch.get_num_threads()}, pose {'batched' if a.pose_batched else 'per pair'}",
          file=sys.stderr)
    losses, times = [], []
    for i in range(a.warmup + a.steps):
        if cuda:
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        lo = step()  # .item() waits for the step's kernels
        dt = time.perf_counter() - t0
        losses.append(lo[0])
        timed = i >= a.warmup
        if timed:
            times.append(dt)
        print(f"step {i:3d}{'' if timed else ' (warm-up)'}: {dt:.3f} s  loss {lo[0]:.6f} "
              f"(photo {lo[1]:.6f} smooth {lo[2]:.3e} vel {lo[3]:.6f})", file=sys.stderr)

    med = statistics.median(times) if times else float("nan")
    print(json.dumps({
        "framework": "pytorch", "torch": torch.__version__, "threads": torch.get_num_threads(),
        "height": h, "width": w, "batch": b, "layers": a.layers, "width_mult": a.width_mult,
        "decoder_channels": ch_dec, "pose_batched": a.pose_batched,
        "step_s_median": med, "step_s_all": times, "samples_per_s": b / med,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "params_depth": sum(x.numel() for x in depth_params),
        "params_pose": sum(x.numel() for x in pose_params),
        "loss_first": losses[0], "loss_last": losses[-1], "device": a.device,
        **({"peak_gpu_mib": torch.cuda.max_memory_allocated() / 2**20,
            "gpu": torch.cuda.get_device_name()} if cuda else {}),
    }))


if __name__ == "__main__":
    main()
