#!/usr/bin/env python3
"""Scales the nuScenes fixture (`md4all-data export nuscenes`) towards v1.0-trainval, to time
`md4all-data manifest nuscenes` where it matters: CAM_FRONT at 1600x900 with nuScenes'
intrinsics, LIDAR_TOP key frames of POINTS points (nuScenes averages about 34,700), and FILLER
extra sample_data + ego_pose rows of other channels (trainval has 2,631,083 of each).

    python3 benches/nuscenes_scale.py FIXTURE OUT --points 34688 --filler 263000
"""
import argparse, json, os, random, shutil, struct, math

ap = argparse.ArgumentParser()
ap.add_argument("fixture")
ap.add_argument("out")
ap.add_argument("--version", default="v1.0-trainval")
ap.add_argument("--points", type=int, default=34688)
ap.add_argument("--filler", type=int, default=263000)
a = ap.parse_args()
shutil.copytree(a.fixture, a.out)
t = os.path.join(a.out, a.version)
load = lambda n: json.load(open(os.path.join(t, n + ".json")))
save = lambda n, v: json.dump(v, open(os.path.join(t, n + ".json"), "w"), indent=0)
sd, ego, cal, sen = load("sample_data"), load("ego_pose"), load("calibrated_sensor"), load("sensor")
channel = {s["token"]: s["channel"] for s in sen}
cal_channel = {c["token"]: channel[c["sensor_token"]] for c in cal}
for c in cal:
    if cal_channel[c["token"]] == "CAM_FRONT":
        c["camera_intrinsic"] = [[1266.417, 0.0, 816.267], [0.0, 1266.417, 491.507], [0.0, 0.0, 1.0]]
rng = random.Random(0)
def cloud(n):
    out = bytearray()
    for i in range(n):
        ring = i % 32
        el = math.radians(-30.67 + 41.34 * ring / 31)
        az = rng.uniform(-math.pi, math.pi)
        r = rng.uniform(2.0, 60.0)
        x, y, z = r * math.cos(el) * math.sin(az), r * math.cos(el) * math.cos(az), r * math.sin(el)
        out += struct.pack("<5f", x, y, z, 10.0, ring)
    return bytes(out)
cl = cloud(a.points)
for s in sd:
    ch = cal_channel[s["calibrated_sensor_token"]]
    if ch == "CAM_FRONT":
        s["width"], s["height"] = 1600, 900
    elif ch == "LIDAR_TOP" and s["is_key_frame"]:
        open(os.path.join(a.out, s["filename"]), "wb").write(cl)
tok = lambda: "%032x" % rng.getrandbits(128)
sen.append({"token": tok(), "channel": "CAM_BACK", "modality": "camera"})
cal.append({"token": tok(), "sensor_token": sen[-1]["token"], "translation": [0, 0, 1.5],
            "rotation": [1, 0, 0, 0], "camera_intrinsic": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]})
for i in range(a.filler):
    e = {"token": tok(), "timestamp": 1532402927612460 + i, "rotation": [1, 0, 0, 0], "translation": [i, 0, 0]}
    ego.append(e)
    sd.append({"token": tok(), "sample_token": sd[0]["sample_token"], "ego_pose_token": e["token"],
               "calibrated_sensor_token": cal[-1]["token"], "timestamp": e["timestamp"], "fileformat": "jpg",
               "is_key_frame": False, "height": 900, "width": 1600,
               "filename": "sweeps/CAM_BACK/x__CAM_BACK__%d.jpg" % i, "prev": "", "next": ""})
for n, v in [("sample_data", sd), ("ego_pose", ego), ("calibrated_sensor", cal), ("sensor", sen)]:
    save(n, v)
print(json.dumps({"sample_data": len(sd), "ego_pose": len(ego), "bytes_sample_data":
                  os.path.getsize(os.path.join(t, "sample_data.json"))}))
