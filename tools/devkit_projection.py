"""Golden fixture for maxv1-fusion from the official nuscenes-devkit, and the devkit's speed.

1. Writes a small synthetic nuScenes set with `maxv1 synth` (1600x900 CAM_FRONT, real
   calibration, global coordinates in the hundreds of metres, 35 ms camera offset).
2. For one sample, runs the devkit's own chain (`LidarPointCloud.from_file`, `rotate`,
   `translate`, `view_points`, the `min_dist` / image-border mask), checks it against
   `NuScenesExplorer.map_pointcloud_to_image` point for point, and writes the sweep, the four
   calibration/pose records and the projected points (index, u, v, camera z) to
   maxv1-fusion/tests/fixtures/devkit/.
3. Times `map_pointcloud_to_image` on a real-size sweep (34,688 points).

Usage: cargo build --release && pip install nuscenes-devkit && python tools/devkit_projection.py
"""
import json
import pathlib
import shutil
import subprocess
import tempfile
import timeit

import numpy as np
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.data_classes import LidarPointCloud
from nuscenes.utils.geometry_utils import view_points
from pyquaternion import Quaternion

ROOT = pathlib.Path(__file__).resolve().parent.parent
OUT = ROOT / "maxv1-fusion" / "tests" / "fixtures" / "devkit"
MAXV1 = ROOT / "target" / "release" / "maxv1"


def synth(dirname, azimuth_steps, seed=11):
    subprocess.run([str(MAXV1), "synth", "--out", dirname, "--scenes", "1", "--samples-per-scene", "3", "--overwrite",
                    "--image-size", "1600x900", "--lidar-azimuth-steps", str(azimuth_steps), "--seed", str(seed)],
                   check=True, stdout=subprocess.DEVNULL)
    return NuScenes(version="v1.0-synth", dataroot=dirname, verbose=False)


def devkit_chain(nusc, lidar_token, cam_token, min_dist=1.0):
    # The steps of NuScenesExplorer.map_pointcloud_to_image, keeping the point indices.
    cam = nusc.get("sample_data", cam_token)
    pointsensor = nusc.get("sample_data", lidar_token)
    pc = LidarPointCloud.from_file(str(pathlib.Path(nusc.dataroot) / pointsensor["filename"]))
    cs = nusc.get("calibrated_sensor", pointsensor["calibrated_sensor_token"])
    pc.rotate(Quaternion(cs["rotation"]).rotation_matrix)
    pc.translate(np.array(cs["translation"]))
    pose = nusc.get("ego_pose", pointsensor["ego_pose_token"])
    pc.rotate(Quaternion(pose["rotation"]).rotation_matrix)
    pc.translate(np.array(pose["translation"]))
    pose_cam = nusc.get("ego_pose", cam["ego_pose_token"])
    pc.translate(-np.array(pose_cam["translation"]))
    pc.rotate(Quaternion(pose_cam["rotation"]).rotation_matrix.T)
    cs_cam = nusc.get("calibrated_sensor", cam["calibrated_sensor_token"])
    pc.translate(-np.array(cs_cam["translation"]))
    pc.rotate(Quaternion(cs_cam["rotation"]).rotation_matrix.T)
    depths = pc.points[2, :]
    points = view_points(pc.points[:3, :], np.array(cs_cam["camera_intrinsic"]), normalize=True)
    w, h = cam["width"], cam["height"]
    mask = (depths > min_dist) & (points[0] > 1) & (points[0] < w - 1) & (points[1] > 1) & (points[1] < h - 1)
    idx = np.nonzero(mask)[0]
    return idx, points[:2, idx], depths[idx], (cs, pose, pose_cam, cs_cam, w, h, pointsensor["filename"])


def write_fixture(nusc, out):
    s = nusc.sample[1]
    lidar, cam = s["data"]["LIDAR_TOP"], s["data"]["CAM_FRONT"]
    idx, uv, z, (cs, pose, pose_cam, cs_cam, w, h, fname) = devkit_chain(nusc, lidar, cam)
    ref_points, ref_depths, _ = nusc.explorer.map_pointcloud_to_image(lidar, cam)
    assert np.array_equal(ref_points[:2], uv) and np.array_equal(ref_depths, z), "replication differs from the devkit"
    out.mkdir(parents=True, exist_ok=True)
    shutil.copy(pathlib.Path(nusc.dataroot) / fname, out / "lidar.pcd.bin")
    keep = lambda r: {"translation": r["translation"], "rotation": r["rotation"]}
    (out / "calib.json").write_text(json.dumps({
        "sample_token": s["token"], "width": w, "height": h, "camera_intrinsic": cs_cam["camera_intrinsic"],
        "ego_from_lidar": keep(cs), "global_from_ego_at_lidar": keep(pose),
        "global_from_ego_at_cam": keep(pose_cam), "ego_from_cam": keep(cs_cam)}, indent=1) + "\n")
    (out / "projection.json").write_text(json.dumps({
        "index": idx.tolist(), "u": uv[0].tolist(), "v": uv[1].tolist(), "z": z.tolist()}) + "\n")
    n = LidarPointCloud.from_file(str(out / "lidar.pcd.bin")).nbr_points()
    print(f"{out.name}: {len(idx)} of {n} points in view, ego at {np.round(pose['translation'][:2], 1)} m")


def main():
    # "far": the world as generated (ego ~2,300 m from the origin, like the far end of
    # boston-seaport), where the devkit's float32 rounding reaches ~0.05 px; "near": a seed whose
    # scene lies within ~700 m of the origin, where it stays below 0.01 px.
    with tempfile.TemporaryDirectory() as d:
        write_fixture(synth(d, 180, seed=11), OUT / "far")
        for seed in range(1000):
            nusc = synth(d, 180, seed=seed)
            if np.linalg.norm(nusc.ego_pose[0]["translation"][:2]) < 700:
                write_fixture(nusc, OUT / "near")
                break

    with tempfile.TemporaryDirectory() as d:
        # Sky rays return nothing, so cast more rays and keep the first 34,688 points: the size
        # of a real nuScenes keyframe sweep.
        nusc = synth(d, 1400)
        s = nusc.sample[1]
        lidar, cam = s["data"]["LIDAR_TOP"], s["data"]["CAM_FRONT"]
        path = pathlib.Path(d) / nusc.get("sample_data", lidar)["filename"]
        raw = np.fromfile(path, dtype=np.float32).reshape(-1, 5)
        assert len(raw) >= 34688, len(raw)
        raw[:34688].tofile(path)
        n = LidarPointCloud.from_file(str(path)).nbr_points()
        runs = 30
        t = timeit.timeit(lambda: nusc.explorer.map_pointcloud_to_image(lidar, cam), number=runs) / runs
        print(f"devkit map_pointcloud_to_image, {n} points, 1600x900: {t * 1e3:.2f} ms per call (mean of {runs})")


if __name__ == "__main__":
    main()
