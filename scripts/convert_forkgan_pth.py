#!/usr/bin/env python3
"""Convert ForkGAN checkpoints between the PyTorch port md4all used (seawee1/ForkGAN-pytorch,
`--norm none --netD msN`) and our `forkgan` checkpoint (docs/design/forkgan.md §1.4, §9).

    # port .pth files -> our checkpoint (kind "forkgan", step 0, the preset's resolved config)
    python3 scripts/convert_forkgan_pth.py --port-dir DIR --domain night --out ck.safetensors \\
        [--preset md4all] [--size 320x544] [--epoch latest]
    # our checkpoint -> port .pth files (`{epoch}_net_{G_A,…}.pth` + `{epoch}_scaler.pth`)
    python3 scripts/convert_forkgan_pth.py --to-port --checkpoint ck.safetensors --port-dir OUT \\
        [--epoch latest] [--ddp]

The port's `BaseModel.save_networks(epoch)` writes one state dict per network,
`{epoch}_net_{name}.pth` for name in G_A, G_B, D_A, D_B, D_rec_A, D_rec_B, D_rec_fake_A,
D_rec_fake_B, DC (the discriminators and DC only in training), plus `{epoch}_optimizer_*.pth`
and `{epoch}_scaler.pth` (the AMP GradScaler). `--epoch` is that prefix: `latest`, a number, or
md4all's model name (`forkgan_nuscenes_day_night_net_G_A.pth`); by default the one prefix in
DIR that has a `*_net_G_A.pth`. Both generators are required; each discriminator and DC is
converted when its file is there (md4all released generators only: such a checkpoint serves
`forkgan translate`, while `forkgan train --init-from` needs every network). Optimizer and
scaler states are not converted (ours start fresh); a leading `module.` (DDP) is stripped.

Names: the port key `K` of network `N` is ours `netN.K` (generators: `netG_A.model_enc.1.weight`,
`model_rec` = the translation decoder, `model_dec` = the reconstruction decoder; demodulated
weights stay 5-D [1, Cout, Cin, k, k]; DC: `netDC.model.0.weight`; the discriminators: the
port's MultiscaleDiscriminator stores each scale's Sequential directly as `layer{i}`, so
`netD_A.layer0.0.weight`). A missing or unexpected key, a wrong shape or a non-float tensor
is refused with the file and key named.

The config: our checkpoints carry the resolved ForkGanConfig as TOML, exactly as Rust's
`toml::to_string` writes it: `preset` and `seed`, then the tables `[net]`, `[loss]`, `[train]`,
`[image]` and `[log]` (older checkpoints list every field at the top level; both forms are read,
docs/design/forkgan.md §5.2). This script takes it from `forkgan config --preset P [--size S]
[--config F]`, which prints the resolved config as `train` would resolve it. Build the binary
first (`cargo build --release -p md4all-forkgan`; the newer of target/{release,debug}/forkgan is
used, `--forkgan-bin` picks another), or pass `--config-toml FILE` (a run's config.toml, whose
`[model]` table is used, or a ForkGanConfig TOML) instead.

Needs torch and safetensors (`pip install torch safetensors`), for this script only; the
toolkit itself never reads .pth files.
"""
import argparse
import glob
import io
import os
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib
from collections import OrderedDict

import torch
from safetensors import safe_open
from safetensors.torch import save_file

FORMAT = "md4all-checkpoint-1"  # crates/runtime/src/checkpoint.rs FORMAT
KIND = "forkgan"  # crates/forkgan/src/model.rs KIND
GENERATORS = ["G_A", "G_B"]
DISCRIMINATORS = ["D_A", "D_B", "D_rec_A", "D_rec_B", "D_rec_fake_A", "D_rec_fake_B"]
NETS = GENERATORS + DISCRIMINATORS + ["DC"]  # the port's model_names, in its order
# Config values the port's architecture has (anything else has no port counterpart).
PORT_ARCH = {
    "norm": "none",
    "upsample": "bilinear",
    "res_padding": "reflect",
    "res_dilation": 2,
    "disc_arch": "patch_gan",
    "disc_norm": "none",
    "n_d": 1,
    "classifier": "port",
}
UMASK = os.umask(0)
os.umask(UMASK)
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# The tables of a ForkGanConfig (crates/forkgan/src/config.rs); a field's name is the same in
# every table and in the flat form.
CONFIG_PARTS = ("net", "loss", "train", "image", "log")


class ConvertError(Exception):
    pass


def flat_config(table):
    """A ForkGanConfig table with its parts' fields at the top level, as in the flat form (which
    is returned as it is)."""
    flat = {k: v for k, v in table.items() if not (k in CONFIG_PARTS and isinstance(v, dict))}
    for part in CONFIG_PARTS:
        if isinstance(table.get(part), dict):
            flat.update(table[part])
    return flat


def port_layout(cfg):
    """{net: [(port key, shape)]} in the port's state_dict order, for a flat ForkGanConfig table
    (`flat_config`)."""
    bad = {k: cfg.get(k) for k, v in PORT_ARCH.items() if cfg.get(k) != v}
    if bad:
        raise ConvertError(
            f"config (preset {cfg.get('preset')!r}) is not the port's architecture: "
            + ", ".join(f"{k} = {v!r} (port: {PORT_ARCH[k]!r})" for k, v in bad.items()))
    g, d, n = cfg["ngf"], cfg["ndf"], cfg["n_blocks"]
    if n < 2:
        raise ConvertError(f"n_blocks = {n}: the port's fork generator needs at least 2")
    enc_blocks, k = (n + 1) // 2, n // 2

    def demod(c_out, c_in, size):
        return [1, c_out, c_in, size, size]

    def block(prefix):
        return [(f"{prefix}.conv_block.{j}.weight", demod(4 * g, 4 * g, 3)) for j in (1, 5)]

    gen = [("model_enc.1.weight", demod(g, 3, 7)),
           ("model_enc.4.weight", demod(2 * g, g, 3)),
           ("model_enc.7.weight", demod(4 * g, 2 * g, 3))]
    for i in range(enc_blocks):
        gen += block(f"model_enc.{10 + i}")
    # model_dec (reconstruction): blocks 0…k-1, [Upsample, Pad, conv, norm, ReLU] × 2, Pad, conv
    # with bias (a plain nn.Conv2d), Tanh.
    for i in range(k):
        gen += block(f"model_dec.{i}")
    gen += [(f"model_dec.{k + 2}.weight", demod(2 * g, 4 * g, 3)),
            (f"model_dec.{k + 7}.weight", demod(g, 2 * g, 3)),
            (f"model_dec.{k + 11}.weight", [3, g, 7, 7]),
            (f"model_dec.{k + 11}.bias", [3])]
    # model_rec (translation): noise 0, block 1, noise 2, blocks 3…, then the same tail with a
    # demodulated final conv without bias.
    for idx in [1] + [2 + i for i in range(1, k)]:
        gen += block(f"model_rec.{idx}")
    base = 2 + k
    gen += [(f"model_rec.{base + 2}.weight", demod(2 * g, 4 * g, 3)),
            (f"model_rec.{base + 7}.weight", demod(g, 2 * g, 3)),
            (f"model_rec.{base + 11}.weight", demod(3, g, 7))]

    # NLayerDiscriminator(n_layers 3, norm none) per scale: convs at 0, 2, 5, 8, 11; bias on the
    # first and the last only.
    disc = []
    for i in range(cfg["disc_scales"]):
        disc += [(f"layer{i}.0.weight", [d, 3, 4, 4]), (f"layer{i}.0.bias", [d]),
                 (f"layer{i}.2.weight", [2 * d, d, 4, 4]),
                 (f"layer{i}.5.weight", [4 * d, 2 * d, 4, 4]),
                 (f"layer{i}.8.weight", [8 * d, 4 * d, 4, 4]),
                 (f"layer{i}.11.weight", [1, 8 * d, 4, 4]), (f"layer{i}.11.bias", [1])]
    dc = []
    for idx, (c_out, c_in, size) in zip((0, 3, 6, 9), ((4 * g, 4 * g, 3), (2 * g, 4 * g, 3),
                                                       (2 * g, 2 * g, 3), (1, 2 * g, 1))):
        dc += [(f"model.{idx}.weight", [c_out, c_in, size, size]), (f"model.{idx}.bias", [c_out])]
    layout = {name: gen for name in GENERATORS}
    layout.update({name: disc for name in DISCRIMINATORS})
    layout["DC"] = dc
    return layout


def our_name(net, key):
    """Our variable name (crates/forkgan/src/model.rs, discriminator.rs) of port key `key`."""
    return f"net{net}.{key}"


# ------------------------------------------------------------------------------------------
# The resolved config
# ------------------------------------------------------------------------------------------

def model_section(text, source):
    """The `[model]` table of a run's config.toml as a ForkGanConfig TOML: its lines, with
    `[model]` dropped and `[model.X]` headers written `[X]` (`toml::to_string(&ForkGanConfig)`'s
    text), or `text` itself if it has no `[model]` table."""
    table = tomllib.loads(text)
    if "model" not in table:
        return text, None
    lines, inside = [], False
    for line in text.splitlines(keepends=True):
        header = re.fullmatch(r"\[([^\[\]]+)\]\s*", line)
        if header:
            name = header.group(1).strip()
            inside = name == "model" or name.startswith("model.")
            if inside and name != "model":
                lines.append(f"[{name[len('model.'):]}]\n")
            continue
        if inside:
            lines.append(line)
    while lines and not lines[-1].strip():
        lines.pop()
    model = "".join(lines)
    if tomllib.loads(model) != table["model"]:
        raise ConvertError(f"{source}: could not cut the [model] table out of the file")
    return model, table.get("data", {}).get("domain")


def canonical_domain(name):
    """md4all_dataset::Condition's FromStr, then its name."""
    s = name.strip().lower().replace("_", "-")
    aliases = {"day": "day-clear", "clear": "day-clear", "night-clear": "night", "rain": "day-rain"}
    s = aliases.get(s, s)
    if s not in ("day-clear", "night", "day-rain", "night-rain", "fog", "snow"):
        raise ConvertError(f"unknown condition '{name}': use day-clear, night, day-rain, "
                           f"night-rain, fog or snow (rain = day-rain)")
    return s


def find_forkgan_bin(given):
    if given:
        return given
    # The newer build of this checkout (a stale binary would write an outdated config).
    built = [os.path.join(REPO, "target", p, "forkgan") for p in ("release", "debug")]
    built = [b for b in built if os.access(b, os.X_OK)]
    if built:
        return max(built, key=os.path.getmtime)
    found = shutil.which("forkgan")
    if found:
        return found
    raise ConvertError("no forkgan binary: build it (cargo build --release -p md4all-forkgan), "
                       "pass --forkgan-bin, or pass --config-toml")


def resolved_config(a):
    """(config TOML text, canonical domain name)."""
    if a.config_toml:
        with open(a.config_toml) as f:
            text, run_domain = model_section(f.read(), a.config_toml)
        domain = canonical_domain(a.domain)
        if run_domain and run_domain != domain:
            raise ConvertError(f"{a.config_toml} is a {run_domain} run, but --domain is {domain}")
        return text, domain
    exe = find_forkgan_bin(a.forkgan_bin)
    cmd = [exe, "config", "--preset", a.preset]
    if a.size:
        cmd += ["--size", a.size]
    if a.config:
        cmd += ["--config", os.path.abspath(a.config)]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise ConvertError(f"`{' '.join(cmd)}` gave no config:\n{p.stderr.strip()}")
    text, domain = p.stdout, canonical_domain(a.domain)
    return text, domain


# ------------------------------------------------------------------------------------------
# port -> ours
# ------------------------------------------------------------------------------------------

def detect_epoch(port_dir):
    hits = sorted(glob.glob(os.path.join(glob.escape(port_dir), "*_net_G_A.pth")))
    prefixes = [os.path.basename(h)[: -len("_net_G_A.pth")] for h in hits]
    if len(prefixes) != 1:
        raise ConvertError(f"{port_dir}: expected one *_net_G_A.pth, found "
                           f"{[os.path.basename(h) for h in hits] or 'none'}: pass --epoch")
    return prefixes[0]


def load_state_dict(path):
    sd = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(sd, dict):
        raise ConvertError(f"{path}: not a state dict (a {type(sd).__name__})")
    if sd and all(k.startswith("module.") for k in sd):
        sd = OrderedDict((k[len("module."):], v) for k, v in sd.items())
    for k, v in sd.items():
        if not isinstance(v, torch.Tensor):
            raise ConvertError(f"{path}: key '{k}' is not a tensor ({type(v).__name__})")
    return sd


def check_net(path, sd, expected, preset):
    """Refuses a missing or unexpected key, a shape mismatch or a non-float tensor."""
    want = dict(expected)
    for key in sd:
        if key not in want:
            raise ConvertError(f"{path}: unexpected key '{key}' (not in the port's layout for "
                               f"the {preset} config: another n_blocks/disc_scales?)")
    for key, shape in expected:
        if key not in sd:
            raise ConvertError(f"{path}: missing key '{key}' (shape {shape} in the {preset} "
                               f"config)")
        t = sd[key]
        if list(t.shape) != shape:
            raise ConvertError(f"{path}: key '{key}' has shape {list(t.shape)}, but the {preset} "
                               f"config expects {shape} (another ngf/ndf?)")
        if not t.is_floating_point():
            raise ConvertError(f"{path}: key '{key}' has dtype {t.dtype}, not a float")


def port_to_ours(a):
    text, domain = resolved_config(a)
    cfg = flat_config(tomllib.loads(text))
    layout = port_layout(cfg)
    epoch = a.epoch or detect_epoch(a.port_dir)
    tensors, used = {}, []
    for net in NETS:
        fname = f"{epoch}_net_{net}.pth"
        path = os.path.join(a.port_dir, fname)
        if not os.path.isfile(path):
            if net in GENERATORS:
                raise ConvertError(f"{path}: missing (both generators are required)")
            continue
        sd = load_state_dict(path)
        check_net(path, sd, layout[net], cfg["preset"])
        for key, _ in layout[net]:
            t = sd[key]
            if t.dtype != torch.float32:
                print(f"note: {fname} '{key}' is {t.dtype}, stored as float32", file=sys.stderr)
            tensors[our_name(net, key)] = t.detach().to(torch.float32).contiguous().clone()
        used.append(net)
    skipped = [n for n in NETS if n not in used]
    metadata = {
        "format": FORMAT,
        "model_kind": KIND,
        "step": "0",
        "config": text,
        "domain": domain,
        "converted_from": "ForkGAN-pytorch " + ", ".join(f"{epoch}_net_{n}.pth" for n in used),
    }
    out_dir = os.path.dirname(os.path.abspath(a.out))
    os.makedirs(out_dir, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".convert-", dir=out_dir)
    os.close(fd)
    try:
        save_file(dict(sorted(tensors.items())), tmp, metadata=metadata)
        os.chmod(tmp, 0o666 & ~UMASK)
        os.replace(tmp, a.out)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    print(f"wrote {a.out}: {len(tensors)} tensors from {', '.join(used)} "
          f"(preset {cfg['preset']}, domain {domain})")
    if skipped:
        print(f"note: no {', '.join(skipped)} in {a.port_dir}: the checkpoint serves "
              f"`forkgan translate`; `forkgan train --init-from` needs every network",
              file=sys.stderr)


# ------------------------------------------------------------------------------------------
# ours -> port
# ------------------------------------------------------------------------------------------

# torch.cuda.amp.GradScaler()'s state (md4all's translate_simple.py asserts the file exists;
# an empty state dict would be refused by GradScaler.load_state_dict).
SCALER_STATE = {"scale": 65536.0, "growth_factor": 2.0, "backoff_factor": 0.5,
                "growth_interval": 2000, "_growth_tracker": 0}


def save_atomic(obj, path):
    buf = io.BytesIO()  # (torch.save names the zip archive after a file name: not a temporary one)
    torch.save(obj, buf)
    fd, tmp = tempfile.mkstemp(prefix=".convert-", dir=os.path.dirname(os.path.abspath(path)))
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(buf.getvalue())
        os.chmod(tmp, 0o666 & ~UMASK)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def ours_to_port(a):
    with safe_open(a.checkpoint, framework="pt") as f:
        meta = f.metadata() or {}
        if meta.get("format") != FORMAT:
            raise ConvertError(f"{a.checkpoint}: not an md4all checkpoint (no '{FORMAT}' tag)")
        if meta.get("model_kind") != KIND:
            raise ConvertError(f"{a.checkpoint}: a '{meta.get('model_kind')}' checkpoint, "
                               f"not '{KIND}'")
        cfg = flat_config(tomllib.loads(meta.get("config", "")))
        if cfg.get("translation_residual"):
            raise ConvertError(f"{a.checkpoint}: trained with translation_residual (our skip "
                               f"from the input, not in the port): it has no port counterpart")
        layout = port_layout(cfg)
        # Our checkpoints written before the discriminator scales took the port's names hold
        # them as `layer{i}.model.*`.
        stored = {re.sub(r"^(netD_\w+\.layer\d+)\.model\.", r"\1.", n): n for n in f.keys()}
        names = set(stored)
        wanted = {}
        for net in NETS:
            ours = {our_name(net, k): (k, s) for k, s in layout[net]}
            present = [n for n in ours if n in names]
            if not present:
                if net in GENERATORS:
                    raise ConvertError(f"{a.checkpoint}: no net{net} tensors")
                continue
            missing = [n for n in ours if n not in names]
            if missing:
                raise ConvertError(f"{a.checkpoint}: net{net} is incomplete: missing '{missing[0]}'")
            wanted[net] = ours
        known = {n for ours in wanted.values() for n in ours}
        for n in sorted(names - known):
            # Optimizer moments, the AMP scaler and history pools have no port counterpart.
            if not n.startswith(("optimizer.", "pool.", "scaler.")):
                raise ConvertError(f"{a.checkpoint}: unexpected tensor '{n}' (not in the port's "
                                   f"layout for this config)")
        os.makedirs(a.port_dir, exist_ok=True)
        epoch = a.epoch or "latest"
        prefix = "module." if a.ddp else ""
        for net, ours in wanted.items():
            sd = OrderedDict()
            for n, (key, shape) in ours.items():
                t = f.get_tensor(stored[n])
                if list(t.shape) != shape:
                    raise ConvertError(f"{a.checkpoint}: tensor '{n}' has shape "
                                       f"{list(t.shape)}, but the config expects {shape}")
                sd[prefix + key] = t.contiguous().clone()
            save_atomic(sd, os.path.join(a.port_dir, f"{epoch}_net_{net}.pth"))
    if not a.no_scaler:
        save_atomic(dict(SCALER_STATE), os.path.join(a.port_dir, f"{epoch}_scaler.pth"))
    print(f"wrote {', '.join(f'{epoch}_net_{n}.pth' for n in wanted)}"
          f"{'' if a.no_scaler else f', {epoch}_scaler.pth'} to {a.port_dir}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--to-port", action="store_true", help="ours -> port (default: port -> ours)")
    ap.add_argument("--port-dir", required=True, help="the folder of the port's .pth files")
    ap.add_argument("--epoch", help="the files' prefix ({epoch}_net_G_A.pth); default: the one "
                                    "found (port -> ours) / latest (ours -> port)")
    ap.add_argument("--out", help="port -> ours: the checkpoint to write")
    ap.add_argument("--domain", default="night", help="port -> ours: the adverse domain")
    ap.add_argument("--preset", default="md4all", help="port -> ours: our config preset")
    ap.add_argument("--size", help="port -> ours: the training size HxW (e.g. 320x544 RobotCar)")
    ap.add_argument("--config", help="port -> ours: a TOML of ForkGanConfig overrides")
    ap.add_argument("--config-toml", help="port -> ours: the resolved config (a run's "
                                          "config.toml or a ForkGanConfig TOML) instead of the binary")
    ap.add_argument("--forkgan-bin", help="the forkgan binary (default target/release/forkgan)")
    ap.add_argument("--checkpoint", help="ours -> port: our checkpoint to read")
    ap.add_argument("--ddp", action="store_true", help="ours -> port: prefix keys with module.")
    ap.add_argument("--no-scaler", action="store_true", help="ours -> port: no {epoch}_scaler.pth")
    a = ap.parse_args(argv)
    try:
        if a.to_port:
            if not a.checkpoint:
                ap.error("--to-port needs --checkpoint")
            ours_to_port(a)
        else:
            if not a.out:
                ap.error("port -> ours needs --out")
            port_to_ours(a)
    except ConvertError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
