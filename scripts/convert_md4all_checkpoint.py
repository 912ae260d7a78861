#!/usr/bin/env python3
"""Convert md4all's released depth checkpoints (PyTorch Lightning `.ckpt`) to md4all-rs
checkpoints, and back (docs/md4all-checkpoints.md).

    # md4all -> here: eval, predict, export, or use as md4all-DD's teacher
    python3 scripts/convert_md4all_checkpoint.py md4allDDa_nuscenes.ckpt md4allDDa_nuscenes.safetensors
    # here -> md4all: a .ckpt that md4all's `Md4All.load_from_checkpoint` loads with strict keys
    python3 scripts/convert_md4all_checkpoint.py runs/depth-dd/checkpoints/step-00010000.safetensors dd.ckpt

The direction follows the input's suffix. This script only moves tensors between PyTorch's
pickle format and safetensors; `md4all-depth convert` (from `target/release`, or PATH, or
`--bin`) checks every key and shape and builds the config:

- `.ckpt` -> `.safetensors`: the checkpoint's `state_dict` is written under md4all's own names,
  with its `hyper_parameters` config as JSON, to `OUT.md4all.safetensors`, and
  `md4all-depth convert from-md4all` turns that into OUT (and, for an md4all-DD checkpoint,
  its teacher into OUT's `.teacher.safetensors` sibling).
- `.safetensors` -> `.ckpt`: `md4all-depth convert to-md4all` writes md4all's complete
  `state_dict` (every key md4all's strict loader asks for) to `OUT.md4all.safetensors`, and
  this script saves it as a Lightning checkpoint.

Needs torch and safetensors (`pip install torch safetensors`). md4all's own classes (fvcore's
CfgNode, Lightning's AttributeDict) are not needed: unknown classes in the pickle are read as
plain dicts. Nothing is downloaded.
"""
import argparse
import json
import os
import pickle
import shutil
import subprocess
import sys
from collections import OrderedDict

import torch
from safetensors.torch import load_file, save_file

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RAW_FORMAT = "md4all-lightning"


class _Opaque(dict):
    """Stands in for a class the pickle names but this Python lacks (fvcore's CfgNode, a dict)."""

    def __init__(self, *args, **kwargs):
        super().__init__()

    def __setstate__(self, state):
        if isinstance(state, dict):
            self.update(state)


class _TolerantUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        try:
            return super().find_class(module, name)
        except (ImportError, AttributeError):
            return type(name, (_Opaque,), {})


class _TolerantPickle:
    Unpickler = _TolerantUnpickler
    load = pickle.load


def plain(value):
    """A JSON-able copy: dict subclasses as dicts, tuples as lists, anything else as a string."""
    if isinstance(value, dict):
        # yacs/fvcore keep their flags (__immutable__, …) among the items: not config.
        return {str(k): plain(v) for k, v in value.items()
                if not (str(k).startswith("__") and str(k).endswith("__"))}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)


def read_ckpt(path):
    """The Lightning checkpoint's state_dict and its md4all config (a dict, or None)."""
    ck = torch.load(path, map_location="cpu", weights_only=False, pickle_module=_TolerantPickle)
    if not isinstance(ck, dict) or "state_dict" not in ck:
        raise SystemExit(f"{path}: not a PyTorch Lightning checkpoint (no 'state_dict')")
    hp = ck.get("hyper_parameters") or {}
    cfg = hp.get("cfg") if isinstance(hp, dict) else None
    meta = {
        "format": RAW_FORMAT,
        "source": os.path.basename(path),
        "global_step": str(ck.get("global_step", 0)),
        "epoch": str(ck.get("epoch", 0)),
    }
    if cfg is not None:
        meta["md4all_cfg"] = json.dumps(plain(cfg), sort_keys=True)
    tensors = {}
    for k, v in ck["state_dict"].items():
        if not torch.is_tensor(v):
            raise SystemExit(f"{path}: state_dict entry '{k}' is not a tensor")
        tensors[k] = v.detach().cpu().contiguous()
    return tensors, meta


def write_ckpt(raw, out):
    """A Lightning checkpoint from the raw md4all-layout safetensors `raw`."""
    from safetensors import safe_open

    with safe_open(raw, framework="pt") as f:
        meta = f.metadata() or {}
    if meta.get("format") != RAW_FORMAT:
        raise SystemExit(f"{raw}: not an md4all-layout file written by `md4all-depth convert to-md4all`")
    tensors = load_file(raw)
    order = json.loads(meta["key_order"]) if "key_order" in meta else sorted(tensors)
    state = OrderedDict((k, tensors[k]) for k in order)
    cfg = json.loads(meta.get("md4all_cfg", "{}"))
    ck = {
        "epoch": int(meta.get("epoch", 0)),
        "global_step": int(meta.get("global_step", 0)),
        "pytorch-lightning_version": meta.get("lightning_version", "2.0.0"),
        "state_dict": state,
        "loops": {},
        "callbacks": {},
        "optimizer_states": [],
        "lr_schedulers": [],
        # md4all's scripts pass `cfg=` and `is_train=` to load_from_checkpoint, which override
        # these; kept so the file says what it holds.
        "hparams_name": "kwargs",
        "hyper_parameters": {"cfg": cfg, "is_train": False},
    }
    tmp = out + ".tmp"
    torch.save(ck, tmp)
    os.replace(tmp, out)
    return len(state)


def binary(explicit):
    if explicit:
        return explicit
    local = os.path.join(ROOT, "target", "release", "md4all-depth")
    if os.path.exists(local):
        return local
    found = shutil.which("md4all-depth")
    if found:
        return found
    raise SystemExit("md4all-depth not found: build it (`make release`), put it on PATH, or pass --bin")


def run(cmd):
    print("+", " ".join(cmd), flush=True)
    r = subprocess.run(cmd)
    if r.returncode != 0:
        raise SystemExit(r.returncode)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("src", help="an md4all .ckpt, or an md4all-rs .safetensors checkpoint")
    ap.add_argument("out", help="the .safetensors (from a .ckpt) or .ckpt (from a .safetensors) to write")
    ap.add_argument("--bin", help="the md4all-depth binary (default: target/release, then PATH)")
    ap.add_argument("--teacher", help="to-md4all: the DD teacher checkpoint (default: the one in its config)")
    ap.add_argument("--raw-only", action="store_true",
                    help="from a .ckpt: write only OUT in md4all's layout (no md4all-depth needed)")
    ap.add_argument("convert_args", nargs="*", help="after --: more arguments for md4all-depth convert")
    a = ap.parse_args()
    if os.path.exists(a.out):
        raise SystemExit(f"{a.out} exists; refusing to overwrite it")
    if a.src.endswith(".ckpt"):
        tensors, meta = read_ckpt(a.src)
        raw = a.out if a.raw_only else a.out + ".md4all.safetensors"
        save_file(tensors, raw, metadata=meta)
        print(f"wrote {raw}: {len(tensors)} tensors in md4all's layout")
        if not a.raw_only:
            run([binary(a.bin), "convert", "from-md4all", raw, "--out", a.out] + a.convert_args)
            os.remove(raw)
    elif a.src.endswith(".safetensors"):
        if not a.out.endswith(".ckpt"):
            raise SystemExit(f"{a.out}: the md4all checkpoint to write must end in .ckpt")
        raw = a.out + ".md4all.safetensors"
        cmd = [binary(a.bin), "convert", "to-md4all", a.src, "--out", raw]
        if a.teacher:
            cmd += ["--teacher", a.teacher]
        run(cmd + a.convert_args)
        n = write_ckpt(raw, a.out)
        os.remove(raw)
        print(f"wrote {a.out}: {n} tensors, a Lightning checkpoint md4all's code loads")
    else:
        raise SystemExit(f"{a.src}: give an md4all .ckpt or an md4all-rs .safetensors checkpoint")


if __name__ == "__main__":
    sys.exit(main())
