"""Data guards: the generator never damages a dataset it refuses; each corruption a user can
make of a dataset gives an error naming the file and what was expected; NaN LiDAR points are
dropped with a count (readers and ICP); evaluation refuses a NaN model or missing ground truth;
``python -m train.data.check`` reports every problem of a dataset at once."""
import json
import shutil

import numpy as np
import pytest
import torch

import articu_ops
from articu_ops.synthetic import lidar_sweep, street_scene
from train.data import format as fmt
from train.data.adapters.base import read_float32_points
from train.data.check import check_dataset, main as check_main
from train.data.format import DatasetError
from train.data.generate import GeneratorConfig, generate, main as generate_main
from train.data.loader import RigDataset

H, W = 16, 24
CFG = GeneratorConfig(height=H, width=W, lidar_azimuth_steps=64, movers=1)
ARGS = ["--sequences", "2", "--frames", "3", "--height", str(H), "--width", str(W), "--lidar-azimuth-steps", "64",
        "--movers", "1", "--quiet", "--threads", "1"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("guards") / "ds"
    assert generate(root, 2, 3, CFG, progress=False) == {"written": 6, "skipped": 0}
    return root


@pytest.fixture
def copy(tmp_path, dataset):
    root = tmp_path / "ds"
    shutil.copytree(dataset, root)
    return root


def _tree(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _edit_frame(root, seq, k, **fields):
    path = root / seq / fmt.frame_name(k) / fmt.FRAME_JSON
    meta = json.loads(path.read_text())
    meta.update(fields)
    path.write_text(json.dumps(meta))
    return path


# ---------------------------------------------------------------- generator

def test_refused_or_invalid_rerun_leaves_the_dataset_untouched(copy, capsys):
    before = _tree(copy)
    assert generate_main(["--out", str(copy)] + ARGS[:2] + ["--frames", "4"] + ARGS[4:]) == 2
    assert "other parameters" in capsys.readouterr().err
    for bad, expected in ((["--fps", "0"], "'fps' must be a finite number > 0, got 0.0"),
                          (["--movers", "-1"], "'movers' must be an integer >= 0, got -1"),
                          (["--sequences", "3", "--speed", "nan"], "'speed' must be a finite number > 0")):
        assert generate_main(["--out", str(copy)] + ARGS + bad) == 2
        assert expected in capsys.readouterr().err
    assert _tree(copy) == before
    # The corrected command still resumes (nothing to do).
    assert generate_main(["--out", str(copy)] + ARGS) == 0
    assert _tree(copy) == before


def test_invalid_settings_create_nothing(tmp_path):
    with pytest.raises(ValueError, match="'fps' must be a finite number > 0.*'movers' must be an integer >= 0"):
        generate(tmp_path / "new", 1, 2, GeneratorConfig(fps=0.0, movers=-1))
    assert not (tmp_path / "new").exists()


def test_incomplete_frame_folder_is_written_again(copy, dataset):
    frame = copy / "seq_0001" / "000001"
    (frame / fmt.FRAME_JSON).unlink()
    (frame / "C0.png").unlink()                       # an interrupted copy
    assert generate(copy, 2, 3, CFG, progress=False) == {"written": 1, "skipped": 5}
    assert _tree(copy) == _tree(dataset)


def test_interrupted_first_run_has_no_listing_until_complete(tmp_path):
    root = tmp_path / "ds"
    generate(root, 1, 3, CFG, progress=False, stop_after=2)
    assert not (root / fmt.DATASET_JSON).exists()
    with pytest.raises(DatasetError, match=r"dataset\.json: missing file"):
        RigDataset(root)
    rep = check_dataset(root)
    assert any("no dataset.json lists them" in e for e in rep.errors)


# ---------------------------------------------------------------- loader

@pytest.mark.parametrize("value, expected", [
    ([float("nan")], "'articulation' must be finite"),
    ([30.0], "'articulation' \\[30.0\\] is beyond \\+-1.5708 rad .* \\(degrees given\\?\\)"),
    ([0.1, 0.2], "'articulation' must list 1 angle"),
])
def test_bad_articulation_is_named(copy, value, expected):
    path = _edit_frame(copy, "seq_0000", 1, articulation=value)
    with pytest.raises(DatasetError, match=f"{path.parent.name}.frame\\.json: {expected}"):
        RigDataset(copy)[0]


def test_non_rigid_pose_is_named(copy):
    meta = json.loads((copy / "seq_0000" / "000001" / fmt.FRAME_JSON).read_text())
    T = meta["world_T_body"]["rear"]
    T[0][0] *= 1.1
    _edit_frame(copy, "seq_0000", 1, world_T_body=meta["world_T_body"])
    with pytest.raises(DatasetError, match=r"000001.frame\.json: 'world_T_body.rear' must be a rigid transform"):
        RigDataset(copy)[0]


def test_image_of_another_size_is_named(copy):
    from PIL import Image
    p = copy / "seq_0000" / "000002" / "C7.png"
    Image.new("RGB", (W + 2, H)).save(p)
    with pytest.raises(DatasetError, match=rf"000002.C7\.png: image is {H}x{W + 2} \(HxW\), expected {H}x{W}"):
        RigDataset(copy)[0]


def test_bad_prior_max_is_named(copy):
    meta = json.loads((copy / "seq_0000" / "000000" / fmt.FRAME_JSON).read_text())
    meta["cameras"]["C2"]["prior_max"] = float("nan")
    _edit_frame(copy, "seq_0000", 0, cameras=meta["cameras"])
    with pytest.raises(DatasetError, match=r"cameras\.C2\.prior_max must be a finite number > 0, got nan"):
        RigDataset(copy)[0]


# ---------------------------------------------------------------- LiDAR and ICP

def test_lidar_readers_drop_nan_points_with_a_count(tmp_path):
    pts = np.arange(30, dtype=np.float32).reshape(10, 3)
    pts[[2, 7], 1] = np.nan
    pts[4, 0] = np.inf
    np.save(tmp_path / "L.npy", np.concatenate([pts, np.ones((10, 1), np.float32)], 1))
    fmt._warned_drop = False
    with pytest.warns(RuntimeWarning, match=r"L\.npy: dropped 3 of 10 LiDAR points"):
        got = fmt.read_lidar(tmp_path / "L.npy")
    keep = [0, 1, 3, 5, 6, 8, 9]
    assert torch.equal(got, torch.from_numpy(pts[keep]))
    assert fmt.DROPPED_POINTS[str(tmp_path / "L.npy")] == 3
    np.concatenate([pts, np.zeros((10, 1), np.float32)], 1).tofile(tmp_path / "v.bin")
    assert torch.equal(read_float32_points(tmp_path / "v.bin", ("x", "y", "z", "r"), "scan"),
                       torch.from_numpy(pts[keep]))
    assert fmt.DROPPED_POINTS[str(tmp_path / "v.bin")] == 3


def test_icp_with_nan_points_equals_icp_of_the_finite_points():
    scene = street_scene(0)
    T = torch.eye(4, dtype=torch.float64)
    T[2, 3] = 2.0
    tgt = lidar_sweep(scene, T, azimuth_steps=512)
    T2 = T.clone()
    T2[0, 3] += 0.3
    src = lidar_sweep(scene, T2, azimuth_steps=512, seed=1)
    g = torch.Generator().manual_seed(0)
    src_nan, tgt_nan = src.clone(), tgt.clone()
    src_nan[torch.randperm(len(src), generator=g)[:40], 0] = float("nan")
    tgt_nan[torch.randperm(len(tgt), generator=g)[:60], 2] = float("inf")
    clean = articu_ops.icp_multiscale(src_nan[torch.isfinite(src_nan).all(1)], tgt_nan[torch.isfinite(tgt_nan).all(1)],
                                      None, (1.0, 0.5, 0.2))
    with pytest.warns(RuntimeWarning, match=r"icp_multiscale: dropped 40 of \d+ source and 60 of \d+ target points"):
        got = articu_ops.icp_multiscale(src_nan, tgt_nan, None, (1.0, 0.5, 0.2))
    assert torch.equal(got.target_T_source, clean.target_T_source) and got.fitness == clean.fitness
    assert clean.fitness > 0.7
    with pytest.warns(RuntimeWarning, match=r"icp_point_to_plane: dropped 40 of"):
        one = articu_ops.icp_point_to_plane(src_nan, tgt_nan, None, 1.0)
    assert one.fitness == articu_ops.icp_point_to_plane(src_nan[torch.isfinite(src_nan).all(1)],
                                                        tgt_nan[torch.isfinite(tgt_nan).all(1)], None, 1.0).fitness


# ---------------------------------------------------------------- evaluation

def test_evaluation_refuses_nan_model_and_missing_ground_truth(copy):
    from train.config import Config
    from train.evaluate import evaluate
    from train.nets import SurroundModel
    ds = RigDataset(copy, sequences=["seq_0001"])
    model = SurroundModel(ds.rig, Config().model, (-1, 1))

    class NoGT(torch.utils.data.Dataset):
        rig = ds.rig

        def __len__(self):
            return len(ds)

        def __getitem__(self, i):
            return dict(ds[i], depth_gt=torch.zeros_like(ds[i]["depth_gt"]))

    with pytest.raises(ValueError, match="no ground-truth depth within 0.1-100.0 m in any of the 1 samples"):
        evaluate(model, NoGT())
    with torch.no_grad():
        next(model.parameters()).view(-1)[0] = float("nan")
    with pytest.raises(ValueError, match="the model has NaN/inf in 1 of"):
        evaluate(model, ds)


# ---------------------------------------------------------------- check

def test_check_reports_every_injected_fault_at_once(copy, dataset, capsys):
    assert check_main([str(dataset)]) == 0
    s0, s1 = copy / "seq_0000", copy / "seq_0001"
    _edit_frame(copy, "seq_0000", 0, articulation=[float("nan")])                       # 1 NaN angle
    meta = json.loads((s0 / "000001" / fmt.FRAME_JSON).read_text())
    meta["world_T_body"]["front"][1][1] = 2.0                                            # 2 non-rigid pose
    _edit_frame(copy, "seq_0000", 1, world_T_body=meta["world_T_body"], timestamp=-1.0)  # 3 timestamps
    (s0 / "000002" / "C5_depth.png").write_bytes(b"\x89PNG\r\n\x1a\n torn")              # 4 corrupt PNG
    shutil.rmtree(s1 / "000002")                                                         # 5 missing frame
    shutil.copytree(s1 / "000001", s1 / "000007")                                        # 6 extra frame
    lid = np.load(s1 / "000000" / "L_f.npy")
    lid[:5] = np.nan
    np.save(s1 / "000000" / "L_f.npy", lid)                                              # warning only
    from PIL import Image
    Image.new("RGB", (W, H + 1)).save(s1 / "000001" / "C0.png")                           # 7 size
    (s1 / "000000" / "L_r.npy").unlink()                                                 # 8 missing sweep
    rep = check_dataset(copy)
    expected = [r"seq_0000/000000/frame\.json: 'articulation' must be finite",
                r"seq_0000/000001/frame\.json: 'world_T_body.front' must be a rigid transform",
                r"seq_0000/000001/frame\.json: 'timestamp' -1.0 is not after",
                r"seq_0000/000002/C5_depth\.png: corrupt or unreadable image",
                r"seq_0001: 1 of 3 frame folder\(s\) missing: 000002",
                r"seq_0001: frame folder\(s\) 000007 beyond n_frames=3",
                rf"seq_0001/000001/C0\.png: image is {H + 1}x{W} \(HxW\), expected {H}x{W}",
                r"seq_0001/000000/L_r\.npy: missing file"]
    import re
    for pattern in expected:
        assert sum(bool(re.search(pattern, e)) for e in rep.errors) == 1, (pattern, rep.errors)
    assert len(rep.errors) == len(expected), rep.errors
    assert [w for w in rep.warnings if "L_f.npy: 5 of" in w]
    assert check_main([str(copy)]) == 1
    out = capsys.readouterr().out
    assert f"{len(expected)} problem(s)" in out and out.count("error: ") == len(expected)
