"""Synthetic dataset on disk: generator (resumable, atomic), format reader errors, and the
RigDataset loader against the in-memory renders and the poses in the frame files."""
import json
import math
import shutil

import pytest
import torch
from torch.utils.data import DataLoader

from articu_ops.poses import rigid_inverse
from train.data import format as fmt
from train.data.format import DatasetError
from train.data.generate import GeneratorConfig, generate, main, render_sequence_frame, setup_sequence
from train.data.loader import ColourAugment, RigDataset
from train.data.prior import simulate_prior

H, W, FRAMES = 48, 80, 4
CFG = GeneratorConfig(height=H, width=W, lidar_azimuth_steps=512, movers=2, seed=5)
SPEC = {  # SAMPLE_SPEC.md: key -> (shape with S slots, N cams, dtype)
    "images": ((3, 10, 3, H, W), torch.float32), "images_aug": ((3, 10, 3, H, W), torch.float32),
    "K": ((10, 3, 3), torch.float32), "E": ((10, 4, 4), torch.float32),
    "ref_T_body": ((3, 2, 4, 4), torch.float32), "articulation": ((3, 1), torch.float32),
    "gt_body_motion": ((2, 2, 4, 4), torch.float32), "mask": ((3, 10, 1, H, W), torch.float32),
    "prior": ((3, 10, 1, H, W), torch.float32), "depth_gt": ((10, 1, H, W), torch.float32),
    "depth_lidar": ((10, 1, H, W), torch.float32), "dynamic": ((10, 1, H, W), torch.float32),
    "camera_height": ((10,), torch.float32), "index": ((), torch.int64),
}


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    stats = generate(root, 1, FRAMES, CFG, progress=False)
    assert stats == {"written": FRAMES, "skipped": 0}
    return root


def test_sample_matches_spec_and_renders(dataset_dir):
    ds = RigDataset(dataset_dir)
    assert len(ds) == FRAMES - 2 and (ds.height, ds.width) == (H, W) and ds.taus == (-1, 1)
    s = ds[1]  # target frame t = 2
    for key, (shape, dtype) in SPEC.items():
        assert tuple(s[key].shape) == shape and s[key].dtype == dtype, key
    # Images and depth equal a fresh render of the same frames (8-bit / 1/256 m quantisation).
    setup = setup_sequence(CFG, 0, FRAMES)
    for slot, k in enumerate((1, 2, 3)):
        fresh = render_sequence_frame(CFG, setup, 0, k)
        assert (s["images"][slot] - fresh["image"]).abs().max() <= 0.5 / 255 + 1e-6
        if k == 2:
            d = fresh["depth"]
            ok = (d > 0) & (d < 250)
            assert ((s["depth_gt"] - d).abs()[ok]).max() <= 0.5 / fmt.DEPTH_SCALE + 1e-4
            assert (s["depth_gt"][~ok] == 0).all()
            assert torch.equal(s["dynamic"] > 0, fresh["label"] == 3)
    # Poses: ref_T_body from the stored angle agrees with the world poses of the frame files.
    for slot, k in enumerate((1, 2, 3)):
        meta = json.loads((dataset_dir / "seq_0000" / fmt.frame_name(k) / "frame.json").read_text())
        Wf, Wr = (torch.tensor(meta["world_T_body"][b], dtype=torch.float64) for b in ("front", "rear"))
        torch.testing.assert_close(s["ref_T_body"][slot, 1].double(), rigid_inverse(Wf) @ Wr, atol=1e-5, rtol=0)
        assert abs(float(s["articulation"][slot, 0]) - meta["articulation"][0]) < 1e-6
        if k != 2:
            tau = k - 2
            meta_t = json.loads((dataset_dir / "seq_0000" / fmt.frame_name(2) / "frame.json").read_text())
            Wf_t = torch.tensor(meta_t["world_T_body"]["front"], dtype=torch.float64)
            torch.testing.assert_close(s["gt_body_motion"][ds.taus.index(tau), 0].double(), rigid_inverse(Wf) @ Wf_t,
                                       atol=1e-5, rtol=0)
    torch.testing.assert_close(s["K"].double(), ds.rig.intrinsics(H, W))
    assert s["camera_height"].eq(1.6).all()
    # LiDAR depth: sparse, agrees with the dense depth where both see the same surface.
    lid, dense = s["depth_lidar"], s["depth_gt"]
    both = (lid > 0) & (dense > 0)
    assert 0.01 < (lid > 0).float().mean() < 0.95  # at 48x80 a 32-beam sweep covers much of the image
    rel = ((lid - dense).abs() / dense)[both]
    assert (rel < 0.05).float().mean() > 0.6
    assert torch.equal(s["images_aug"], s["images"])


def test_resized_loader_rescales_intrinsics(dataset_dir):
    ds = RigDataset(dataset_dir, height=24, width=40)
    s = ds[0]
    torch.testing.assert_close(s["K"].double(), ds.rig.intrinsics(24, 40), atol=1e-5, rtol=0)
    full = RigDataset(dataset_dir)[0]
    K_full, K_half = full["K"][0].double(), s["K"][0].double()
    # Pixel centres: u' = (u + 0.5) / 2 - 0.5.
    assert abs(float(K_half[0, 2]) - ((float(K_full[0, 2]) + 0.5) / 2 - 0.5)) < 1e-5
    assert s["images"].shape[-2:] == (24, 40) and s["depth_lidar"].shape[-2:] == (24, 40)
    torch.testing.assert_close(s["images"].mean(), full["images"].mean(), atol=0.01, rtol=0)


def test_masks_from_labels_and_boxes_agree_and_icp_pose(dataset_dir):
    a = RigDataset(dataset_dir)[1]
    b = RigDataset(dataset_dir, mask_source="boxes", pose_source="icp")[1]
    occluded_a, occluded_b = a["mask"] == 0, b["mask"] == 0
    union = (occluded_a | occluded_b).sum()
    if union > 0:
        assert (occluded_a & occluded_b).sum() / union > 0.9
    # ICP of the two sweeps recovers the joint pose.
    err_t = (a["ref_T_body"][:, 1, :3, 3] - b["ref_T_body"][:, 1, :3, 3]).norm(dim=-1).max()
    assert err_t < 0.05
    assert (a["articulation"] - b["articulation"]).abs().max() < math.radians(0.5)


def test_colour_augmentation_only_on_network_input(dataset_dir):
    ds = RigDataset(dataset_dir, augment=ColourAugment(p=1.0), seed=1)
    s, plain = ds[0], RigDataset(dataset_dir)[0]
    assert torch.equal(s["images"], plain["images"])
    assert (s["images_aug"] - s["images"]).abs().mean() > 1e-3
    assert s["images_aug"].min() >= 0 and s["images_aug"].max() <= 1
    assert torch.equal(ds[0]["images_aug"], s["images_aug"])  # reproducible per index


def test_dataloader_with_workers(dataset_dir):
    loader = DataLoader(RigDataset(dataset_dir), batch_size=2, num_workers=2)
    batch = next(iter(loader))
    assert batch["images"].shape == (2, 3, 10, 3, H, W) and batch["index"].tolist() == [0, 1]


def test_prior_is_affine_inverse_depth_with_structured_error():
    depth = torch.linspace(2, 40, 64)[None, None, :, None].expand(3, 1, 64, 96).clone()
    depth[:, :, :8] = 0  # sky
    prior, scale, shift = simulate_prior(depth, generator=torch.Generator().manual_seed(0))
    assert not torch.allclose(scale, scale[0].expand(3))  # unknown per image
    inv = 1 / depth[:, :, 8:]
    recovered = (prior[:, :, 8:] - shift[:, None, None, None]) / scale[:, None, None, None]
    rel = (recovered - inv).abs() / inv
    assert 0.005 < rel.median() < 0.25  # close to 1/depth, but not exact
    assert (prior[:, :, :4] - shift[:, None, None, None]).abs().max() < 1e-3  # sky: zero inverse depth


def test_generator_resumes_without_rewriting(tmp_path, dataset_dir):
    out = tmp_path / "ds"
    assert generate(out, 1, FRAMES, CFG, progress=False, stop_after=2) == {"written": 2, "skipped": 0}
    seq = out / "seq_0000"
    assert sorted(p.name for p in seq.iterdir() if p.is_dir()) == ["000000", "000001"]
    stale = seq / ".tmp-000002-12345"  # an interrupted frame
    stale.mkdir()
    (stale / "C0.png").write_bytes(b"half")
    before = (seq / "000000" / "C0.png").stat().st_mtime_ns
    with pytest.raises(DatasetError, match="dataset.json: missing"):   # written last, once complete
        RigDataset(out)
    assert main(["--out", str(out), "--sequences", "1", "--frames", str(FRAMES), "--height", str(H), "--width", str(W),
                 "--lidar-azimuth-steps", "512", "--movers", "2", "--seed", "5", "--quiet", "--threads", "1"]) == 0
    assert not stale.exists()
    assert (seq / "000000" / "C0.png").stat().st_mtime_ns == before
    # Resumed frames are the frames of an uninterrupted run.
    for k in range(FRAMES):
        for name in ("C4.png", "C4_depth.png", "L_r.npy", "frame.json"):
            a = (seq / fmt.frame_name(k) / name).read_bytes()
            b = (dataset_dir / "seq_0000" / fmt.frame_name(k) / name).read_bytes()
            assert a == b, (k, name)
    assert generate(out, 1, FRAMES, CFG, progress=False) == {"written": 0, "skipped": FRAMES}
    with pytest.raises(ValueError, match="other parameters"):
        generate(out, 1, FRAMES + 1, CFG, progress=False)


def test_missing_and_corrupt_files_are_named(tmp_path, dataset_dir):
    root = tmp_path / "copy"
    shutil.copytree(dataset_dir, root)
    frame = root / "seq_0000" / "000002"
    (frame / "C3.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(DatasetError, match=r"000002.C3\.png"):
        RigDataset(root)[1]
    shutil.copy(dataset_dir / "seq_0000" / "000002" / "C3.png", frame / "C3.png")
    (frame / "L_f.npy").unlink()
    with pytest.raises(DatasetError, match=r"L_f\.npy: missing"):
        RigDataset(root)[1]
    (frame / "frame.json").write_text("{not json")
    with pytest.raises(DatasetError, match=r"frame\.json: corrupt JSON"):
        RigDataset(root)[1]
    (root / "rig.json").unlink()
    with pytest.raises(DatasetError, match=r"rig\.json: missing"):
        RigDataset(root)


def test_one_body_car_rig(tmp_path):
    cfg = GeneratorConfig(rig="car_6cam", height=H, width=W, lidar_azimuth_steps=256, movers=1)
    generate(tmp_path, 1, 3, cfg, progress=False)
    s = RigDataset(tmp_path)[0]
    assert s["images"].shape == (3, 6, 3, H, W) and s["ref_T_body"].shape == (3, 1, 4, 4)
    assert s["articulation"].shape == (3, 0) and s["gt_body_motion"].shape == (2, 1, 4, 4)
    torch.testing.assert_close(s["ref_T_body"][:, 0], torch.eye(4).expand(3, 4, 4))


def test_training_samples_leave_out_the_evaluation_targets(dataset_dir, tmp_path):
    full, train = RigDataset(dataset_dir)[1], RigDataset(dataset_dir, targets=False)[1]
    targets = {"depth_gt", "depth_lidar", "dynamic"}
    assert set(full) - set(train) == targets and set(train) <= set(full)
    for k in train:
        assert torch.equal(train[k], full[k]), k
    # The driver's training split reads no targets; its evaluation split (and an explicit ask) does.
    from train.config import Config
    from train.datasets import rig_dataset
    root = tmp_path / "two"
    root.mkdir()
    generate(root, 2, FRAMES, CFG, progress=False)
    cfg = Config()
    cfg.data.root, cfg.data.height, cfg.data.width = str(root), H, W
    train_sample = rig_dataset(cfg, "train")[0]
    assert not targets & set(train_sample) and train_sample["images"].dtype == torch.uint8   # compact
    for sample in (rig_dataset(cfg, "val")[0], rig_dataset(cfg, "train", training=False)[0]):
        assert targets <= set(sample) and sample["images"].dtype == torch.float32


def test_data_bench_measures_the_parts_and_the_loader(dataset_dir, tmp_path):
    from train.experiments.data_bench import main as bench
    bench(["--data", str(dataset_dir), "--batch", "1", "--workers", "0,1", "--batches", "2", "--parts-samples", "2",
           "--val-sequences", "0", "--step-seconds", "0.5", "--out", str(tmp_path)])
    r = json.loads((tmp_path / "data_bench.json").read_text())
    parts = r["parts_ms"]
    compact, f32, full = parts["training (compact)"], parts["training, float32"], parts["with evaluation targets"]
    # Every PNG kind is read; the training samples skip the depth PNGs and the LiDAR projection,
    # the compact ones the jitter's pixel work too.
    assert compact["image png"] > 0 and compact["prior png"] > 0 and compact["augment"] == 0
    assert f32["depth png"] == 0 and f32["lidar projection"] == 0 and f32["augment"] > 0
    assert full["depth png"] > 0 and full["lidar projection"] > 0
    for p in parts.values():
        assert sum(v for k, v in p.items() if k not in ("total", "json")) <= p["total"] * 1.05
    assert [(x["samples"], x["workers"]) for x in r["loader"]] == [
        ("compact", 0), ("compact", 1), ("float32", 1), ("compact, cached", 0), ("compact, cached", 1)]
    assert all(x["samples_per_s"] > 0 for x in r["loader"])
    # Through the filled cache no PNG is decoded: every frame is read back raw.
    cached = parts["compact, decoded-frame cache"]
    assert cached["image png"] == cached["prior png"] == cached["label png"] == 0
    assert cached["decoded-frame read"] > 0 and compact["decoded-frame read"] == 0
    assert r["cache_frames"] == FRAMES and r["cache_fill_s"] > 0
    assert r["need_samples_per_s"] == pytest.approx(2.0)
    assert "samples/s" in (tmp_path / "data_bench.md").read_text()


def test_decode_cache_gives_the_same_samples_and_follows_changed_files(dataset_dir, tmp_path):
    root = tmp_path / "data"
    shutil.copytree(dataset_dir, root)
    cache = tmp_path / "cache"
    for kw in (dict(compact=True, targets=False), dict(), dict(mask_source="boxes")):
        plain, cached = RigDataset(root, **kw), RigDataset(root, decode_cache=cache, **kw)
        for i in range(len(plain)):
            want = plain[i]
            for _ in range(2):   # the first read decodes and writes the frame, the second reads it back
                got = cached[i]
                assert set(got) == set(want)
                for k in want:
                    assert torch.equal(got[k], want[k]), (kw, i, k)
    files = sorted(p.name for p in (cache / "seq_0000").iterdir())
    assert files == [f"{fmt.frame_name(k)}.frame" for k in range(FRAMES)]   # no temporary file left
    # A file rewritten after caching is decoded again (its size and time are the cache's key) ...
    frame = root / "seq_0000" / fmt.frame_name(1)
    meta = json.loads((frame / "frame.json").read_text())
    img = frame / meta["cameras"]["C0"]["image"]
    inverted = 255 - fmt.read_image_u8(img)
    from PIL import Image
    Image.fromarray(inverted.permute(1, 2, 0).numpy()).save(img)
    ds = RigDataset(root, compact=True, targets=False, decode_cache=cache)
    assert torch.equal(ds[0]["images"][1, 0], inverted)   # sample 0: slots t-1, t, t+1 = frames 0, 1, 2
    assert torch.equal(ds[0]["images"], RigDataset(root, compact=True, targets=False)[0]["images"])
    # ... and a damaged cache file is decoded again, not trusted.
    damaged = cache / "seq_0000" / f"{fmt.frame_name(2)}.frame"
    damaged.write_bytes(damaged.read_bytes()[:1000])
    assert torch.equal(ds[0]["prior"], RigDataset(root, compact=True, targets=False)[0]["prior"])
    assert damaged.stat().st_size > 1000


def test_compact_samples_expand_to_the_float_samples(dataset_dir):
    from train.data.loader import COLOUR_KEY, expand_compact
    for size in ((H, W), (32, 56)):   # stored resolution (exact bytes) and a resize (re-quantised)
        plain = RigDataset(dataset_dir, *size, augment=ColourAugment(p=1.0), seed=2)
        compact = RigDataset(dataset_dir, *size, augment=ColourAugment(p=1.0), seed=2, compact=True)
        a = [plain[i] for i in range(2)]
        c = [compact[i] for i in range(2)]
        assert c[0]["images"].dtype == torch.uint8 and c[0]["mask"].dtype == torch.uint8
        assert "images_aug" not in c[0] and c[0][COLOUR_KEY].shape == (5,)
        batch = expand_compact(torch.utils.data.default_collate(c))
        ref = torch.utils.data.default_collate(a)
        assert set(batch) == set(ref)
        for k in ref:
            assert batch[k].dtype == ref[k].dtype, k
            # Stored size: images bitwise, the jitter within float rounding. Resized: the
            # re-quantisation's half level, through the jitter's gain (at most 1.2^3 x 1.5).
            tol = 0 if size == (H, W) or k not in ("images", "images_aug") else 0.5 / 255 + 1e-6
            if k == "images_aug":
                tol = 1e-6 if size == (H, W) else 2.6 * 0.5 / 255
            assert (batch[k] - ref[k]).abs().max() <= tol, (k, size)
        assert (batch["images_aug"] - batch["images"]).abs().mean() > 1e-3   # the jitter was applied
    # A batch without the compact key passes through untouched.
    assert expand_compact(ref) is ref


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA: host syncs are a GPU matter")
def test_compact_batches_expand_on_the_gpu_without_waiting_for_it_cuda(dataset_dir):
    from train.data.loader import expand_compact
    ds = RigDataset(dataset_dir, augment=ColourAugment(p=1.0), seed=3, compact=True)
    batch = torch.utils.data.default_collate([ds[0], ds[1]])
    on_cpu = expand_compact(batch)
    gpu = {k: v.pin_memory().cuda(non_blocking=True) for k, v in batch.items()}
    expand_compact(gpu)   # the constants are made here, once
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        out = expand_compact(gpu)
    finally:
        torch.cuda.set_sync_debug_mode(0)
    for k in on_cpu:
        torch.testing.assert_close(out[k].cpu(), on_cpu[k], rtol=0, atol=1e-6)
