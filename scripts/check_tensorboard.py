#!/usr/bin/env python3
"""Reads a run folder's event files with TensorBoard's own loader and prints what it finds.

An oracle check of our event writer (crates/runtime/src/tensorboard.rs), not a runtime
dependency:  python3 -m pip install tensorboard
             cargo run -p md4all-runtime --example write_events -- /tmp/tb-check
             python3 scripts/check_tensorboard.py /tmp/tb-check
"""
import sys
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

acc = EventAccumulator(sys.argv[1], size_guidance={"images": 0, "scalars": 0})
acc.Reload()
tags = acc.Tags()
print("tags:", {k: v for k, v in tags.items() if v})
for tag in tags["scalars"]:
    print(tag, [(e.step, round(e.value, 6)) for e in acc.Scalars(tag)])
for tag in tags["images"]:
    for e in acc.Images(tag):
        print(tag, e.step, e.width, e.height, len(e.encoded_image_string), e.encoded_image_string[:4])
