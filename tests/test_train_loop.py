"""Training loop: overfitting one batch lowers the loss; a killed run resumed from its
checkpoint gives the same losses step for step as an uninterrupted one (CPU); evaluation
and its files on a trained checkpoint."""
import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

from train.train import epoch_batches, train
from train_fixtures import cached_dataset, small_config

ROOT = Path(__file__).resolve().parent.parent
torch.set_num_threads(1)


def test_overfit_one_batch_lowers_the_loss(tmp_path):
    ds = cached_dataset(1, 24, 40, 0)
    cfg = small_config(tmp_path, train__max_steps=30, train__lr=1e-3, train__ckpt_every=1000, train__threads=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        h = train(cfg, ds, log=False)
    losses = [r["loss"] for r in h]
    first, last = sum(losses[:3]) / 3, sum(losses[-3:]) / 3
    assert last < 0.85 * first, losses


def test_epoch_batches_cover_each_sample_once_across_ranks():
    one = epoch_batches(10, 2, 1, 0, seed=3, epoch=1)
    parts = [epoch_batches(10, 1, 2, r, seed=3, epoch=1) for r in range(2)]
    assert sorted(i for b in one for i in b) == list(range(10))
    # Rank r's k-th batch is the r-th half of the single process's k-th global batch.
    assert [p + q for p, q in zip(*parts)] == one
    assert epoch_batches(10, 2, 1, 0, 3, 2) != one


def test_learning_rate_schedule_ramps_up_then_decays_by_step_or_epoch():
    from types import SimpleNamespace

    from train.config import Config, ConfigError, apply_overrides
    from train.train import lr_factor

    t = SimpleNamespace(lr_step_unit="step", lr_step=10, lr_gamma=0.1, warmup_steps=4)
    assert [lr_factor(t, s, 5) for s in range(6)] == pytest.approx([0.25, 0.5, 0.75, 1, 1, 1])
    assert [lr_factor(t, s, 5) for s in (9, 10, 19, 20)] == pytest.approx([1, 0.1, 0.1, 0.01])
    t.warmup_steps = 0   # the default: no ramp
    assert lr_factor(t, 0, 5) == 1
    t.lr_step_unit, t.lr_step = "epoch", 2   # x0.1 every 2 epochs of 5 steps
    assert [lr_factor(t, s, 5) for s in (9, 10, 20)] == pytest.approx([1, 0.1, 0.01])
    assert Config().train.warmup_steps == 0
    with pytest.raises(ConfigError, match="train.warmup_steps"):
        apply_overrides(Config(), ["train.warmup_steps=-1"]).validate()


def _cli(out, extra, env_extra=None):
    env = dict(os.environ, PYTHONPATH=f"{ROOT}:{ROOT / 'tests'}", ARTICU_FAKE_SAMPLES="3", OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-W", "ignore", "-m", "train.train", "--out", str(out), "--dataset-factory",
           "train_fixtures:make_dataset", "--set", "data.height=24", "--set", "data.width=40",
           "--set", "train.threads=1", "--set", "train.image_every=3",
           "--set", "train.log_every=1", "--set", "train.max_steps=5", "--set", "train.ckpt_every=2"] + extra
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)


def _losses(out):
    return [json.loads(l) for l in (Path(out) / "metrics.jsonl").read_text().splitlines()]


def test_kill_and_resume_gives_identical_losses(tmp_path):
    full = _cli(tmp_path / "full", [])
    assert full.returncode == 0, full.stderr[-3000:]
    # Killed hard after step 3 (checkpoint at step 2, step 3 logged but lost).
    killed = _cli(tmp_path / "killed", ["--die-after-step", "3"])
    assert killed.returncode == 17, killed.stderr[-3000:]
    assert len(_losses(tmp_path / "killed")) == 3
    state = torch.load(tmp_path / "killed" / "checkpoints" / "last.pt", weights_only=False)
    assert state["step"] == 2
    resumed = _cli(tmp_path / "killed", ["--resume"])
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    a, b = _losses(tmp_path / "full"), _losses(tmp_path / "killed")
    assert [r["step"] for r in b] == [1, 2, 3, 4, 5]
    for ra, rb in zip(a, b):
        assert ra == rb, (ra, rb)           # bit-identical losses and terms
    # The progress line and TensorBoard files exist; no temporary checkpoint is left behind.
    assert "step 5/5" in resumed.stdout
    assert any((tmp_path / "full" / "tb").iterdir())
    assert not [p for p in (tmp_path / "killed" / "checkpoints").iterdir() if ".tmp" in p.name]


def test_evaluate_checkpoint_writes_metrics_and_pngs(tmp_path):
    from train.evaluate import evaluate_checkpoint
    from train.config import EvalConfig
    ds = cached_dataset(1, 24, 40, 0)
    cfg = small_config(tmp_path, train__max_steps=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        train(cfg, ds, log=False)
    res = evaluate_checkpoint(str(tmp_path / "checkpoints" / "last.pt"), ds, EvalConfig(num_vis=1), str(tmp_path / "eval"))
    assert set(res["metric"]) == set(ds.rig.camera_names) | {"mean"}
    assert 0 < res["metric"]["mean"]["abs_rel"] < 10
    assert json.loads((tmp_path / "eval" / "metrics.json").read_text())["metric"]["mean"]["abs_rel"] == res["metric"]["mean"]["abs_rel"]
    assert "| **mean** |" in (tmp_path / "eval" / "metrics.md").read_text()
    assert list((tmp_path / "eval" / "vis").glob("*.png"))


def test_evaluation_leaves_out_the_rigs_own_bodies(tmp_path):
    from train.evaluate import evaluate
    from train.config import EvalConfig
    from train.nets import SurroundModel
    ds = cached_dataset(1, 24, 40, 0)
    cfg = small_config(tmp_path, train__max_steps=1)
    model = SurroundModel(ds.rig, cfg.model, cfg.objective.taus)
    slot_t = model.slots.index(0)

    class OwnBodyAsNoGroundTruth(torch.utils.data.Dataset):
        def __init__(self, base):
            self.base, self.rig = base, base.rig

        def __len__(self):
            return len(self.base)

        def __getitem__(self, i):
            s = dict(self.base[i])
            s["depth_gt"] = torch.where(s["mask"][slot_t] != 0, s["depth_gt"], torch.zeros_like(s["depth_gt"]))
            return s

    assert (ds[0]["mask"][slot_t] == 0).any(), "the fixture's rig must see its own bodies"
    masked = evaluate(model, ds, EvalConfig(num_vis=0, mask_self=True))
    by_hand = evaluate(model, OwnBodyAsNoGroundTruth(ds), EvalConfig(num_vis=0, mask_self=False))
    full = evaluate(model, ds, EvalConfig(num_vis=0, mask_self=False))
    for mode in ("metric", "median"):
        assert masked[mode]["mean"]["abs_rel"] == by_hand[mode]["mean"]["abs_rel"]
    assert masked["metric"]["mean"]["abs_rel"] != full["metric"]["mean"]["abs_rel"]
    assert masked["protocol"]["mask_self"] is True


def test_channels_last_networks_give_the_same_outputs_and_run(tmp_path):
    from train.nets import SurroundModel
    ds = cached_dataset(2, 24, 40, 0)
    cfg = small_config(tmp_path / "a")
    torch.manual_seed(0)
    plain = SurroundModel(ds.rig, cfg.model, cfg.objective.taus)
    cl = SurroundModel(ds.rig, cfg.model, cfg.objective.taus)
    cl.load_state_dict(plain.state_dict())
    cl.channels_last()
    conv = cl.depth_net.encoder.conv1.weight
    assert conv.is_contiguous(memory_format=torch.channels_last) and not conv.is_contiguous()
    batch = torch.utils.data.default_collate([ds[0], ds[1]])
    (d0, z0, m0), (d1, z1, m1) = (m(batch["images_aug"], batch["K"]) for m in (plain, cl))
    torch.testing.assert_close(d1[0], d0[0], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(m1, m0, rtol=1e-4, atol=1e-5)
    # A run with channels-last networks saves plain state-dict keys and follows the plain run.
    runs = {}
    for flag in (False, True):
        c = small_config(tmp_path / str(flag), train__max_steps=3, train__threads=1, train__channels_last=flag,
                         train__ckpt_every=3)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            runs[flag] = [r["loss"] for r in train(c, ds, log=False)]
    for a, b in zip(runs[True], runs[False]):   # rounding differences pass through the objective's minima
        assert abs(a - b) <= 5e-3 * abs(b), runs
    state = torch.load(tmp_path / "True" / "checkpoints" / "last.pt", weights_only=False)
    assert set(state["model"]) == set(plain.state_dict())
