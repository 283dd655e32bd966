"""Trainer guards: a non-finite loss stops the run naming step, sample and terms before any
checkpoint (or is skipped without touching weights or statistics); run-folder refusal and
--overwrite; --resume refuses changed settings; checkpoint fallback, pruning, stale temporaries."""
import json
import math
import os
import subprocess
import sys
import traceback
import warnings

import pytest
import torch

from articu_ops._constants import constant
from train.checkpoint import (CheckpointError, load_latest, prune_step_files, remove_stale_temporaries,
                              save_checkpoint, step_files)
from train.config import Config
from train.nets import SurroundModel
from train.train import NonFiniteError, collate, epoch_batches, main, nonfinite_flag, to_device, train, train_step
from train_fixtures import cached_dataset, small_config

torch.set_num_threads(1)
H, W = 16, 24


class Poisoned(torch.utils.data.Dataset):
    """``base`` with one NaN written into element ``at`` (flat) of ``key`` of sample ``index``."""

    def __init__(self, base, index, key, at=3):
        self.base, self.index, self.key, self.at, self.rig = base, index, key, at, base.rig

    def __len__(self):
        return len(self.base)

    def __getitem__(self, i):
        s = dict(self.base[i])
        if i == self.index:
            x = s[self.key].clone()
            x.view(-1)[self.at] = float("nan")
            s[self.key] = x
        return s


def _first_sample(n):
    return epoch_batches(n, 1, 1, 0, seed=0, epoch=0)[0][0]


def _cfg(out, **kw):
    return small_config(out, data__height=H, data__width=W, train__threads=1, **kw)


@pytest.mark.parametrize("key, what", [
    ("camera_height", "loss nan; non-finite terms: ch=nan"),                 # a term goes NaN
    ("ref_T_body", "but a non-finite gradient in"),                          # finite loss, NaN gradient
])
def test_nonfinite_step_stops_naming_step_sample_and_term_before_any_checkpoint(tmp_path, key, what):
    base = cached_dataset(2, H, W, 0)
    bad = _first_sample(2)
    cfg = _cfg(tmp_path, train__max_steps=2, train__ckpt_every=1)
    with warnings.catch_warnings(), pytest.raises(NonFiniteError) as e:
        warnings.simplefilter("ignore")
        train(cfg, Poisoned(base, bad, key), log=False)
    msg = str(e.value)
    assert f"step 1 (samples [{bad}])" in msg and what in msg and f"non-finite inputs in the batch: {key}" in msg
    assert not (tmp_path / "checkpoints").exists() or not list((tmp_path / "checkpoints").iterdir())


def test_skipped_step_leaves_weights_and_statistics_untouched(tmp_path):
    base = cached_dataset(2, H, W, 0)
    cfg = _cfg(tmp_path, train__max_steps=1, train__on_nonfinite="skip")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        hist = train(cfg, Poisoned(base, _first_sample(2), "images_aug"), log=True)
    assert len(hist) == 1 and hist[0]["skipped"] == 1 and math.isnan(hist[0]["pose_t"])   # NaN pose, finite loss
    rec = json.loads((tmp_path / "metrics.jsonl").read_text().splitlines()[0])
    assert rec["skipped"] == 1
    state = torch.load(tmp_path / "checkpoints" / "last.pt", weights_only=False)
    assert state["nonfinite_skipped"] == 1 and state["step"] == 1
    torch.manual_seed(cfg.train.seed)   # the weights train() starts from
    init = SurroundModel(base.rig, cfg.model, cfg.objective.taus).state_dict()
    for k, v in init.items():
        assert torch.equal(state["model"][k], v), k     # parameters and batch-norm statistics


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA: the fused Adam's on-device skip")
def test_skipped_step_on_the_gpu_leaves_weights_and_adam_state_untouched(tmp_path):
    base = cached_dataset(2, H, W, 0)
    cfg = _cfg(tmp_path, train__max_steps=1, train__on_nonfinite="skip", train__device="cuda")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        hist = train(cfg, Poisoned(base, _first_sample(2), "images_aug"), log=False)
    assert hist[0]["skipped"] == 1
    state = torch.load(tmp_path / "checkpoints" / "last.pt", weights_only=False)
    torch.manual_seed(cfg.train.seed)
    init = SurroundModel(base.rig, cfg.model, cfg.objective.taus).state_dict()
    for k, v in init.items():
        assert torch.equal(state["model"][k].cpu(), v), k
    for s in state["optimizer"]["state"].values():          # the fused step took its step count back
        assert float(s["step"]) == 0 and not s["exp_avg"].any() and not s["exp_avg_sq"].any()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA: host syncs are a GPU matter")
@pytest.mark.parametrize("amp,graph", [(False, False), (True, False), (False, True), (True, True)])
def test_a_training_step_never_waits_for_the_device_cuda(amp, graph):
    from train.graphs import GraphedObjective
    from train.objective import Objective
    base = cached_dataset(2, H, W, 0)
    cfg = small_config("unused", data__height=H, data__width=W)
    torch.manual_seed(0)
    model = SurroundModel(base.rig, cfg.model, cfg.objective.taus).cuda()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4, fused=True)
    objective = Objective(base.rig, cfg.objective)
    assert {"prior_disp", "ch", "sdc", "pnc_t", "vpc"} <= set(objective.weights)   # the full objective
    if graph:
        objective = GraphedObjective(objective)
    params = [p for p in model.parameters() if p.requires_grad]
    batch = to_device(collate([base[0], base[1]]), "cuda")
    train_step(model, objective, opt, params, batch, True, amp)   # builds the plans (and the graphs): syncs once
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        for _ in range(2):
            loss, terms, *_ = train_step(model, objective, opt, params, batch, True, amp)
    finally:
        torch.cuda.set_sync_debug_mode(0)
    assert torch.isfinite(loss) and all(torch.isfinite(v) for v in terms.values())


class HostWaitSpy(torch.overrides.TorchFunctionMode):
    """Python-level calls that wait for the device when the tensors live on a GPU: reading values
    to the host, indexing with a bool mask (nonzero), a one-argument where, and tensors built from
    host data (a copy from pageable memory). On the CPU nothing waits, so this is how a CPU run
    finds what the GPU's set_sync_debug_mode("error") would stop."""
    READS = {"item", "tolist", "nonzero", "argwhere", "masked_select", "unique", "unique_consecutive", "bincount",
             "repeat_interleave", "cpu", "numpy", "__bool__", "__int__", "__float__", "__index__"}
    BUILDS = {"tensor", "new_tensor", "as_tensor", "from_numpy"}

    def __init__(self):
        super().__init__()
        self.seen = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        name = getattr(func, "__name__", str(func))
        hit = name in self.READS or (name == "where" and len(args) == 1)
        if name in self.BUILDS:   # articu_ops._constants.constant builds once per accelerator, fresh only on the CPU
            hit = sys._getframe(1).f_code is not constant.__code__
        if name in ("__getitem__", "__setitem__") and len(args) > 1:
            idx = args[1] if isinstance(args[1], tuple) else (args[1],)
            # a bool mask (nonzero) or a list (copied from the host into an index tensor)
            hit = any(isinstance(i, list) or (isinstance(i, torch.Tensor) and i.dtype == torch.bool) for i in idx)
        if hit:
            self.seen.append(name + "\n" + "".join(traceback.format_stack(limit=7)[:-1]))
        return func(*args, **(kwargs or {}))


def test_a_training_step_has_no_call_that_would_wait_for_the_device():
    from train.objective import Objective
    base = cached_dataset(2, H, W, 0)
    cfg = small_config("unused", data__height=H, data__width=W)
    torch.manual_seed(0)
    model = SurroundModel(base.rig, cfg.model, cfg.objective.taus)
    objective = Objective(base.rig, cfg.objective)
    assert {"prior_disp", "ch", "sdc", "pnc_t", "vpc", "photo_cv_s"} <= set(objective.weights)   # the full objective
    batch = collate([base[0], base[1]])
    objective(batch, *model(batch["images_aug"], batch["K"]))   # the first call builds the plans (host work, once)
    spy = HostWaitSpy()
    with spy:
        loss, terms, _ = objective(batch, *model(batch["images_aug"], batch["K"]))
    assert not spy.seen, "\n".join(spy.seen)
    assert torch.isfinite(loss)


def test_nonfinite_flag_sees_a_gradient_with_a_finite_loss_and_drives_the_fused_skip():
    p = torch.nn.Parameter(torch.ones(3))
    loss = (p * torch.tensor([1.0, 2.0, 3.0])).sum()
    loss.backward()
    assert float(nonfinite_flag(loss.detach(), [p])) == 0
    p.grad[1] = float("inf")
    assert float(nonfinite_flag(loss.detach(), [p])) == 1
    assert float(nonfinite_flag(torch.tensor(float("nan")), [])) == 1
    # The GPU path: the flag as the fused Adam's found_inf (the same fused code runs on the CPU).
    opt = torch.optim.Adam([p], lr=0.1, fused=True)
    opt.found_inf = nonfinite_flag(loss.detach(), [p])
    opt.step()
    assert torch.equal(p.detach(), torch.ones(3)) and float(opt.state[p]["step"]) == 0
    p.grad = torch.ones(3)
    opt.found_inf = nonfinite_flag(loss.detach(), [p])
    opt.step()
    assert torch.allclose(p.detach(), torch.full((3,), 0.9)) and float(opt.state[p]["step"]) == 1


def _cli(out, *extra):
    os.environ["ARTICU_FAKE_SAMPLES"] = "2"
    argv = ["--out", str(out), "--dataset-factory", "train_fixtures:make_dataset", "--set", f"data.height={H}",
            "--set", f"data.width={W}", "--set", "train.threads=1", "--set", "train.image_every=0",
            "--set", "train.max_steps=1"] + list(extra)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        main(argv)


def test_existing_run_is_refused_then_overwritten_and_resume_refuses_changed_settings(tmp_path):
    out = tmp_path / "run"
    (out / "checkpoints").mkdir(parents=True)
    (out / "config.json").write_text("{}")
    (out / "metrics.jsonl").write_text('{"step": 1, "loss": 1.0}\n')
    (out / "checkpoints" / "step_0000099.pt").write_bytes(b"old")
    (out / "notes.txt").write_text("mine")
    before = {p.name: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    with pytest.raises(SystemExit, match="already holds a run .*--resume.*--overwrite"):
        _cli(out)
    assert {p.name: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before   # nothing touched
    with pytest.raises(SystemExit, match="--resume and --overwrite contradict"):
        _cli(out, "--resume", "--overwrite")
    _cli(out, "--overwrite")
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["last.pt", "step_0000001.pt"]
    assert (out / "notes.txt").read_text() == "mine"          # only a run's own files are cleared
    assert len((out / "metrics.jsonl").read_text().splitlines()) == 1
    with pytest.raises(SystemExit, match=r"train\.lr: 0\.0001 -> 0\.5"):
        _cli(out, "--resume", "--set", "train.lr=0.5", "--set", "train.max_steps=2")
    with pytest.raises(SystemExit, match="'train.batch_size' must be an integer >= 1, got -1"):
        _cli(tmp_path / "new", "--set", "train.batch_size=-1")
    assert not (tmp_path / "new").exists()                     # refused before anything was written


# ---------------------------------------------------------------- checkpoint files

def _tiny(tmp_path, keep=3):
    model = torch.nn.Linear(2, 1)
    opt = torch.optim.Adam(model.parameters())
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    cfg = Config()
    cfg.train.keep_checkpoints = keep
    for step in range(1, 6):
        with torch.no_grad():
            model.weight.fill_(step)
        save_checkpoint(tmp_path, model, opt, sched, step, cfg)
    return tmp_path / "checkpoints"


def test_only_the_newest_step_checkpoints_are_kept(tmp_path):
    folder = _tiny(tmp_path, keep=3)
    assert [s for s, _ in step_files(folder)] == [3, 4, 5]
    assert torch.load(folder / "last.pt", weights_only=False)["step"] == 5
    assert prune_step_files(folder, None) == []
    assert [p.name for p in prune_step_files(folder, 1)] == ["step_0000003.pt", "step_0000004.pt"]


def test_truncated_last_checkpoint_falls_back_to_the_newest_intact_one(tmp_path):
    folder = _tiny(tmp_path)
    good = (folder / "last.pt").read_bytes()
    (folder / "last.pt").unlink()
    (folder / "last.pt").write_bytes(good[: len(good) // 2])           # a separate, truncated file
    with pytest.warns(RuntimeWarning, match=r"last\.pt: truncated or corrupt checkpoint.*using .*step_0000005\.pt"):
        state, path = load_latest(tmp_path)
    assert state["step"] == 5 and path.name == "step_0000005.pt"
    (folder / "step_0000005.pt").write_bytes(b"not a zip")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        state, _ = load_latest(tmp_path)
    assert state["step"] == 4
    assert sorted(str(w.message).split(": ")[0].rsplit("/", 1)[1] for w in caught) == ["last.pt", "step_0000005.pt"]
    for p in folder.iterdir():
        p.write_bytes(b"junk")
    with pytest.raises(CheckpointError, match="no intact checkpoint"):
        load_latest(tmp_path)
    assert load_latest(tmp_path / "nothing") is None


def test_stale_temporaries_of_dead_writers_are_removed(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    alive = str(os.getppid())
    for name in (f"last.pt.tmp{dead}", f"step_0000002.pt.tmp{alive}", f".timing.json.tmp-{dead}", "last.pt"):
        (tmp_path / name).write_bytes(b"x")
    removed = sorted(p.name for p in remove_stale_temporaries(tmp_path))
    assert removed == sorted([f"last.pt.tmp{dead}", f".timing.json.tmp-{dead}"])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["last.pt", f"step_0000002.pt.tmp{alive}"])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs")
def test_the_graphed_objective_replays_the_eager_one_on_new_batches_cuda():
    from train.graphs import GraphedObjective
    from train.objective import Objective
    base = cached_dataset(4, H, W, 0)
    cfg = small_config("unused", data__height=H, data__width=W)
    torch.manual_seed(0)
    model = SurroundModel(base.rig, cfg.model, cfg.objective.taus).cuda()
    eager, graphed = Objective(base.rig, cfg.objective), GraphedObjective(Objective(base.rig, cfg.objective))
    for i in range(3):   # the first call captures, the others replay with other inputs
        batch = to_device(collate([base[i], base[i + 1]]), "cuda")
        with torch.no_grad():
            disp, depth, motion = model(batch["images_aug"], batch["K"])
        results = []
        for objective in (eager, graphed):
            d = {s: v.clone().requires_grad_() for s, v in disp.items()}
            z = {s: v.clone().requires_grad_() for s, v in depth.items()}
            m = motion.clone().requires_grad_()
            loss, terms, _ = objective(batch, d, z, m)
            loss.backward()
            results.append((loss.detach().clone(), {k: v.detach().clone() for k, v in terms.items()},
                            [d[0].grad, z[0].grad, m.grad]))
        (l0, t0, g0), (l1, t1, g1) = results
        torch.testing.assert_close(l1, l0, rtol=1e-5, atol=1e-6)
        assert t1.keys() == t0.keys()
        for k in t0:
            torch.testing.assert_close(t1[k], t0[k], rtol=1e-5, atol=1e-6, msg=k)
        for a, b in zip(g1, g0):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-7)
    with pytest.raises(ValueError, match="differ from those captured"):
        batch = to_device(collate([base[0]]), "cuda")   # another batch size
        with torch.no_grad():
            disp, depth, motion = model(batch["images_aug"], batch["K"])
        graphed(batch, disp, depth, motion)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs")
def test_the_graph_capture_survives_the_loaders_pin_memory_workers_cuda(tmp_path):
    # The first step is captured while the pin-memory thread stages the next batches.
    cfg = small_config(tmp_path, data__height=H, data__width=W, train__max_steps=4, train__batch_size=1,
                       train__device="cuda", train__cuda_graph=True, data__num_workers=2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        hist = train(cfg, cached_dataset(4, H, W, 0), log=False)
    assert len(hist) == 4 and all(math.isfinite(r["loss"]) for r in hist)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs")
def test_a_run_with_the_graphed_objective_follows_the_eager_run_cuda(tmp_path):
    base = cached_dataset(4, H, W, 0)
    losses = {}
    for graph in (False, True):
        cfg = small_config(tmp_path / str(graph), data__height=H, data__width=W, train__max_steps=4,
                           train__batch_size=2, train__device="cuda", train__cuda_graph=graph,
                           train__cudnn_benchmark=False)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            losses[graph] = [r["loss"] for r in train(cfg, base, log=False)]
    assert len(losses[True]) == 4
    for a, b in zip(losses[True], losses[False]):
        assert math.isclose(a, b, rel_tol=1e-3), losses


def test_the_graphed_objective_needs_cuda(tmp_path):
    from train.graphs import GraphedObjective
    from train.objective import Objective
    base = cached_dataset(2, H, W, 0)
    cfg = small_config(tmp_path, data__height=H, data__width=W, train__max_steps=1, train__cuda_graph=True,
                       train__device="cpu")
    with pytest.raises(ValueError, match="train.cuda_graph needs a CUDA device"):
        train(cfg, base, log=False)
    batch = collate([base[0]])
    model = SurroundModel(base.rig, cfg.model, cfg.objective.taus)
    disp, depth, motion = model(batch["images_aug"], batch["K"])
    with pytest.raises(ValueError, match="every input must be a CUDA tensor"):
        GraphedObjective(Objective(base.rig, cfg.objective))(batch, disp, depth, motion)
    with pytest.raises(ValueError, match="'body_motion' must be a tensor"):
        GraphedObjective(Objective(base.rig, cfg.objective))(batch, disp, depth, None)
