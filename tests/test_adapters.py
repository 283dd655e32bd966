"""Public-dataset adapters (KITTI raw, DDAD, nuScenes) against fixtures in the real formats made
from one synthetic car_6cam recording: every adapter's sample must equal the rig loader's sample
of the same rendered frames (images, K, E, motion, LiDAR depth), and its LiDAR must land on the
renderer's dense depth."""
import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
import torch

from articu_ops.poses import rigid_inverse
from train.data import format as fmt
from train.data.adapters.base import quaternion_matrix, rigid, scale_intrinsics
from train.data.adapters.evaluation import KITTI_EIGEN, EvalProtocol, depth_metrics, garg_crop_mask
from train.data.adapters.kitti import KittiRaw, oxts_pose
from train.data.format import DatasetError
from train.data.generate import GeneratorConfig, generate
from train.data.loader import RigDataset

H, W, FRAMES = 48, 80, 4
CFG = GeneratorConfig(rig="car_6cam", height=H, width=W, lidar_azimuth_steps=512, movers=0, seed=3)


@pytest.fixture(scope="module")
def rig_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("car6")
    generate(root, 1, FRAMES, CFG, progress=False)
    return root


def _frame(rig_dir, k):
    d = rig_dir / "seq_0000" / fmt.frame_name(k)
    return d, json.loads((d / fmt.FRAME_JSON).read_text())


def _world_T_body(meta):
    return torch.tensor(meta["world_T_body"]["car"], dtype=torch.float64)


def _rot(axis, a):
    c, s = math.cos(a), math.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = torch.eye(3, dtype=torch.float64)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _numbers(x):
    return " ".join(repr(float(v)) for v in torch.as_tensor(x).reshape(-1).tolist())


def _assert_same_sample(a, b, cams, atol_pose=1e-5, jpeg=False):
    """Adapter sample ``a`` against rig-loader sample ``b`` restricted to cameras ``cams``
    (``jpeg``: images through a quality-100 4:4:4 JPEG, a few levels off)."""
    if jpeg:
        err = (a["images"] - b["images"][:, cams]).abs()
        assert err.mean() < 2 / 255 and err.max() < 0.15
    else:
        assert torch.equal(a["images"], b["images"][:, cams])
    torch.testing.assert_close(a["K"], b["K"][cams], atol=1e-4, rtol=0)
    torch.testing.assert_close(a["E"], b["E"][cams], atol=atol_pose, rtol=0)
    torch.testing.assert_close(a["gt_body_motion"], b["gt_body_motion"], atol=atol_pose, rtol=0)
    torch.testing.assert_close(a["ref_T_body"], b["ref_T_body"])
    la, lb = a["depth_lidar"], b["depth_lidar"][cams]
    both = (la > 0) & (lb > 0)
    assert (la > 0).sum() > 20 and ((la > 0) == (lb > 0)).float().mean() > 0.995
    assert (la - lb).abs()[both].max() < 1e-3


def _lands_on_dense(sample, rig_sample, cams):
    lid, dense = sample["depth_lidar"], rig_sample["depth_gt"][cams]
    both = (lid > 0) & (dense > 0)
    rel = ((lid - dense).abs() / dense)[both]
    assert both.sum() > 20 and (rel < 0.05).float().mean() > 0.6


# ---------------------------------------------------------------- evaluation helpers

def test_garg_crop_and_metrics():
    m = garg_crop_mask(375, 1242)
    rows, cols = m.any(1).nonzero().flatten(), m.any(0).nonzero().flatten()
    assert (int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1) == (153, 371, 44, 1197)
    g = torch.rand(2, 1, 8, 10, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 50 + 1
    g[0, 0, 0, 0] = 0  # no ground truth: ignored
    out = depth_metrics(2 * g, g, EvalProtocol(max_depth=100, median_scaling=True))
    assert float(out["abs_rel"]) < 1e-12 and float(out["a1"]) == 1 and abs(float(out["ratio"]) - 0.5) < 1e-12
    out = depth_metrics(2 * g, g, EvalProtocol(max_depth=200))
    assert abs(float(out["abs_rel"]) - 1) < 1e-12 and float(out["a1"]) == 0
    assert abs(float(out["rmse_log"]) - math.log(2)) < 1e-12
    # The cap drops ground truth beyond it; a larger prediction is clamped to it.
    out = depth_metrics(torch.full_like(g, 1000.0), g, EvalProtocol(max_depth=30))
    keep = (g > 0) & (g <= 30)
    ref = torch.stack([((30 - g[i][keep[i]]) / g[i][keep[i]]).mean() for i in range(2)]).mean()
    assert abs(float(out["abs_rel"]) - float(ref)) < 1e-12


def test_scale_intrinsics_matches_rig():
    from articu_ops.rig import load_rig
    rig = load_rig("car_6cam")
    K = scale_intrinsics(rig.K(), [(c.height, c.width) for c in rig.cameras], 48, 80)
    torch.testing.assert_close(K, rig.intrinsics(48, 80))


# ---------------------------------------------------------------- KITTI raw

KITTI_DRIVE = "2011_09_26/2011_09_26_drive_0001_sync"
LAT0, LON0 = 49.0, 8.4


def write_kitti(rig_dir, out, cam=0):
    """KITTI raw layout of the rig recording's camera ``cam`` (as image_02) and its LiDAR."""
    ds = RigDataset(rig_dir)
    rig = ds.rig
    date = out / KITTI_DRIVE.split("/")[0]
    drive = out / KITTI_DRIVE
    for sub in ("image_02/data", "velodyne_points/data", "oxts/data"):
        (drive / sub).mkdir(parents=True, exist_ok=True)
    K = rig.intrinsics(H, W)[cam]
    t2 = torch.tensor([0.06, -0.01, 0.002], dtype=torch.float64)   # rectified camera 2 vs camera 0
    R_rect = _rot(1, 0.01) @ _rot(0, -0.004)
    P = torch.cat([K, (K @ t2)[:, None]], 1)
    velo_to_cam = rigid_inverse(rigid(R_rect, [0, 0, 0])) @ rigid(torch.eye(3), -t2) @ rigid_inverse(rig.E()[cam])
    (date / "calib_cam_to_cam.txt").write_text(
        f"calib_time: 09-Jan-2012 13:57:47\nS_rect_02: {W}.0 {H}.0\nR_rect_00: {_numbers(R_rect)}\n"
        f"P_rect_02: {_numbers(P)}\n")
    (date / "calib_velo_to_cam.txt").write_text(
        f"calib_time: 15-Mar-2012 11:37:16\nR: {_numbers(velo_to_cam[:3, :3])}\nT: {_numbers(velo_to_cam[:3, 3])}\n")
    velo_T_imu = rigid(_rot(2, 0.02), [-0.8, 0.3, -0.9])
    (date / "calib_imu_to_velo.txt").write_text(
        f"R: {_numbers(velo_T_imu[:3, :3])}\nT: {_numbers(velo_T_imu[:3, 3])}\n")
    scale = math.cos(math.radians(LAT0))
    r = scale * 6378137.0
    _, meta0 = _frame(rig_dir, 0)
    p0 = (_world_T_body(meta0) @ velo_T_imu)[:3, 3]
    offset = torch.tensor([r * math.radians(LON0), r * math.log(math.tan(math.radians(90 + LAT0) / 2)), 110.0],
                          dtype=torch.float64) - p0
    for k in range(FRAMES):
        d, meta = _frame(rig_dir, k)
        shutil.copy(d / meta["cameras"][rig.camera_names[cam]]["image"], drive / "image_02/data" / f"{k:010d}.png")
        pts = np.load(d / meta["lidar"]["car"])
        refl = np.linspace(0, 1, len(pts), dtype=np.float32)[:, None]
        np.hstack([pts, refl]).astype(np.float32).tofile(drive / "velodyne_points/data" / f"{k:010d}.bin")
        T = _world_T_body(meta) @ velo_T_imu
        R, t = T[:3, :3], T[:3, 3] + offset
        lat = math.degrees(2 * math.atan(math.exp(float(t[1]) / r))) - 90
        lon = math.degrees(float(t[0]) / r)
        rpy = (math.atan2(R[2, 1], R[2, 2]), -math.asin(R[2, 0]), math.atan2(R[1, 0], R[0, 0]))
        rec = [lat, lon, float(t[2]), *rpy] + [0.0] * 24
        (drive / "oxts/data" / f"{k:010d}.txt").write_text(" ".join(repr(v) for v in rec) + "\n")
    return ds


@pytest.fixture(scope="module")
def kitti_dir(rig_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("kitti")
    write_kitti(rig_dir, out)
    return out


def test_oxts_pose_matches_devkit_formula():
    # A record at the equator-free reference: zero angles give identity rotation; yaw turns about z.
    rec = np.array([LAT0, LON0, 100.0, 0.0, 0.0, 0.3])
    T = oxts_pose(rec, math.cos(math.radians(LAT0)))
    torch.testing.assert_close(T[:3, :3], _rot(2, 0.3))
    r = 6378137.0 * math.cos(math.radians(LAT0))
    assert abs(float(T[0, 3]) - r * LON0 * math.pi / 180) < 1e-6 and float(T[2, 3]) == 100.0


def test_kitti_matches_rig_loader(kitti_dir, rig_dir):
    ds = KittiRaw(kitti_dir)
    ref = RigDataset(rig_dir)
    assert len(ds) == FRAMES - 2 and ds.rig.n_cams == 1 and (ds.height, ds.width) == (H, W)
    for i in range(len(ds)):
        s, r = ds[i], ref[i]
        _assert_same_sample(s, r, [0])
        _lands_on_dense(s, r, [0])
        assert s["articulation"].shape == (3, 0) and s["camera_height"].tolist() == [pytest.approx(1.65)]
        torch.testing.assert_close(ds.gt_depth(i)[:, 0], s["depth_lidar"][0])


def test_kitti_split_file_and_resize(kitti_dir, rig_dir, tmp_path):
    split = tmp_path / "eigen_test_files.txt"
    split.write_text(f"{KITTI_DRIVE} 2 l\n\n{KITTI_DRIVE} 0000000001 l\n")
    ds = KittiRaw(kitti_dir, split, taus=(), height=24, width=40)
    assert len(ds) == 2 and ds.entries[0] == (KITTI_DRIVE, 2, "l")
    s = ds[0]
    assert s["images"].shape == (1, 1, 3, 24, 40) and s["gt_body_motion"].shape == (0, 1, 4, 4)
    torch.testing.assert_close(s["K"][0].double(), RigDataset(rig_dir).rig.intrinsics(24, 40)[0], atol=1e-5, rtol=0)
    # Evaluating the dense ground truth against the LiDAR one: near-perfect under the protocol.
    dense = RigDataset(rig_dir, taus=(-1, 1))[1]["depth_gt"][:1]
    m = depth_metrics(dense, ds.gt_depth(0), KITTI_EIGEN)
    assert float(m["a1"]) > 0.9 and abs(float(m["ratio"]) - 1) < 0.05


def test_kitti_errors_name_the_file(kitti_dir, tmp_path):
    bad = tmp_path / "kitti"
    shutil.copytree(kitti_dir, bad)
    date = bad / KITTI_DRIVE.split("/")[0]
    text = (date / "calib_cam_to_cam.txt").read_text()
    (date / "calib_cam_to_cam.txt").write_text(text.replace("P_rect_02", "P_rect_99"))
    with pytest.raises(DatasetError, match=r"calib_cam_to_cam.txt: missing entry 'P_rect_02'"):
        KittiRaw(bad)
    (date / "calib_cam_to_cam.txt").write_text(text)
    (bad / KITTI_DRIVE / "oxts/data/0000000002.txt").unlink()
    with pytest.raises(DatasetError, match=r"0000000002.txt: missing file"):
        KittiRaw(bad)
    split = tmp_path / "split.txt"
    split.write_text(f"{KITTI_DRIVE} 1\n")
    (bad / KITTI_DRIVE / "velodyne_points/data/0000000001.bin").write_bytes(b"\0" * 6)
    with pytest.raises(DatasetError, match=r"0000000001.bin: Velodyne scan must hold float32"):
        KittiRaw(bad, split, taus=())[0]
    (bad / KITTI_DRIVE / "image_02/data/0000000001.png").write_bytes(b"not a png")
    with pytest.raises(DatasetError, match=r"0000000001.png: corrupt or unreadable image"):
        KittiRaw(bad, split, taus=())[0]
    split.write_text(f"{KITTI_DRIVE} x1 l\n")
    with pytest.raises(DatasetError, match=r"split.txt: line 1"):
        KittiRaw(bad, split)


# ---------------------------------------------------------------- DDAD

def _dgp_pose(T):
    R = T[:3, :3]
    # Rotation matrix -> unit quaternion (Shepperd: largest diagonal term first).
    tr = float(R.trace())
    if tr > 0:
        w = math.sqrt(1 + tr) / 2
        x, y, z = ((R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w))
    else:
        i = int(torch.argmax(torch.diagonal(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        q = [0.0, 0.0, 0.0]
        q[i] = math.sqrt(1 + R[i, i] - R[j, j] - R[k, k]) / 2
        w = float(R[k, j] - R[j, k]) / (4 * q[i])
        q[j] = float(R[j, i] + R[i, j]) / (4 * q[i])
        q[k] = float(R[k, i] + R[i, k]) / (4 * q[i])
        x, y, z = q
    t = T[:3, 3].tolist()
    return {"translation": {"x": t[0], "y": t[1], "z": t[2]},
            "rotation": {"qw": float(w), "qx": float(x), "qy": float(y), "qz": float(z)}}


VEHICLE_T_LIDAR = rigid(_rot(2, 0.03), [1.2, 0.0, 1.9])   # vehicle frame on the ground under the LiDAR


def write_ddad(rig_dir, out, mask_dir=None):
    """dgp layout of the rig recording (one scene, 'train' split), optional static masks from the labels."""
    ds = RigDataset(rig_dir)
    rig = ds.rig
    scene_dir = out / "000000"
    calib_key = "a1b2c3"
    (scene_dir / "calibration").mkdir(parents=True)
    K = rig.intrinsics(H, W)
    V_T_C = VEHICLE_T_LIDAR[None] @ rig.E()
    calib = {"names": list(rig.camera_names) + ["LIDAR"],
             "intrinsics": [{"fx": float(k[0, 0]), "fy": float(k[1, 1]), "cx": float(k[0, 2]), "cy": float(k[1, 2]),
                             "skew": 0.0, "fov": 0.0} for k in K] + [{}],
             "extrinsics": [_dgp_pose(T) for T in V_T_C] + [_dgp_pose(VEHICLE_T_LIDAR)]}
    (scene_dir / "calibration" / f"{calib_key}.json").write_text(json.dumps(calib))
    data, samples = [], []
    for k in reversed(range(FRAMES)):  # samples stored out of time order: the reader sorts them
        d, meta = _frame(rig_dir, k)
        ts = 1561645829693649 + 100000 * k
        keys = []
        for c in rig.camera_names:
            rel = f"rgb/{c}/{ts}.png"
            (scene_dir / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(d / meta["cameras"][c]["image"], scene_dir / rel)
            key = f"{c}-{k}"
            data.append({"id": {"name": c, "timestamp": str(ts), "index": str(k)}, "key": key,
                         "datum": {"image": {"filename": rel, "height": H, "width": W, "channels": 3,
                                             "pose": _dgp_pose(_world_T_body(meta) @ rig.E()[rig.camera_index(c)])}}})
            keys.append(key)
        rel = f"point_cloud/LIDAR/{ts}.npz"
        (scene_dir / rel).parent.mkdir(parents=True, exist_ok=True)
        pts = np.load(d / meta["lidar"]["car"])
        np.savez_compressed(scene_dir / rel, data=np.hstack([pts, np.ones((len(pts), 1), np.float32)]))
        data.append({"id": {"name": "LIDAR", "timestamp": str(ts), "index": str(k)}, "key": f"L-{k}",
                     "datum": {"point_cloud": {"filename": rel, "point_format": ["X", "Y", "Z", "INTENSITY"],
                                               "pose": _dgp_pose(_world_T_body(meta))}}})
        samples.append({"id": {"log": "", "timestamp": str(ts), "index": str(k)}, "datum_keys": keys + [f"L-{k}"],
                        "calibration_key": calib_key})
    (scene_dir / "scene_0f1e2d.json").write_text(json.dumps({"name": "000000", "samples": samples, "data": data}))
    (out / "ddad.json").write_text(json.dumps({"scene_splits": {"0": {"filenames": ["000000/scene_0f1e2d.json"]},
                                                                "1": {"filenames": []}}}))
    if mask_dir is not None:
        d, meta = _frame(rig_dir, 0)
        (mask_dir / "000000").mkdir(parents=True)
        for c in rig.camera_names:
            Image.fromarray((hand_made_mask(rig_dir, c)[0].numpy() * 255).astype(np.uint8)).save(
                mask_dir / "000000" / f"{c}.png")


def hand_made_mask(rig_dir, camera):
    """(1, H, W) {0, 1}: the rendered self-occlusion (label 2) plus a bonnet band, for the cameras'
    last rows (the car_6cam body is barely in view at this size)."""
    d, meta = _frame(rig_dir, 0)
    m = (fmt.read_label(d / meta["cameras"][camera]["label"]) != 2).float()
    m[:, H - 3 - int(camera[-1]) % 3:] = 0
    return m


@pytest.fixture(scope="module")
def ddad_dir(rig_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("ddad")
    write_ddad(rig_dir, out, out / "masks")
    return out


def test_dgp_quaternion_round_trip():
    for R in (_rot(2, 0.3) @ _rot(0, 2.9), _rot(1, math.pi), _rot(0, -1.0) @ _rot(2, 3.0)):
        q = _dgp_pose(rigid(R, [0, 0, 0]))["rotation"]
        torch.testing.assert_close(quaternion_matrix(q["qw"], q["qx"], q["qy"], q["qz"]), R)


def test_ddad_matches_rig_loader(ddad_dir, rig_dir):
    from train.data.adapters.ddad import DDAD
    ds = DDAD(ddad_dir, "train", mask_dir=ddad_dir / "masks")
    ref = RigDataset(rig_dir, mask_source="label")
    assert len(ds) == FRAMES - 2 and ds.rig.n_cams == 6 and ds.rig.bodies[0].ring == ref.rig.bodies[0].ring
    torch.testing.assert_close(ds.rig.E(), ref.rig.E(), atol=1e-9, rtol=0)
    cams = list(range(6))
    for i in range(len(ds)):
        s, r = ds[i], ref[i]
        _assert_same_sample(s, r, cams)
        _lands_on_dense(s, r, cams)
        expected = torch.stack([hand_made_mask(rig_dir, c) for c in ref.rig.camera_names])
        assert torch.equal(s["mask"], expected[None].expand(3, -1, -1, -1, -1))
        assert (s["mask"] == 0).any()
        torch.testing.assert_close(s["camera_height"], r["camera_height"], atol=1e-6, rtol=0)
    # The range option drops far returns; no masks without mask files.
    near = DDAD(ddad_dir, "train", max_depth=10.0)[0]
    full = ds[0]
    assert near["depth_lidar"].max() <= 10 and (near["depth_lidar"] > 0).sum() < (full["depth_lidar"] > 0).sum()
    keep = full["depth_lidar"] <= 10
    assert torch.equal(near["depth_lidar"], torch.where(keep, full["depth_lidar"], torch.zeros(())))
    assert near["mask"].eq(1).all() and len(DDAD(ddad_dir, ["000000/scene_0f1e2d.json"], taus=(-1,))) == FRAMES - 1


def test_ddad_errors_name_the_file(ddad_dir, tmp_path):
    from train.data.adapters.ddad import DDAD
    bad = tmp_path / "ddad"
    shutil.copytree(ddad_dir, bad)
    calib = bad / "000000/calibration/a1b2c3.json"
    good = calib.read_text()
    calib.write_text(good[:40])
    with pytest.raises(DatasetError, match=r"a1b2c3.json: corrupt JSON"):
        DDAD(bad)
    d = json.loads(good)
    del d["intrinsics"][0]["fx"]
    calib.write_text(json.dumps(d))
    with pytest.raises(DatasetError, match=r"a1b2c3.json intrinsics of CAMERA_01: malformed intrinsics"):
        DDAD(bad)
    calib.write_text(good)
    for p in (bad / "masks/000000").glob("*.png"):  # one mask set for every scene: masks/<camera>.png
        p.rename(bad / "masks" / p.name)
    assert torch.equal(DDAD(bad, mask_dir=bad / "masks")[0]["mask"], DDAD(ddad_dir, mask_dir=ddad_dir / "masks")[0]["mask"])
    (bad / "masks/CAMERA_01.png").unlink()
    with pytest.raises(DatasetError, match=r"CAMERA_01.png: missing mask file"):
        DDAD(bad, mask_dir=bad / "masks")
    img = bad / "000000/rgb/CAMERA_07" / f"{1561645829693649 + 100000}.png"  # frame 1: in sample 0
    img.unlink()
    with pytest.raises(DatasetError, match=f"{img.name}: missing file"):
        DDAD(bad)[0]
    with pytest.raises(ValueError, match="argument 'split'"):
        DDAD(bad, "everything")


# ---------------------------------------------------------------- nuScenes

NUSC_CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT")
KEYFRAMES = (0, 2)  # frames 1 and 3 are sweeps


def _nusc_pose(T):
    q = _dgp_pose(T)["rotation"]
    return {"rotation": [q["qw"], q["qx"], q["qy"], q["qz"]], "translation": T[:3, 3].tolist()}


def write_nuscenes(rig_dir, out, version="v1.0-mini", early=None):
    """Devkit tables of the rig recording: scene-0001 (moving; keyframes 0 and 2, sweeps 1 and 3)
    and scene-0002 (the car parked at frame 2's pose: static, filtered). ``early``: a channel
    whose keyframe-2 datum is frame 1's (image and ego pose), as if it fired 0.1 s early."""
    rig = RigDataset(rig_dir).rig
    ring = rig.bodies[0].ring
    tables = {t: [] for t in ("scene", "sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor", "log",
                              "category", "attribute", "visibility", "instance", "sample_annotation", "map")}
    channels = NUSC_CAMERAS + ("LIDAR_TOP",)
    K = rig.intrinsics(H, W)
    for i, ch in enumerate(channels):
        tables["sensor"].append({"token": f"sensor-{ch}", "channel": ch, "modality": "lidar" if i == 6 else "camera"})
        if i < 6:
            c = rig.camera_index(ring[i])
            cs = dict(_nusc_pose(VEHICLE_T_LIDAR @ rig.E()[c]), camera_intrinsic=K[c].tolist())
        else:
            cs = dict(_nusc_pose(VEHICLE_T_LIDAR), camera_intrinsic=[])
        tables["calibrated_sensor"].append(dict(cs, token=f"cs-{ch}", sensor_token=f"sensor-{ch}"))
    for si, (scene, frames) in enumerate((("scene-0001", [0, 1, 2, 3]), ("scene-0002", [2, 2, 2, 2]))):
        sample_tok = lambda j: f"{scene}-sample-{j}"
        keys = [j for j in range(4) if j in KEYFRAMES]
        for n, j in enumerate(keys):
            tables["sample"].append({"token": sample_tok(j), "timestamp": 1532402927647951 + 50000 * j,
                                     "scene_token": scene, "prev": sample_tok(keys[n - 1]) if n else "",
                                     "next": sample_tok(keys[n + 1]) if n + 1 < len(keys) else ""})
        tables["scene"].append({"token": scene, "name": scene, "log_token": "log", "nbr_samples": len(keys),
                                "first_sample_token": sample_tok(keys[0]), "last_sample_token": sample_tok(keys[-1]),
                                "description": ""})
        for ch_i, ch in enumerate(channels):
            tok = lambda j: f"{scene}-{ch}-{j}"
            for j, k in enumerate(frames):
                if ch == early and si == 0 and j == 2:
                    k = 1
                d, meta = _frame(rig_dir, k)
                ts = 1532402927647951 + 50000 * j
                key = j in KEYFRAMES
                folder = "samples" if key else "sweeps"
                if ch_i < 6:
                    rel = f"{folder}/{ch}/n015-2018-07-24-11-22-45+0800__{ch}__{ts}_{si}.jpg"
                    (out / rel).parent.mkdir(parents=True, exist_ok=True)
                    Image.open(d / meta["cameras"][ring[ch_i]]["image"]).save(out / rel, quality=100, subsampling=0)
                else:
                    rel = f"{folder}/{ch}/n015-2018-07-24-11-22-45+0800__{ch}__{ts}_{si}.pcd.bin"
                    (out / rel).parent.mkdir(parents=True, exist_ok=True)
                    pts = np.load(d / meta["lidar"]["car"])
                    extra = np.zeros((len(pts), 2), np.float32)
                    np.hstack([pts, extra]).astype(np.float32).tofile(out / rel)
                world_T_ego = _world_T_body(meta) @ rigid_inverse(VEHICLE_T_LIDAR)
                tables["ego_pose"].append(dict(_nusc_pose(world_T_ego), token=f"ego-{tok(j)}", timestamp=ts))
                tables["sample_data"].append({
                    "token": tok(j), "sample_token": sample_tok(j if key else j - 1), "ego_pose_token": f"ego-{tok(j)}",
                    "calibrated_sensor_token": f"cs-{ch}", "timestamp": ts, "fileformat": rel.split(".", 1)[1],
                    "is_key_frame": key, "height": H if ch_i < 6 else 0, "width": W if ch_i < 6 else 0,
                    "filename": rel, "prev": tok(j - 1) if j else "", "next": tok(j + 1) if j < 3 else ""})
    tables["log"].append({"token": "log", "logfile": "", "vehicle": "n015", "date_captured": "2018-07-24",
                          "location": "singapore-onenorth"})
    tables["map"].append({"token": "map", "log_tokens": ["log"], "category": "semantic_prior",
                          "filename": "maps/none.png"})
    (out / "maps").mkdir()
    Image.fromarray(np.zeros((4, 4), np.uint8)).save(out / "maps/none.png")
    (out / version).mkdir(parents=True)
    for name, rows in tables.items():
        (out / version / f"{name}.json").write_text(json.dumps(rows))


@pytest.fixture(scope="module")
def nusc_dir(rig_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("nuscenes")
    write_nuscenes(rig_dir, out)
    return out


def test_nuscenes_matches_rig_loader(nusc_dir, rig_dir):
    from train.data.adapters.nuscenes import NuScenes
    ds = NuScenes(nusc_dir, "v1.0-mini")
    ref = RigDataset(rig_dir)
    # Keyframe 0 lacks a previous sweep; scene-0002's keyframe 2 is static.
    assert len(ds) == 1 and ds.sample_tokens == ["scene-0001-sample-2"] and ds.n_static == 1
    cams = [ref.rig.camera_index(c) for c in ref.rig.bodies[0].ring]
    s, r = ds[0], ref[1]  # both: target frame 2, context frames 1 and 3
    _assert_same_sample(s, r, cams, jpeg=True)
    _lands_on_dense(s, r, cams)
    torch.testing.assert_close(s["camera_height"], r["camera_height"][cams], atol=1e-6, rtol=0)
    assert len(NuScenes(nusc_dir, "v1.0-mini", min_translation=0.0)) == 2
    # Split by scene name or by sample token.
    assert NuScenes(nusc_dir, "v1.0-mini", split=["scene-0001"]).sample_tokens == ["scene-0001-sample-2"]
    assert len(NuScenes(nusc_dir, "v1.0-mini", split=["scene-0001-sample-0"], taus=())) == 1


def test_nuscenes_sensors_keep_their_own_time(rig_dir, tmp_path):
    """A camera firing before the LiDAR: its E holds its own pose in the body frame, and the
    keyframe sweep lands on the depth the camera saw at its own time (static scene)."""
    from train.data.adapters.nuscenes import NuScenes
    write_nuscenes(rig_dir, tmp_path, early="CAM_BACK")
    s = NuScenes(tmp_path, "v1.0-mini")[0]
    ref = RigDataset(rig_dir)
    c = NUSC_CAMERAS.index("CAM_BACK")
    rc = ref.rig.camera_index(ref.rig.bodies[0].ring[c])
    W1, W2 = (_world_T_body(_frame(rig_dir, k)[1]) for k in (1, 2))
    torch.testing.assert_close(s["E"][c].double(), rigid_inverse(W2) @ W1 @ ref.rig.E()[rc], atol=1e-5, rtol=0)
    # The sweep of frame 2 seen from the camera's true pose at frame 1 (poses of the frame files).
    from train.data.render import points_to_camera_depth
    d2, meta2 = _frame(rig_dir, 2)
    pts = torch.from_numpy(np.load(d2 / meta2["lidar"]["car"]))
    expect = points_to_camera_depth(pts, rigid_inverse(W1 @ ref.rig.E()[rc]) @ W2, ref.K[rc].double(), H, W)
    lid = s["depth_lidar"][c]
    assert ((lid > 0) == (expect > 0)).float().mean() > 0.995 and (lid - expect).abs()[(lid > 0) & (expect > 0)].max() < 1e-3
    # ... lands on what the camera saw then, closer than on the frame-2 depth.
    rel = lambda dense: ((lid - dense).abs() / dense.clamp(min=1e-6))[(lid > 0) & (dense > 0)]
    then, now = rel(ref[0]["depth_gt"][rc]), rel(ref[1]["depth_gt"][rc])
    assert (then < 0.05).float().mean() > 0.85 and then.median() < 0.7 * now.median()


def test_nuscenes_errors_name_the_table(nusc_dir, tmp_path):
    from train.data.adapters.nuscenes import NuScenes
    bad = tmp_path / "nusc"
    shutil.copytree(nusc_dir, bad)
    (bad / "v1.0-mini/ego_pose.json").unlink()
    with pytest.raises(DatasetError, match=r"v1.0-mini/ego_pose.json: missing file"):
        NuScenes(bad, "v1.0-mini")
    shutil.copy(nusc_dir / "v1.0-mini/ego_pose.json", bad / "v1.0-mini/ego_pose.json")
    rows = json.loads((bad / "v1.0-mini/calibrated_sensor.json").read_text())
    rows[0]["camera_intrinsic"] = [[1, 0], [0, 1]]
    (bad / "v1.0-mini/calibrated_sensor.json").write_text(json.dumps(rows))
    with pytest.raises(DatasetError, match=r"calibrated_sensor.json: record 'cs-CAM_FRONT'.*3x3"):
        NuScenes(bad, "v1.0-mini")
    shutil.copy(nusc_dir / "v1.0-mini/calibrated_sensor.json", bad / "v1.0-mini/calibrated_sensor.json")
    rows = json.loads((bad / "v1.0-mini/sample_data.json").read_text())
    rows[1]["ego_pose_token"] = "nowhere"
    (bad / "v1.0-mini/sample_data.json").write_text(json.dumps(rows))
    with pytest.raises(DatasetError, match=r"ego_pose.json: no record with token 'nowhere'"):
        NuScenes(bad, "v1.0-mini")
    shutil.copy(nusc_dir / "v1.0-mini/sample_data.json", bad / "v1.0-mini/sample_data.json")
    with pytest.raises(DatasetError, match=r"'scene-9' is neither a sample token nor a scene name"):
        NuScenes(bad, "v1.0-mini", split=["scene-9"])
    lidar = next((bad / "samples/LIDAR_TOP").glob("*__1532402927747951_0.pcd.bin"))
    lidar.write_bytes(b"\0" * 8)
    with pytest.raises(DatasetError, match=re.escape(lidar.name) + ": LiDAR sweep must hold"):
        NuScenes(bad, "v1.0-mini")[0]


def test_nuscenes_devkit_reads_the_fixture(nusc_dir):
    """Cross-check of the fixture's tables with the official devkit (skipped where not installed)."""
    devkit = pytest.importorskip("nuscenes.nuscenes")
    from train.data.adapters.nuscenes import NuScenes
    nusc = devkit.NuScenes(version="v1.0-mini", dataroot=str(nusc_dir), verbose=False)
    ds = NuScenes(nusc_dir, "v1.0-mini")
    sample = nusc.get("sample", ds.sample_tokens[0])
    for i, ch in enumerate(NUSC_CAMERAS):
        sd = nusc.get("sample_data", sample["data"][ch])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        path, _, K = nusc.get_sample_data(sd["token"])
        assert Path(path) == ds.samples[0][1].images[i]
        torch.testing.assert_close(torch.tensor(K, dtype=torch.float32), ds[0]["K"][i], atol=1e-4, rtol=0)
        assert nusc.get("sensor", cs["sensor_token"])["channel"] == ch
    # The devkit's LiDAR-to-image map lands where the adapter's LiDAR depth is.
    s = ds[0]
    for i, ch in enumerate(NUSC_CAMERAS):
        uv, depth, _ = nusc.explorer.map_pointcloud_to_image(sample["data"]["LIDAR_TOP"], sample["data"][ch],
                                                              min_dist=1.0)
        u, v = np.round(uv[0]).astype(int), np.round(uv[1]).astype(int)
        ours = s["depth_lidar"][i, 0].numpy()[v, u]
        assert len(depth) > 20 and (ours > 0).all() and (ours <= depth + 1e-3).all()
        nearest = np.full((H, W), np.inf)
        np.minimum.at(nearest, (v, u), depth)  # the closest point per pixel, as the adapter keeps
        inner = (u >= 2) & (u < W - 2) & (v >= 2) & (v < H - 2)  # the devkit drops points within 1 px of the edge
        assert np.abs(ours - nearest[v, u])[inner].max() < 1e-3


# ---------------------------------------------------------------- prior tool

@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    """A randomly initialised, very small Depth Anything (V2 architecture) saved like a real checkpoint."""
    tf = pytest.importorskip("transformers")
    bb = tf.Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64,
                         patch_size=14, image_size=70, out_indices=[1, 2, 3, 4], reshape_hidden_states=False)
    cfg = tf.DepthAnythingConfig(backbone_config=bb, reassemble_hidden_size=32, neck_hidden_sizes=[8, 16, 32, 32],
                                 fusion_hidden_size=16, head_hidden_size=8, patch_size=14)
    torch.manual_seed(0)
    model = tf.DepthAnythingForDepthEstimation(cfg).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0, 0.2)  # the default init's output is ~0 (final ReLU): make the priors non-trivial
    path = tmp_path_factory.mktemp("tiny_da")
    model.save_pretrained(path)
    return path


def test_prior_tool_missing_checkpoint(kitti_dir, tmp_path, capsys):
    from train.data.prior_tool import main
    assert main(["--dataset", "kitti", "--root", str(kitti_dir), "--checkpoint", str(tmp_path / "nothing"),
                 "--quiet"]) == 2
    err = capsys.readouterr().err
    assert str(tmp_path / "nothing") in err and "config.json" in err and "nothing is downloaded" in err
    with pytest.raises(DatasetError, match=r"priors/.*image_02/data/0000000000.png.npy: missing prior cache file"):
        KittiRaw(kitti_dir, prior="cache")[0]


def test_prior_tool_caches_resumes_and_feeds_the_loader(kitti_dir, tiny_checkpoint, tmp_path):
    from transformers import DepthAnythingForDepthEstimation
    from train.data.prior_tool import main, normalise
    root = tmp_path / "kitti"
    shutil.copytree(kitti_dir, root)
    args = ["--dataset", "kitti", "--root", str(root), "--checkpoint", str(tiny_checkpoint), "--device", "cpu",
            "--batch-size", "3", "--input-height", "28", "--threads", "1", "--quiet"]
    assert main(args) == 0
    cache = sorted((root / "priors").rglob("*.npy"))
    assert [p.name for p in cache] == [f"{k:010d}.png.npy" for k in range(FRAMES)]
    # Each cache file is the model's output for that image alone (batching changes nothing): input
    # 28 x 42 (28 rows, 80 * 28 / 48 = 46.7 -> 42 columns, patch multiples), ImageNet normalisation.
    model = DepthAnythingForDepthEstimation.from_pretrained(str(tiny_checkpoint), local_files_only=True).eval()
    mean, std = torch.tensor([0.485, 0.456, 0.406])[:, None, None], torch.tensor([0.229, 0.224, 0.225])[:, None, None]
    for k, p in enumerate(cache):
        img = fmt.read_image(root / KITTI_DRIVE / "image_02/data" / f"{k:010d}.png")[None]
        x = torch.nn.functional.interpolate(img, size=(28, 42), mode="bicubic", align_corners=False,
                                            antialias=True).clamp(0, 1)
        with torch.no_grad():
            ref = model(pixel_values=(x - mean) / std).predicted_depth[0].clamp(min=0)
        got = torch.from_numpy(np.load(p).astype(np.float32))
        assert got.shape == (28, 42) and got.std() > 0
        torch.testing.assert_close(got, ref, atol=2e-3 * float(ref.abs().max()) + 1e-6, rtol=1e-2)
    # transformers' own processor normalises the same way.
    proc = pytest.importorskip("transformers").DPTImageProcessor(do_resize=False, do_rescale=False, do_normalize=True,
                                                                 image_mean=[0.485, 0.456, 0.406],
                                                                 image_std=[0.229, 0.224, 0.225], do_pad=False)
    x = torch.rand(3, 28, 42, generator=torch.Generator().manual_seed(1))
    ours = normalise(x[None])[0]
    theirs = torch.as_tensor(np.asarray(proc(x.numpy(), return_tensors="np", input_data_format="channels_first")
                                        ["pixel_values"][0]))
    torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=0)
    # Resumable: only the missing file is redone, to the same values.
    before = np.load(cache[2])
    cache[2].unlink()
    from train.data.prior_tool import open_dataset, run
    stats = run(open_dataset("kitti", root, None, ""), model, torch.device("cpu"), 3, 28, progress=False)
    assert stats == {"written": 1, "skipped": FRAMES - 1}
    np.testing.assert_allclose(np.load(cache[2]).astype(np.float32), before.astype(np.float32), rtol=4e-3, atol=1e-3)
    # The adapter reads the cache, resized to the training resolution.
    s = KittiRaw(root, prior="cache")[0]
    for slot, k in enumerate((0, 1, 2)):
        up = torch.nn.functional.interpolate(torch.from_numpy(np.load(cache[k]).astype(np.float32))[None, None],
                                             size=(H, W), mode="bilinear", align_corners=False)
        torch.testing.assert_close(s["prior"][slot, 0], up[0], atol=1e-6, rtol=0)


# ---------------------------------------------------------------- trainer factories

def test_factories_build_the_adapters(kitti_dir, ddad_dir, nusc_dir, tmp_path):
    from types import SimpleNamespace
    from torch.utils.data import DataLoader
    from train.data.adapters import factories
    cfg = lambda root, train="train": SimpleNamespace(
        data=SimpleNamespace(root=str(root), height=24, width=40, augment=True, split_train=train),
        objective=SimpleNamespace(taus=(-1, 1)), train=SimpleNamespace(seed=0))
    split = tmp_path / "kitti_train.txt"
    split.write_text(f"{KITTI_DRIVE} 1 l\n{KITTI_DRIVE} 2 l\n")
    k = factories.kitti(cfg(kitti_dir, str(split)), str(split))  # data.split_train = a split file
    assert len(k) == 2 and k.augment is not None and k.prior == "none"
    with pytest.raises(DatasetError, match=r"splits/eigen/test_files.txt: missing split file"):
        factories.kitti(cfg(kitti_dir), "test")
    d = factories.ddad(cfg(ddad_dir), "train")
    assert d.augment is not None and (d[0]["mask"] == 0).any()  # masks from ROOT/masks
    with pytest.raises(DatasetError, match="no samples"):  # the fixture's val split is empty
        factories.ddad(cfg(ddad_dir), "val")
    (nusc_dir / "splits").mkdir(exist_ok=True)
    (nusc_dir / "splits/val.txt").write_text("scene-0001\n")
    n = factories.nuscenes(cfg(nusc_dir), "val")
    assert n.tables.dir.name == "v1.0-mini" and len(n) == 1
    batch = next(iter(DataLoader(d, batch_size=2)))  # default collate, as the trainer batches
    assert batch["images"].shape == (2, 3, 6, 3, 24, 40) and batch["articulation"].shape == (2, 3, 0)


def test_adapter_rigs_give_the_ring_contexts(kitti_dir, ddad_dir, nusc_dir):
    from articu_ops.contexts import Kind, build_context_graph
    from articu_ops.rig import load_rig
    from train.data.adapters.ddad import DDAD
    from train.data.adapters.nuscenes import NuScenes
    car = build_context_graph(load_rig("car_6cam"))
    ring_pairs = car.pairs(Kind.WV_SPATIAL)
    assert len(ring_pairs) == 6 and not car.pairs(Kind.CV_SPATIAL)
    assert build_context_graph(DDAD(ddad_dir).rig).pairs(Kind.WV_SPATIAL) == ring_pairs
    to_car = dict(zip(NUSC_CAMERAS, load_rig("car_6cam").bodies[0].ring))
    nusc = build_context_graph(NuScenes(nusc_dir, "v1.0-mini").rig).pairs(Kind.WV_SPATIAL)
    assert frozenset(frozenset(to_car[c] for c in p) for p in nusc) == ring_pairs
    mono = build_context_graph(KittiRaw(kitti_dir).rig)
    assert {e.kind for e in mono.edges} == {Kind.TEMPORAL}


def test_ddad_point_format_selects_the_columns(ddad_dir, tmp_path):
    from train.data.adapters.ddad import DDAD
    root = tmp_path / "ddad"
    shutil.copytree(ddad_dir, root)
    scene_file = root / "000000/scene_0f1e2d.json"
    scene = json.loads(scene_file.read_text())
    for d in scene["data"]:
        pc = d["datum"].get("point_cloud")
        if pc:
            pc["point_format"] = ["INTENSITY", "Z", "X", "Y"]
            a = np.load(root / "000000" / pc["filename"])["data"]
            np.savez_compressed(root / "000000" / pc["filename"], data=a[:, [3, 2, 0, 1]])
    scene_file.write_text(json.dumps(scene))
    assert torch.equal(DDAD(root)[0]["depth_lidar"], DDAD(ddad_dir)[0]["depth_lidar"])
    for d in scene["data"]:
        if "point_cloud" in d["datum"]:
            d["datum"]["point_cloud"]["point_format"] = ["X", "Y", "INTENSITY"]
    scene_file.write_text(json.dumps(scene))
    with pytest.raises(DatasetError, match=r"scene_0f1e2d.json sample 0: LiDAR point_format .* lacks X, Y or Z"):
        DDAD(root)
