#!/usr/bin/env python3
"""Convert a torchvision ResNet state dict to the safetensors file `md4all-depth train
--encoder-weights FILE` loads (docs/design/depth.md §1.1): torchvision names unchanged, `fc.*` and
`num_batches_tracked` dropped, float32.

    # from a downloaded torchvision checkpoint (e.g. resnet18-f37072fd.pth):
    python3 scripts/convert_torchvision_resnet.py resnet18-f37072fd.pth resnet18.safetensors
    # or from torchvision's own cache/weights enum, where that machine can download:
    python3 scripts/convert_torchvision_resnet.py --arch resnet18 resnet18.safetensors

Needs torch and safetensors (`pip install torch safetensors`); the toolkit itself never loads
weights from a hub.
"""
import argparse

import torch
from safetensors.torch import save_file


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("src", nargs="?", help="a torchvision .pth state dict")
    ap.add_argument("out", help="the .safetensors file to write")
    ap.add_argument("--arch", help="resnet18|resnet34|resnet50|…: take torchvision's DEFAULT weights instead of SRC")
    a = ap.parse_args()
    if a.arch:
        import torchvision
        state = torchvision.models.get_model(a.arch, weights="DEFAULT").state_dict()
    elif a.src:
        state = torch.load(a.src, map_location="cpu", weights_only=True)
        state = state.get("state_dict", state)
    else:
        ap.error("give SRC or --arch")
    kept = {k: v.float().contiguous() for k, v in state.items()
            if not k.startswith("fc.") and not k.endswith("num_batches_tracked")}
    if "conv1.weight" not in kept:
        raise SystemExit(f"{a.src or a.arch}: no conv1.weight — not a torchvision ResNet state dict")
    save_file(kept, a.out, metadata={"source": a.src or f"torchvision {a.arch} DEFAULT"})
    print(f"wrote {a.out}: {len(kept)} tensors")


if __name__ == "__main__":
    main()
