"""Evaluation metrics against hand-computed values; aggregation; the PNG writer."""
import math
import struct
import zlib

import pytest
import torch

from train.evaluate import aggregate, depth_metrics
from train.vis import write_png_zlib


def test_metrics_hand_computed():
    gt = torch.tensor([[2.0, 4.0], [10.0, 0.0]])       # 0: no ground truth
    pred = torch.tensor([[1.0, 5.0], [10.0, 7.0]])
    r = depth_metrics(pred, gt, 0.1, 100.0)
    # Valid pixels: (2, 1), (4, 5), (10, 10).
    assert r["abs_rel"] == pytest.approx((1 / 2 + 1 / 4 + 0) / 3)
    assert r["sq_rel"] == pytest.approx((1 / 2 + 1 / 4 + 0) / 3)
    assert r["rmse"] == pytest.approx(math.sqrt((1 + 1 + 0) / 3))
    assert r["rmse_log"] == pytest.approx(math.sqrt((math.log(2) ** 2 + math.log(1.25) ** 2) / 3))
    # max ratios: 2, 1.25, 1 -> < 1.25: 1 of 3; < 1.5625: 2; < 1.953: 2.
    assert r["a1"] == pytest.approx(1 / 3)
    assert r["a2"] == pytest.approx(2 / 3)
    assert r["a3"] == pytest.approx(2 / 3)


def test_metrics_range_clamp_and_median():
    gt = torch.tensor([1.0, 2.0, 4.0, 150.0, 0.05])    # 150 > max, 0.05 < min: ignored
    pred = torch.tensor([2.0, 4.0, 8.0, 1.0, 1.0])
    metric = depth_metrics(pred, gt, 0.1, 100.0)
    assert metric["abs_rel"] == pytest.approx(1.0)      # every prediction is twice the truth
    assert metric["scale"] == pytest.approx(2.0)        # median(pred) / median(gt) of the valid pixels
    med = depth_metrics(pred, gt, 0.1, 100.0, median_scaling=True)
    assert med["abs_rel"] == pytest.approx(0.0, abs=1e-12)
    assert med["a1"] == 1.0
    # Predictions beyond the range are clamped to it (monodepth2 order: scale, then clamp).
    r = depth_metrics(torch.tensor([500.0]), torch.tensor([50.0]), 0.1, 100.0)
    assert r["abs_rel"] == pytest.approx(1.0)
    # A mask removes pixels; nothing valid -> None.
    assert depth_metrics(pred, gt, 0.1, 100.0, mask=torch.zeros(5)) is None
    r = depth_metrics(torch.tensor([1.0, 3.0]), torch.tensor([1.0, 2.0]), mask=torch.tensor([1.0, 0.0]))
    assert r["abs_rel"] == 0.0
    with pytest.raises(ValueError, match="same shape"):
        depth_metrics(torch.ones(3), torch.ones(2))


def test_aggregate_per_camera_then_over_cameras():
    row = lambda v: {m: v for m in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")}  # noqa: E731
    # Camera A: three images (0.1, 0.2, 0.3) -> 0.2; camera B: one image 0.6. Mean over cameras 0.4
    # (a pooled mean over the four images would be 0.3).
    out = aggregate({"A": [row(0.1), row(0.2), row(0.3)], "B": [row(0.6)], "C": []})
    assert out["A"]["abs_rel"] == pytest.approx(0.2)
    assert "C" not in out
    assert out["mean"]["abs_rel"] == pytest.approx(0.4)
    assert out["mean"]["images"] == 4


def _read_png(path):
    data = open(path, "rb").read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, hdr = 8, b"", None
    while pos < len(data):
        n, tag = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + n]
        crc = struct.unpack(">I", data[pos + 8 + n:pos + 12 + n])[0]
        assert crc == zlib.crc32(tag + body) & 0xFFFFFFFF
        if tag == b"IHDR":
            hdr = struct.unpack(">IIBBBBB", body)
        elif tag == b"IDAT":
            idat += body
        pos += 12 + n
    W, H, _, ctype, *_ = hdr
    C = 3 if ctype == 2 else 1
    raw = zlib.decompress(idat)
    rows = [raw[r * (W * C + 1):(r + 1) * (W * C + 1)] for r in range(H)]
    assert all(r[0] == 0 for r in rows)
    return torch.tensor([list(r[1:]) for r in rows], dtype=torch.uint8).view(H, W, C)


@pytest.mark.parametrize("C", [1, 3])
def test_png_writer_without_pillow_round_trips(tmp_path, C):
    arr = torch.randint(0, 256, (5, 7, C), dtype=torch.uint8)
    write_png_zlib(str(tmp_path / "x.png"), arr)
    assert torch.equal(_read_png(str(tmp_path / "x.png")), arr)


def test_error_breakdown_pools_every_pixel_and_finds_a_scale_bias(monkeypatch):
    from types import SimpleNamespace
    import train.evaluate
    from train.config import Config
    from train.experiments.errors import BINS, breakdown
    from train_fixtures import cached_dataset
    ds = cached_dataset(2, 24, 40, 1)
    cfg = Config()
    near = 8.0   # nearer than this the fake network is 20% long, beyond it 10% short: two depth-bin biases

    def fake_predict(model, batch):
        gt = batch["depth_gt"].float()
        return torch.where(gt < near, 1.2 * gt, 0.9 * gt)
    monkeypatch.setattr(train.evaluate, "predict_depth", fake_predict)
    r = breakdown(SimpleNamespace(slots=ds.slots, eval=lambda: None), ds, cfg)
    for key in ("depth", "surface", "camera"):   # each grouping partitions the pixels and the error
        groups = [s for s in r[key].values() if s["pixels"]]
        assert sum(s["pixels"] for s in groups) == r["all"]["pixels"]
        assert abs(sum(s["error_share"] for s in groups) - 1) < 1e-9
    assert abs(r["depth"]["0-5 m"]["abs_rel"] - 0.2) < 1e-5 and abs(r["depth"]["0-5 m"]["median_ratio"] - 1.2) < 1e-5
    assert r["depth"]["0-5 m"]["abs_rel_debiased"] < 1e-5
    far = [s for name, s in r["depth"].items() if s["pixels"] and float(name.split("-")[0]) >= 10]
    assert far and all(abs(s["abs_rel"] - 0.1) < 1e-5 and abs(s["median_ratio"] - 0.9) < 1e-5 for s in far)
    assert r["abs_rel_per_bin_debiased"] < r["all"]["abs_rel"]
    assert len(BINS) - 1 == len(r["depth"])


def test_prior_oracle_recovers_the_depth_of_an_exactly_affine_prior():
    from train.experiments.errors import prior_oracle_depth
    from train_fixtures import cached_dataset
    ds = cached_dataset(2, 24, 40, 1)
    batch = torch.utils.data.default_collate([ds[0]])
    slot_t = list(ds.slots).index(0)
    gt = batch["depth_gt"][0].double()
    ok = (gt > 0.1) & (gt < 100)
    got = prior_oracle_depth(batch, slot_t, 0.1, 100.0)[0]
    assert got.shape == gt.shape and bool(ok.any())
    # the fixture's prior is a / depth + b per image (float32): the fit undoes it
    assert float(((got - gt).abs() / gt)[ok].max()) < 1e-4
