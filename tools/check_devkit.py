"""Cross-checks a nuScenes-format folder and a `maxv1 prepare` index against nuscenes-devkit.

1. `NuScenes(version, dataroot)` must load the folder without error (this is how we check that
   `maxv1 synth` writes a dataset the official devkit accepts).
2. For every sample of the index, the ground-truth waypoints are recomputed with the devkit's
   records and pyquaternion (ego pose of the LIDAR_TOP keyframe of the k-th next sample, in the
   current ego frame) and compared with the index (max abs difference printed; must be < 1e-6 m).
3. The CAM_FRONT / LIDAR_TOP file names and the categories are compared too.

Usage:
  pip install nuscenes-devkit
  maxv1 synth --out /tmp/w && maxv1 prepare --dataroot /tmp/w --version v1.0-synth --out /tmp/w/index.jsonl
  python tools/check_devkit.py --dataroot /tmp/w --version v1.0-synth --index /tmp/w/index.jsonl
"""
import argparse
import json
import sys
import time

import numpy as np
from nuscenes.nuscenes import NuScenes
from pyquaternion import Quaternion


def waypoints(nusc, sample, frame):
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    pose = nusc.get("ego_pose", sd["ego_pose_token"])
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    rot_inv = Quaternion(pose["rotation"]).inverse
    out, valid = [], []
    cur = sample
    for _ in range(10):
        if not cur["next"]:
            out.append([0.0, 0.0])
            valid.append(False)
            continue
        cur = nusc.get("sample", cur["next"])
        fsd = nusc.get("sample_data", cur["data"]["LIDAR_TOP"])
        fpose = nusc.get("ego_pose", fsd["ego_pose_token"])
        p = rot_inv.rotate(np.array(fpose["translation"]) - np.array(pose["translation"]))
        if frame == "lidar":
            p = Quaternion(cs["rotation"]).inverse.rotate(p - np.array(cs["translation"]))
        out.append([p[0], p[1]])
        valid.append(True)
    return np.array(out), valid


def category(pts, valid):
    # Same rule as maxv1-data::waypoints::categorize (defaults), on the ego-frame trajectory.
    k = next((i for i in range(5, -1, -1) if valid[i]), None)
    x, y = (0.0, 0.0) if k is None else pts[k]
    if np.hypot(x, y) < 1.0:
        return "wait"
    return "left" if y >= 2.0 else "right" if y <= -2.0 else "straight"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataroot", required=True)
    ap.add_argument("--version", required=True)
    ap.add_argument("--index", required=True)
    ap.add_argument("--frame", default="ego", choices=["ego", "lidar"])
    a = ap.parse_args()
    t = time.time()
    nusc = NuScenes(version=a.version, dataroot=a.dataroot, verbose=False)
    print(f"devkit loaded {a.version}: {len(nusc.scene)} scenes, {len(nusc.sample)} samples, "
          f"{len(nusc.sample_data)} sample_data in {time.time() - t:.2f} s")
    worst, n = 0.0, 0
    for line in open(a.index):
        r = json.loads(line)
        s = nusc.get("sample", r["sample_token"])
        pts, valid = waypoints(nusc, s, a.frame)
        assert valid == r["valid"], (r["sample_token"], valid, r["valid"])
        worst = max(worst, float(np.abs(pts - np.array(r["waypoints"])).max()))
        assert nusc.get("sample_data", s["data"]["CAM_FRONT"])["filename"] == r["image"]
        assert nusc.get("sample_data", s["data"]["LIDAR_TOP"])["filename"] == r["lidar"]
        if a.frame == "ego":
            assert category(pts, valid) == r["category"], (r["sample_token"], category(pts, valid), r["category"])
        n += 1
    print(f"{n} samples: max |waypoint difference| = {worst:.3e} m; valid masks, files and categories equal")
    if worst > 1e-6:
        sys.exit(1)


if __name__ == "__main__":
    main()
