"""train.predict: metric depth, normals and fused point clouds of a rig from a checkpoint or any depth model."""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from model_fixtures import generate, write_checkpoint
from train import predict as P
from train.data.format import DatasetError


@pytest.fixture(scope="module")
def articulated(tmp_path_factory):
    """23 frames at 20 m/s: the last ones turn with the rear body articulated by ~0.2-0.6 rad."""
    return generate(tmp_path_factory.mktemp("ds") / "ds", frames=23, speed=20.0)


def gt_depth_model(images, K, frame):
    """A stub 'network' that returns the frame's stored ground-truth depth."""
    scale = 256.0
    out = []
    for c in frame.images:
        name = c.stem
        arr = np.array(Image.open(frame.folder / frame.meta["cameras"][name]["depth"])).astype(np.float64) / scale
        out.append(torch.from_numpy(arr).float()[None])
    return torch.stack(out)


def reference_points(root: Path, key: str):
    """The frame's points from its own depth PNGs, the rig file and the ground-truth world poses
    (no articulation model), in the front body's LiDAR frame, camera by camera, row-major."""
    rig = json.loads((root / "rig.json").read_text())
    fdir = root / key
    meta = json.loads((fdir / "frame.json").read_text())
    W_T = {b: np.array(v, dtype=np.float64) for b, v in meta["world_T_body"].items()}
    front = rig["bodies"][0]["name"]
    pts, cols = [], []
    for cam in rig["cameras"]:
        d = np.array(Image.open(fdir / meta["cameras"][cam["name"]]["depth"])).astype(np.float64) / 256.0
        img = np.array(Image.open(fdir / meta["cameras"][cam["name"]]["image"]))
        H, W = d.shape
        K = np.array(cam["K"], dtype=np.float64)
        sx, sy = W / cam["image_size"]["width"], H / cam["image_size"]["height"]
        fx, fy, cx, cy = K[0, 0] * sx, K[1, 1] * sy, (K[0, 2] + 0.5) * sx - 0.5, (K[1, 2] + 0.5) * sy - 0.5
        v, u = np.nonzero(d > 0)
        z = d[v, u]
        Pc = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z, np.ones_like(z)], 1)
        T = np.linalg.inv(W_T[front]) @ W_T[cam["body"]] @ np.array(cam["E"], dtype=np.float64)
        pts.append((Pc @ T.T)[:, :3])
        cols.append(img[v, u])
    return np.concatenate(pts), np.concatenate(cols)


def test_ground_truth_depth_reproduces_the_scene_points(articulated, tmp_path):
    out = tmp_path / "pred"
    s = P.predict(articulated, out, model=gt_depth_model, device="cpu", max_depth=1e4, progress=False)
    assert len(s["frames"]) == 23
    angles = {}
    for key in s["frames"]:
        angles[key] = json.loads((articulated / key / "frame.json").read_text())["articulation"][0]
    turned = [k for k, a in angles.items() if abs(a) > 0.2]
    assert len(turned) >= 2, angles          # the test must exercise the articulation
    for key in ["seq_0000/000000"] + turned:
        ref, ref_c = reference_points(articulated, key)
        pts, col = P.read_ply(out / key / "points.ply")
        assert pts.shape == ref.shape and pts.shape[0] > 1000
        assert np.abs(pts - ref).max() < 1e-3, key            # within a millimetre
        assert np.array_equal(col, ref_c)
        depth = np.load(out / key / "C3_depth.npy")
        gt = np.array(Image.open(articulated / key / "C3_depth.png")).astype(np.float64) / 256.0
        assert depth.dtype == np.float32 and np.allclose(depth, gt, atol=1e-5)
        mm = np.array(Image.open(out / key / "C3_depth.png"))
        assert mm.dtype == np.uint16 and np.array_equal(mm, np.where(gt * 1000 < 65535.5, np.round(gt * 1000), 0))


def test_ply_is_read_by_open3d(articulated, tmp_path):
    o3d = pytest.importorskip("open3d")
    out = tmp_path / "pred"
    P.predict(articulated, out, model=gt_depth_model, device="cpu", progress=False)
    pts, col = P.read_ply(out / "seq_0000/000021/points.ply")
    pc = o3d.io.read_point_cloud(str(out / "seq_0000/000021/points.ply"))
    assert np.allclose(np.asarray(pc.points), pts, atol=1e-6)
    assert np.allclose(np.asarray(pc.colors), col / 255.0, atol=1e-6)
    # max_depth (100 m z-depth by default) bounds the cloud: the reference restricted the same way.
    ref, _ = reference_points(articulated, "seq_0000/000021")
    gt = np.concatenate([np.array(Image.open(articulated / "seq_0000/000021" / f"C{i}_depth.png")).ravel() / 256.0
                         for i in range(10)])
    assert (gt > 100).any() and pts.shape[0] == ((gt > 0) & (gt <= 100)).sum() < ref.shape[0]


def test_rerun_is_idempotent_and_resumes(articulated, tmp_path):
    out = tmp_path / "pred"
    P.predict(articulated, out, model=gt_depth_model, device="cpu", progress=False)
    files = sorted(p for p in out.rglob("*") if p.is_file())
    first = {p: p.read_bytes() for p in files}
    calls = []

    def counting(images, K, frame):
        calls.append(frame.key)
        return gt_depth_model(images, K, frame)

    P.predict(articulated, out, model=counting, device="cpu", progress=False)
    assert calls == []                                            # every frame complete: kept
    # A killed run: one frame lost its cloud and a temporary lies around.
    (out / "seq_0000/000005/points.ply").unlink()
    (out / "seq_0000/000005/C1_depth.npy").write_bytes(b"half")   # overwritten, not trusted
    (out / "seq_0000/000005/points.ply").with_name(".points.ply.tmp-99999.ply").write_bytes(b"x")
    P.predict(articulated, out, model=counting, device="cpu", progress=False)
    assert calls == ["seq_0000/000005"]
    after = sorted(p for p in out.rglob("*") if p.is_file())
    assert after == files
    assert all(first[p] == p.read_bytes() for p in files)      # the same bytes as the uninterrupted run
    # Other settings into the same folder are refused, not mixed.
    with pytest.raises(ValueError, match=r"predict.json: the output folder holds a prediction with other settings "
                                         r"\(max_depth: 100.0 here, 50.0 now\)"):
        P.predict(articulated, out, model=counting, device="cpu", max_depth=50.0, progress=False)


def image_folder(root: Path, cams, frames=("a", "b"), size=(24, 40), seed=0):
    g = np.random.default_rng(seed)
    for c in cams:
        (root / c).mkdir(parents=True)
        for f in frames:
            Image.fromarray(g.integers(0, 255, (*size, 3), dtype=np.uint8)).save(root / c / f"{f}.png")
    return root


CAMS10 = [f"C{i}" for i in range(10)]


def const_depth(images, K, frame):
    return torch.full((images.shape[0], 1, *images.shape[-2:]), 7.5)


def test_image_folder_with_articulation_file(tmp_path):
    from articu_ops.rig import load_rig
    from articu_ops.poses import body_poses
    rig = load_rig("articulated_10cam")
    root = image_folder(tmp_path / "in", CAMS10)
    (root / "articulation.json").write_text(json.dumps({"a": [0.3], "b": [-0.2]}))
    out = tmp_path / "out"
    P.predict(root, out, model=const_depth, rig=rig, height=24, width=40, device="cpu", progress=False)
    pts, _ = P.read_ply(out / "a/points.ply")
    assert pts.shape[0] == 10 * 24 * 40
    # Camera C0 (rear body) centre pixel ray at 7.5 m, placed through the 0.3 rad articulation.
    K = rig.intrinsics(24, 40)[0]
    T = body_poses(rig, torch.tensor([[0.3]], dtype=torch.float64))[0, 1] @ rig.E()[0]
    ray = torch.linalg.inv(K) @ torch.tensor([5.0, 3.0, 1.0], dtype=torch.float64) * 7.5
    want = (T[:3, :3] @ ray + T[:3, 3]).numpy()
    assert np.abs(pts[3 * 40 + 5] - want).max() < 1e-4


def test_checkpoint_cli_writes_every_output_and_video(tmp_path, capsys):
    pytest.importorskip("cv2")
    ckpt = write_checkpoint(tmp_path / "run", "car_6cam", 32, 64)
    from articu_ops.rig import load_rig
    cams = list(load_rig("car_6cam").camera_names)
    root = image_folder(tmp_path / "in", cams, frames=("000000", "000001"), size=(48, 96))
    out = tmp_path / "out"
    assert P.main(["--checkpoint", str(ckpt), "--input", str(root), "--out", str(out), "--video", "--device", "auto",
                   "--quiet"]) == 0
    for f in ("000000", "000001"):
        for name in P.frame_outputs(load_rig("car_6cam")):
            assert (out / f / name).is_file(), name
        d = np.load(out / f / f"{cams[0]}_depth.npy")
        assert d.shape == (32, 64) and np.isfinite(d).all() and (d > 0).all()
        assert np.array(Image.open(out / f / f"{cams[0]}_normals.png")).shape == (32, 64, 3)
    import cv2
    cap = cv2.VideoCapture(str(out / "mosaic.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 2 and int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == 3 * 64
    summary = json.loads((out / "predict.json").read_text())
    assert summary["frames"] == ["000000", "000001"] and summary["rig"] == "car_6cam" and summary["height"] == 32
    assert not [p for p in out.rglob(".*tmp*")]


# ---------------------------------------------------------------- bad input

def assert_nothing_written(out: Path):
    assert not out.exists() or not [p for p in out.rglob("*") if p.is_file()]


def test_missing_camera_folder(tmp_path):
    from articu_ops.rig import load_rig
    root = image_folder(tmp_path / "in", CAMS10[:9])
    with pytest.raises(DatasetError, match=r"in/C9: missing camera folder .*C0, C1"):
        P.predict(root, tmp_path / "out", model=const_depth, rig=load_rig("articulated_10cam"), progress=False)
    assert_nothing_written(tmp_path / "out")


def test_missing_image_of_one_camera(tmp_path):
    from articu_ops.rig import load_rig
    root = image_folder(tmp_path / "in", CAMS10)
    (root / "C4" / "b.png").unlink()
    with pytest.raises(DatasetError, match=r"C4/b.png: missing image of frame 'b' for camera 'C4'"):
        P.predict(root, tmp_path / "out", model=const_depth, rig=load_rig("articulated_10cam"), progress=False)
    assert_nothing_written(tmp_path / "out")


def test_mixed_image_sizes(tmp_path):
    from articu_ops.rig import load_rig
    root = image_folder(tmp_path / "in", CAMS10)
    Image.fromarray(np.zeros((30, 40, 3), np.uint8)).save(root / "C7" / "b.png")
    with pytest.raises(DatasetError, match=r"C7/b.png: image is 40x30 \(WxH\), expected 40x24"):
        P.predict(root, tmp_path / "out", model=const_depth, rig=load_rig("articulated_10cam"), progress=False)
    assert_nothing_written(tmp_path / "out")


def test_unreadable_image(tmp_path):
    from articu_ops.rig import load_rig
    root = image_folder(tmp_path / "in", CAMS10)
    (root / "C2" / "a.png").write_bytes(b"not a png at all")
    with pytest.raises(DatasetError, match=r"C2/a.png: corrupt or unreadable image .*expected an 8-bit RGB PNG or JPEG"):
        P.predict(root, tmp_path / "out", model=const_depth, rig=load_rig("articulated_10cam"), progress=False)
    assert_nothing_written(tmp_path / "out")


def test_checkpoint_of_another_rig(articulated, tmp_path, capsys):
    ckpt = write_checkpoint(tmp_path / "run", "car_6cam", 32, 64)
    with pytest.raises(ValueError, match=r"checkpoint of rig 'car_6cam' .* data is of rig 'articulated_10cam'"):
        P.predict(articulated, tmp_path / "out", checkpoint=ckpt, device="cpu", progress=False)
    assert_nothing_written(tmp_path / "out")
    assert P.main(["--checkpoint", str(ckpt), "--input", str(articulated), "--out", str(tmp_path / "o2")]) == 2
    assert "checkpoint of rig 'car_6cam'" in capsys.readouterr().err


def test_incomplete_dataset_frame(articulated, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(articulated, ds)
    (ds / "seq_0000/000004/frame.json").unlink()
    with pytest.raises(DatasetError, match=r"000004: frame folder missing or incomplete"):
        P.predict(ds, tmp_path / "out", model=gt_depth_model, progress=False)
    assert_nothing_written(tmp_path / "out")


# ---------------------------------------------------------------- evaluation from a checkpoint

def test_evaluate_rebuilds_the_checkpoints_rig_saves_depth_and_shows_progress(tmp_path, capsys):
    from train import evaluate as E
    from train.checkpoint import load_model
    from train.data.loader import RigDataset
    ds_root = generate(tmp_path / "car", frames=3, sequences=2, rig="car_6cam")
    # Trained on a six-camera rig while data.rig still names the default ten-camera one
    # (as with --dataset-factory): the model must come from the stored rig.
    ckpt = write_checkpoint(tmp_path / "run", "car_6cam", 24, 40, config_rig="articulated_10cam")
    out = tmp_path / "eval"
    E.main(["--checkpoint", str(ckpt), "--set", f"data.root={ds_root}", "--out", str(out), "--save-depth"])
    err = capsys.readouterr().err
    assert "1/1 samples" in err                                        # progress bar
    res = json.loads((out / "metrics.json").read_text())
    assert set(res["metric"]) == {"CAMERA_01", "CAMERA_05", "CAMERA_06", "CAMERA_07", "CAMERA_08", "CAMERA_09", "mean"}
    model, _ = load_model(str(ckpt))
    sample = RigDataset(ds_root, 24, 40, sequences=["seq_0001"])[0]
    with torch.no_grad():
        net = model.eval().depth_net
        want = net.depth(net(sample["images"][1])[0], sample["K"], 40)
    for c, name in enumerate(model.rig.camera_names):
        got = np.load(out / "depth" / "000000" / f"{name}_depth.npy")
        assert np.allclose(got, want[c, 0].numpy(), rtol=1e-5, atol=1e-5)
        mm = np.array(Image.open(out / "depth" / "000000" / f"{name}_depth.png"))
        assert np.array_equal(mm, P.depth_mm(want[c, 0]))


def test_old_checkpoint_without_rig_loads_with_a_warning(tmp_path):
    from train.checkpoint import load_model
    ckpt = write_checkpoint(tmp_path / "run", "articulated_10cam", 24, 40, with_rig=False)
    with pytest.warns(UserWarning, match="no rig definition .* data.rig='articulated_10cam'"):
        model, cfg = load_model(str(ckpt))
    assert model.rig.n_cams == 10


def test_evaluate_refuses_a_checkpoint_of_another_rig(tmp_path):
    from train import evaluate as E
    ds_root = generate(tmp_path / "car", frames=3, sequences=2, rig="car_6cam")
    ckpt = write_checkpoint(tmp_path / "run", "articulated_10cam", 24, 40)
    with pytest.raises(ValueError, match=r"checkpoint of rig 'articulated_10cam' .*data is of rig"):
        E.main(["--checkpoint", str(ckpt), "--set", f"data.root={ds_root}", "--out", str(tmp_path / "e"), "--quiet"])
    assert not (tmp_path / "e").exists()


# ---------------------------------------------------------------- presets

def test_presets_hold_the_papers_and_the_datasets_settings():
    import importlib
    from train.config import Config
    from train.configs import apply_preset, config_or_preset, preset_names
    assert {"paper_synthetic", "ddad", "nuscenes", "kitti"} <= set(preset_names())
    cfg = Config()
    assert apply_preset(cfg, "paper_synthetic") is None
    t = cfg.train
    assert (cfg.data.height, cfg.data.width, cfg.data.rig) == (384, 640, "articulated_10cam")
    assert (t.lr, t.betas, t.epochs, t.batch_size, t.lr_step, t.lr_gamma, t.lr_step_unit) == \
        (1e-4, (0.9, 0.999), 20, 1, 15, 0.1, "epoch")
    assert cfg.objective.taus == (-1, 1) and cfg.model.layers == 18
    want = {"ddad": ((384, 640), 100.0, False), "nuscenes": ((352, 640), 80.0, False), "kitti": ((192, 640), 80.0, True)}
    for name, (size, cap, median) in want.items():
        cfg = Config()
        factory = apply_preset(cfg, name)
        mod, fn = factory.split(":")
        assert callable(getattr(importlib.import_module(mod), fn))
        assert (cfg.data.height, cfg.data.width) == size and cfg.eval.max_depth == cap
        assert cfg.eval.median_scaling == median and cfg.eval.gt == "lidar"
    # --config NAME is a preset when no such file exists; --preset applies after it.
    cfg, presets = config_or_preset("kitti", "ddad")
    assert presets == ["kitti", "ddad"]
    with pytest.raises(KeyError, match=r"unknown preset 'nope' .*paper_synthetic"):
        apply_preset(Config(), "nope")
    with pytest.raises(FileNotFoundError, match=r"--config 'nope.json': no such file and no preset"):
        config_or_preset("nope.json")


def test_train_cli_with_a_preset_stores_the_rig_and_the_presets_settings(tmp_path, monkeypatch):
    from train import train as T
    monkeypatch.setenv("ARTICU_FAKE_SAMPLES", "1")
    T.main(["--config", "paper_synthetic", "--out", str(tmp_path / "run"), "--dataset-factory",
            "train_fixtures:make_dataset", "--set", "data.height=24", "--set", "data.width=40",
            "--set", "train.max_steps=1", "--set", "train.image_every=0", "--set", "train.threads=2",
            "--set", "train.device=cpu"])
    state = torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=False)
    assert state["rig"]["name"] == "articulated_10cam" and len(state["rig"]["cameras"]) == 10
    assert state["config"]["train"]["lr_step"] == 15 and state["config"]["train"]["epochs"] == 20
    assert (state["config"]["data"]["height"], state["config"]["data"]["width"]) == (24, 40)   # --set after the preset
