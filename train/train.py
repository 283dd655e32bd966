"""Training loop: ``python -m train.train`` (one process) or ``torchrun --nproc_per_node=N -m train.train``.

* Adam (0.9, 0.999), lr 1e-4, step decay by epoch or step (``train.lr_step``, ``lr_gamma``), an optional
  linear warm-up (``train.warmup_steps``, off by default as in the paper and its peers).
* Mixed precision on GPU (``train.amp``): the networks run under bf16 autocast, the
  objective in float32.
* A progress line with the loss terms every ``log_every`` steps; ``<out>/metrics.jsonl``
  holds every step's losses; TensorBoard scalars and image grids (depth, normals, a warped
  source, masks) under ``<out>/tb``.
* Checkpoints written atomically (temporary file + rename) every ``ckpt_every`` steps and
  at the end: ``<out>/checkpoints/last.pt`` (+ ``step_XXXXXXX.pt``). ``--resume`` continues
  from ``last.pt``: weights, optimiser, schedule, RNG states and the position in the epoch's
  sample order, so on CPU the losses are the same step for step as an uninterrupted run
  (with ``data.num_workers=0`` or a dataset that seeds its augmentation by sample index).
* Data parallel under torchrun: gloo on CPU, NCCL on GPUs, ``train.batch_size`` rigs per
  process; every process reads its own slice of the same per-epoch permutation.
* Guards: the config is validated before anything is written; an existing run folder is
  refused without ``--resume`` (or ``--overwrite``, which clears the old run first); a
  non-finite loss or gradient never reaches the weights: the run stops naming the step, the
  samples and the terms (``train.on_nonfinite=stop``) or skips that update and counts it
  (``skip``); only the newest ``train.keep_checkpoints`` step files are kept.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import random
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor

from train.checkpoint import (CheckpointError, load_latest, remove_stale_temporaries, save_checkpoint, set_rng_state,
                              unwrap)
from train.config import RESUME_CHANGEABLE, Config, ConfigError, apply_overrides, resume_changes
from train.datasets import load_dataset
from train.distributed import Dist, setup_distributed
from train.data.loader import expand_compact
from train.graphs import GraphedObjective
from train.nets import SurroundModel
from train.objective import Objective


# ---------------------------------------------------------------- data order

def epoch_batches(n: int, batch_size: int, world: int, rank: int, seed: int, epoch: int) -> List[List[int]]:
    """This process's batches of one epoch: a seeded permutation cut into global batches of
    ``batch_size * world`` (the incomplete last one dropped), rank r taking its slice."""
    g = torch.Generator().manual_seed(seed * 1000003 + epoch)
    perm = torch.randperm(n, generator=g).tolist()
    gb = batch_size * world
    return [perm[k * gb + rank * batch_size: k * gb + (rank + 1) * batch_size] for k in range(n // gb)]


def collate(samples):
    return torch.utils.data.default_collate(samples)


def to_device(batch: Dict[str, Tensor], device) -> Dict[str, Tensor]:
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


# ---------------------------------------------------------------- model / optimiser

def configure_networks(model: SurroundModel, t, device) -> SurroundModel:
    """The ``train.*`` speed options of the networks: channels-last memory order, cuDNN
    autotuning (GPU) and ``torch.compile`` in place (the state-dict keys stay the plain ones)."""
    if t.channels_last:
        model.channels_last()
    if torch.device(device).type == "cuda":
        torch.backends.cudnn.benchmark = t.cudnn_benchmark
    if t.compile_networks:
        model.depth_net.compile()
        model.pose_net.compile()
    return model


def build(cfg: Config, rig, d: Dist, steps_per_epoch: int):
    model = SurroundModel(rig, cfg.model, cfg.objective.taus).to(d.device)
    if cfg.model.norm == "syncbatch" and d.world > 1:
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    configure_networks(model, cfg.train, d.device)
    # On GPUs the fused Adam skips an update on the device when its found_inf flag is set, so the
    # non-finite guard needs no device-to-host sync of its own.
    opt = torch.optim.Adam(model.parameters(), lr=cfg.train.lr, betas=tuple(cfg.train.betas),
                           fused=d.device.type == "cuda")
    t = cfg.train
    if t.lr_step_unit not in ("epoch", "step"):
        raise ValueError(f"train.lr_step_unit must be 'epoch' or 'step', got {t.lr_step_unit!r}")
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: lr_factor(t, step, steps_per_epoch))
    return model, opt, sched


def lr_factor(t, step: int, steps_per_epoch: int) -> float:
    """The learning rate of optimiser step `step` over train.lr: the step decay (lr_gamma every
    lr_step epochs or steps) times a linear ramp over the first warmup_steps steps (none at 0).
    A function of the step alone, so a resumed run continues the same schedule."""
    unit = step // max(steps_per_epoch, 1) if t.lr_step_unit == "epoch" else step
    ramp = min(1.0, (step + 1) / t.warmup_steps) if t.warmup_steps > 0 else 1.0
    return ramp * t.lr_gamma ** (unit // max(t.lr_step, 1))


# ---------------------------------------------------------------- logging

class Logger:
    def __init__(self, out: Path, enabled: bool, resume_step: Optional[int], total_steps: int, tensorboard: bool = True,
                 taus=(-1, 1)):
        self.enabled, self.total, self.taus = enabled, total_steps, tuple(taus)
        self.metrics = out / "metrics.jsonl"
        self.tb = None
        self.t0, self.last_step = time.time(), None
        if not enabled:
            return
        out.mkdir(parents=True, exist_ok=True)
        if resume_step is not None and self.metrics.exists():
            # Drop what a killed run logged after its last checkpoint (and a line cut off by the kill).
            truncate_jsonl(self.metrics, resume_step)
        elif resume_step is None and self.metrics.exists():
            self.metrics.unlink()
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
                self.tb = SummaryWriter(str(out / "tb"))
            except ImportError:
                print("train: tensorboard is not installed; no TensorBoard logs", file=sys.stderr)

    def step(self, step: int, epoch: int, loss: float, terms: Dict[str, float], lr: float, log_line: bool):
        if not self.enabled:
            return
        rec = {"step": step, "epoch": epoch, "loss": loss, "lr": lr, **terms}
        with open(self.metrics, "a") as f:
            f.write(json.dumps(rec) + "\n")
        if self.tb is not None:
            self.tb.add_scalar("loss/total", loss, step)
            for k, v in terms.items():
                self.tb.add_scalar(f"loss/{k}", v, step)
            self.tb.add_scalar("lr", lr, step)
        if log_line:
            now = time.time()
            rate = (now - self.t0) / max(step - (self.last_step or 0), 1)
            self.t0, self.last_step = now, step
            width = 24
            done = int(width * step / max(self.total, 1))
            bar = "#" * done + "." * (width - done)
            parts = " ".join(f"{k} {v:.4g}" for k, v in terms.items())
            print(f"[{bar}] step {step}/{self.total} ep {epoch} loss {loss:.4f} | {parts} | {rate:.2f} s/step", flush=True)

    def images(self, step: int, batch, depth: Tensor, aux: Dict[str, Tensor], warped: Optional[Tensor]):
        if self.tb is None:
            return
        from train import vis
        n = batch["images"].shape[2]
        ncol = min(n, 5)
        self.tb.add_image("depth", vis.grid(vis.disparity_colors(depth[:n]), ncol), step)
        self.tb.add_image("normals", vis.grid(vis.normal_colors(aux["normals"][:n]), ncol), step)
        if "mask" in batch:
            slot_t = sorted(set(self.taus) | {0}).index(0)
            self.tb.add_image("mask", vis.grid(batch["mask"][0, slot_t].float().cpu().expand(-1, 3, -1, -1), ncol), step)
        if warped is not None:
            self.tb.add_image("warped_source", vis.grid(warped.clamp(0, 1).cpu(), ncol), step)

    def close(self):
        if self.tb is not None:
            self.tb.close()


def warped_sources(objective: Objective, batch, depth: Tensor, motion: Tensor) -> Optional[Tensor]:
    """The source at the first tau of every camera of the first rig warped into it with the
    predicted depth and pose (for the image log)."""
    from articu_ops.reference import warp_image
    if not objective.cfg.temporal:
        return None
    with torch.no_grad():
        rows = objective.graph.compose(body_motion=motion[:1].float(), ref_T_body=batch["ref_T_body"][:1, objective.slot_t].float(),
                                       K=batch["K"][:1].float())
        first = [k for k in range(rows.n_rows) if int(rows.kind[k]) == 0 and int(rows.tau[k]) == objective.cfg.taus[0]]
        idx = torch.tensor(first, device=depth.device)
        pool = batch["images"][:1].float().flatten(0, 2)
        warped, valid = warp_image(pool[rows.source[idx]], depth[rows.target[idx]], rows.K_tgt_inv[idx],
                                   rows.src_T_tgt[idx], rows.K_src[idx], "zeros")
        return warped * valid


def truncate_jsonl(path: Path, last_step: int) -> None:
    """Keep the records of ``path`` up to ``last_step`` (a line cut off by a kill is dropped), atomically."""
    keep = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line)["step"] <= last_step:
                keep.append(line)
        except (ValueError, KeyError, TypeError):
            pass
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_text("".join(line + "\n" for line in keep))
    os.replace(tmp, path)


class EvalCurve:
    """Held-out metrics during training, one JSON line per evaluation (the learning curve)."""

    def __init__(self, out: Path, cfg: Config, dataset, d: Dist, resume_step: Optional[int]):
        self.cfg, self.dataset, self.d = cfg, dataset, d
        self.path = out / "eval_curve.jsonl"
        n, k = len(dataset), cfg.train.eval_samples
        self.indices = None if not k or k >= n else [round(i * (n - 1) / max(k - 1, 1)) for i in range(k)]
        if d.main and self.path.exists():
            truncate_jsonl(self.path, -1 if resume_step is None else resume_step)

    def record(self, step: int, model) -> None:
        if not self.d.main:
            return
        from train.evaluate import evaluate
        res = evaluate(unwrap(model), self.dataset, self.cfg.eval, self.d.device, indices=self.indices)
        rec = {"step": step, "samples": res["protocol"]["samples"]}
        for mode in ("metric", "median"):
            m = res[mode]["mean"]
            rec.update({f"{mode}_{k}": m[k] for k in ("abs_rel", "sq_rel", "rmse", "a1") if k in m})
        rec["scale"] = res["metric"]["mean"].get("scale")
        with open(self.path, "a") as f:
            f.write(json.dumps(rec) + "\n")
        print(f"eval @ {step}: metric Abs Rel {rec.get('metric_abs_rel', float('nan')):.3f} d1 "
              f"{rec.get('metric_a1', float('nan')):.3f} | median Abs Rel {rec.get('median_abs_rel', float('nan')):.3f}",
              flush=True)


# ---------------------------------------------------------------- guards

class RunFolderError(RuntimeError):
    """The run folder already holds a run and neither --resume nor --overwrite was given."""


class NonFiniteError(RuntimeError):
    """A training step gave a non-finite loss or gradient (``train.on_nonfinite=stop``)."""


RUN_FILES = ("config.json", "metrics.jsonl", "eval_curve.jsonl", "timing.json", "checkpoints", "tb", "eval")


def existing_run(out: Path) -> List[str]:
    """The files of a previous run in ``out`` that a new run would lose: logged steps or
    checkpoints (empty: none; a config.json alone, of a run that failed before its first step,
    does not count)."""
    m = out / "metrics.jsonl"
    found = ["metrics.jsonl"] if m.is_file() and m.stat().st_size > 0 else []
    ck = out / "checkpoints"
    if ck.is_dir() and any(p.suffix == ".pt" for p in ck.iterdir()):
        found.append("checkpoints/")
    return found


def clear_run(out: Path) -> None:
    """Delete a previous run's files (only those a run writes: config, metrics, timing,
    checkpoints, TensorBoard logs, evaluation)."""
    import shutil
    for name in RUN_FILES:
        p = out / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def nonfinite_flag(loss: Tensor, params: List[Tensor]) -> Tensor:
    """0-dim float on the loss's device (the fused Adam's ``found_inf``): 1 if the loss or any
    gradient is NaN/inf, without a host
    sync. One fused pass over the gradients (their 2-norms: read-only, ~5x faster on the CPU than
    an elementwise check); a gradient whose norm overflows float32 counts as non-finite too."""
    bad = ~torch.isfinite(loss.detach().float()).all()
    grads = [p.grad for p in params if p.grad is not None]
    if grads:
        bad = bad | ~torch.isfinite(torch.stack(torch._foreach_norm(grads)).float()).all()
    return bad.float()


def nonfinite_report(step: int, batch: Optional[Dict[str, Tensor]], loss: float, terms: Dict[str, float], model,
                     d: Dist) -> str:
    """What went non-finite at ``step``: the samples, the terms, else the parameters whose gradient did,
    and any non-finite input of the batch. ``batch`` / ``model`` None: a step found non-finite after
    later steps ran (values read at the next log line on a GPU), of which only the values are known."""
    if batch is None:
        where = "samples not kept: the values were read at a later log line"
    else:
        idx = batch["index"].flatten().tolist() if "index" in batch else "?"
        where = f"samples {idx}"
    where += f" of rank {d.rank}" if d.world > 1 else ""
    bad_terms = [f"{k}={v}" for k, v in terms.items() if not math.isfinite(v)]
    if bad_terms or not math.isfinite(loss):
        what = f"loss {loss}; non-finite terms: {', '.join(bad_terms) or 'none (the total only)'}"
    elif model is None:
        what = f"finite loss {loss:.6g} but a non-finite gradient"
    else:
        names = [n for n, p in unwrap(model).named_parameters()
                 if p.grad is not None and not bool(torch.isfinite(p.grad.norm()))]
        what = (f"finite loss {loss:.6g} but a non-finite gradient in {len(names)} parameter tensor(s): "
                f"{', '.join(names[:4])}{' ...' if len(names) > 4 else ''}")
    inputs = [k for k, v in (batch or {}).items() if torch.is_tensor(v) and v.is_floating_point()
              and not bool(torch.isfinite(v).all())]
    hint = (f"; non-finite inputs in the batch: {', '.join(inputs)} (check the dataset: python -m train.data.check DIR)"
            if inputs else "")
    return f"step {step} ({where}): {what}{hint}"


# ---------------------------------------------------------------- the loop

def train_step(model, objective: Objective, opt, params: List[Tensor], batch: Dict[str, Tensor], fused: bool,
               amp: bool = False, gt_motion: bool = False, distributed: bool = False):
    """One optimiser step on ``batch`` (on its device): forward, objective, backward, the
    non-finite flag and the update. On a GPU (``fused``: the fused Adam, whose ``found_inf`` skips
    a non-finite step on the device) nothing here waits for the device: no host sync.
    Returns ``(loss, terms, aux, depth, motion, bad)``, all still on the device."""
    with torch.autocast("cuda", dtype=torch.bfloat16, enabled=amp):
        disp, depth, motion = model(batch["images_aug"], batch["K"])
    if gt_motion:
        motion = batch["gt_body_motion"]
    loss, terms, aux = objective(batch, disp, depth, motion)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    bad = nonfinite_flag(loss, params)
    if distributed:   # every rank skips the same steps (a NaN loss may be one rank's alone)
        dist.all_reduce(bad, op=dist.ReduceOp.MAX)
    if fused:
        opt.found_inf = bad          # the fused step leaves weights and state alone when set
        opt.step()
    elif not bool(bad):              # CPU: reading the flag costs no device sync
        opt.step()
    return loss, terms, aux, depth, motion, bad


def train(cfg: Config, dataset, resume: bool = False, stop_after: Optional[int] = None, die_after: Optional[int] = None,
          d: Optional[Dist] = None, log: bool = True, val_dataset=None, overwrite: bool = True) -> List[Dict[str, float]]:
    """Train on ``dataset`` (SAMPLE_SPEC items); returns this run's per-step records.

    ``val_dataset`` with ``train.eval_every > 0``: the held-out metrics every that many steps
    (and at the last step) into ``<out>/eval_curve.jsonl``, the learning curve.

    ``resume``: continue the run in ``train.out`` from its newest intact checkpoint (from step 0
    if it has none yet); only the keys of :data:`train.config.RESUME_CHANGEABLE` may differ from
    the run's saved config (others raise :class:`ConfigError`). Without ``resume``, a previous
    run in ``train.out`` is cleared (``overwrite``, the default of this function) or refused
    with :class:`RunFolderError` (``overwrite=False``, what the CLI does without ``--overwrite``).
    ``stop_after``: return after that many steps in this call (checkpointing first);
    ``die_after``: hard-exit the process after that step (tests of kill + resume)."""
    cfg.validate()
    d = d or setup_distributed(cfg.train.device)
    t = cfg.train
    if t.threads:
        torch.set_num_threads(t.threads)
    if t.deterministic and d.device.type == "cpu":
        # Exact CPU resume. (On GPUs deterministic kernels cost speed; resume there is close, not bitwise.)
        torch.use_deterministic_algorithms(True, warn_only=True)
    out = Path(t.out)
    state, resume_from = None, None
    if resume:
        found = load_latest(out)
        if found is not None:
            state, resume_from = found
            saved = state["config"]
        elif (out / "config.json").is_file():
            saved = Config.load(str(out / "config.json")).to_dict()
            if d.main:
                print(f"train: --resume: {out} has no checkpoint yet; starting from step 0", file=sys.stderr, flush=True)
        else:
            raise FileNotFoundError(f"--resume: {out} holds no run (no checkpoints/last.pt, no config.json)")
        changed = resume_changes(saved, cfg)
        if changed:
            raise ConfigError(f"--resume of {out}: these values differ from the run's saved config: "
                              f"{'; '.join(changed)}. A resumed run keeps the settings its weights, optimiser "
                              f"state and sample order were made with; start a new run (another --out, or "
                              f"--overwrite) to change them. A resume may change only: "
                              f"{', '.join(k.rstrip('.') + ('.*' if k.endswith('.') else '') for k in RESUME_CHANGEABLE)}")
    else:
        previous = existing_run(out)
        if previous and not overwrite:
            raise RunFolderError(f"{out} already holds a run ({', '.join(previous)}); continue it with --resume, "
                                 f"or pass --overwrite to delete it and start again, or choose another --out")
    if d.world > 1:
        dist.barrier()   # every rank has looked at the folder before rank 0 changes it
    rig = dataset.rig
    steps_per_epoch = len(dataset) // (t.batch_size * d.world)
    if steps_per_epoch == 0:
        raise ValueError(f"dataset has {len(dataset)} samples: fewer than one global batch "
                         f"(train.batch_size={t.batch_size} x {d.world} processes)")
    total = t.max_steps if t.max_steps is not None else t.epochs * steps_per_epoch
    torch.manual_seed(t.seed)
    random.seed(t.seed)
    np.random.seed(t.seed)
    model, opt, sched = build(cfg, rig, d, steps_per_epoch)
    objective = Objective(rig, cfg.objective)
    if t.cuda_graph:
        if d.device.type != "cuda":
            raise ValueError(f"train.cuda_graph needs a CUDA device; this run is on {d.device}")
        objective = GraphedObjective(objective)
    step = 0
    skipped = 0     # updates skipped for a non-finite loss or gradient (train.on_nonfinite=skip)
    if state is not None:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        step = state["step"]
        skipped = int(state.get("nonfinite_skipped", 0))
        set_rng_state(state["rng"])
        if d.main and resume_from.name != "last.pt":
            print(f"train: resuming from {resume_from} (step {step})", file=sys.stderr, flush=True)
    if d.main:
        if not resume:
            clear_run(out)
        out.mkdir(parents=True, exist_ok=True)
        stale = remove_stale_temporaries(out)
        stale += remove_stale_temporaries(out / "checkpoints") if (out / "checkpoints").is_dir() else []
        if stale and log:
            print(f"train: removed {len(stale)} temporary file(s) of interrupted writes", file=sys.stderr)
        cfg.save(str(out / "config.json"))
    params = [p for p in model.parameters() if p.requires_grad]
    fused = d.device.type == "cuda"
    # A skipped step must not leave its batch in the normalisation statistics either: the buffers
    # are copied before each forward (one fused copy) and put back when the step is skipped.
    buffers = list(model.buffers()) if t.on_nonfinite == "skip" else []
    saved_buffers = [b.clone() for b in buffers]
    if d.world > 1:
        kw = {"device_ids": [d.local_rank]} if d.device.type == "cuda" else {}
        model = torch.nn.parallel.DistributedDataParallel(model, **kw)
    logger = Logger(out, d.main and log, step if state is not None else None, total, taus=cfg.objective.taus)
    curve = (EvalCurve(out, cfg, val_dataset, d, step if state is not None else None)
             if val_dataset is not None and t.eval_every else None)
    if d.main and log and objective.dropped:
        for k, v in objective.dropped.items():
            print(f"train: {v}: term dropped", flush=True)
    amp = t.amp and d.device.type == "cuda"
    model.train()
    history = []
    done_here = 0
    t_start = time.time()
    step_seconds = []   # wall time of each step, data loading included (on a GPU: launch time between syncs)
    pending = []        # steps whose logged values are still on the device
    t_step = t_start
    while step < total:
        epoch, k0 = divmod(step, steps_per_epoch)
        batches = epoch_batches(len(dataset), t.batch_size, d.world, d.rank, t.seed, epoch)[k0:]
        loader = torch.utils.data.DataLoader(dataset, batch_sampler=batches, collate_fn=collate,
                                             num_workers=cfg.data.num_workers, pin_memory=d.device.type == "cuda",
                                             # own generator: creating the iterator must not draw from the global RNG
                                             generator=torch.Generator().manual_seed(t.seed * 7919 + epoch))
        for batch in loader:
            batch = expand_compact(to_device(batch, d.device))
            if buffers:
                torch._foreach_copy_(saved_buffers, buffers)
            loss, terms, aux, depth, motion, bad = train_step(model, objective, opt, params, batch, fused, amp,
                                                              t.gt_motion, d.world > 1)
            sched.step()
            step += 1
            done_here += 1
            lr = opt.param_groups[0]["lr"]
            # The step's values stay on the device until the next log line (GPU): no host sync per step.
            extra = []
            if motion is not None:
                # Diagnostics: predicted vs true body translation per frame (the temporal terms'
                # scale follows the pose; a drift here is a depth-scale drift).
                extra.append(("pose_t", motion.detach()[..., :3, 3].norm(dim=-1).mean()))
                if "gt_body_motion" in batch:
                    extra.append(("pose_t_gt", batch["gt_body_motion"][..., :3, 3].norm(dim=-1).mean()))
            vals = torch.stack([loss.detach().float()] + [v.detach().float() for v in terms.values()]
                               + [v.float() for _, v in extra] + [bad])
            if buffers and fused:   # a skipped step's batch leaves the normalisation statistics alone
                for b, saved in zip(buffers, saved_buffers):
                    b.copy_(torch.where(bad > 0, saved, b))
            pending.append((step, epoch, lr, d.mean(vals), [k for k, _ in extra]))
            now = time.time()
            step_seconds.append(now - t_step)
            t_step = now
            out_of_time = t.max_minutes is not None and time.time() - t_start > 60 * t.max_minutes
            if d.world > 1 and t.max_minutes is not None:   # every rank stops at the same step
                flag = torch.tensor(float(out_of_time), device=d.device)
                dist.all_reduce(flag, op=dist.ReduceOp.MAX)
                out_of_time = bool(flag > 0)
            last = step == total or (stop_after is not None and done_here >= stop_after) or out_of_time
            if not fused or last or step % t.log_every == 0 or step == 1 or step % t.ckpt_every == 0 \
                    or (t.image_every and step % t.image_every == 0) or (curve is not None and step % t.eval_every == 0):
                rows = torch.stack([v for *_, v, _ in pending]).tolist()   # one host sync for all of them
                for (k, ep, lr_k, _, extra_names), row in zip(pending, rows):
                    went_bad = row.pop() > 0
                    n_terms = len(terms)
                    logged = dict(zip(terms, row[1:1 + n_terms]))
                    rec = {"step": k, "loss": row[0], **logged}
                    if went_bad:
                        report = nonfinite_report(k, batch if k == step else None, row[0], logged,
                                                  model if k == step else None, d)
                        if t.on_nonfinite == "stop":
                            logger.close()
                            raise NonFiniteError(f"non-finite loss or gradient at {report}. Nothing of that step was "
                                                 f"applied or saved; the last checkpoint is intact. "
                                                 f"(train.on_nonfinite=skip skips such steps instead.)")
                        skipped += 1
                        rec["skipped"] = 1
                        if buffers and not fused:
                            torch._foreach_copy_(buffers, saved_buffers)
                        if d.main and log:
                            print(f"train: update skipped (non-finite): {report}", file=sys.stderr, flush=True)
                    history.append(rec)
                    pose = dict(zip(extra_names, row[1 + n_terms:]))
                    rec.update(pose)
                    logged.update(pose)
                    if went_bad:
                        logged["skipped"] = 1
                    logger.step(k, ep, row[0], logged, lr_k, k % t.log_every == 0 or k == 1 or k == total)
                pending.clear()
            if d.main and log and t.image_every and (step % t.image_every == 0 or step == 1):
                logger.images(step, batch, depth[0].detach(), aux,
                              warped_sources(objective, batch, depth[0].detach(), motion.detach()) if motion is not None else None)
            if out_of_time and d.main and log:
                print(f"train: wall-clock cap of {t.max_minutes} min reached at step {step}/{total}", flush=True)
            if out_of_time:
                stop_after = done_here
            if d.main and (step % t.ckpt_every == 0 or last):
                save_checkpoint(out, model, opt, sched, step, cfg, keep_step_file=True,
                                extra={"nonfinite_skipped": skipped}, rig=rig)
            if d.world > 1 and (step % t.ckpt_every == 0 or last):
                dist.barrier()
            if curve is not None and (step % t.eval_every == 0 or last):
                curve.record(step, model)
            if die_after is not None and step >= die_after:
                os._exit(17)  # a hard kill: no cleanup, nothing flushed beyond what is on disk
            if last:
                break
        if stop_after is not None and done_here >= stop_after:
            break
    logger.close()
    if d.main and log:
        write_timing(out, d, t.batch_size, step_seconds)
        if skipped:
            print(f"train: {skipped} update(s) skipped for a non-finite loss or gradient "
                  f"(steps marked \"skipped\" in {out / 'metrics.jsonl'})", file=sys.stderr, flush=True)
    return history


def write_timing(out: Path, d: Dist, batch_size: int, step_seconds: List[float]) -> None:
    """<out>/timing.json: per-step wall times of this call (train.experiments.scaling reads throughput from it)."""
    from train.data.format import write_json_atomic   # here: that module needs Pillow, training does not
    write_json_atomic(out / "timing.json", {
        "world": d.world, "batch_size": batch_size, "device": str(d.device),
        "device_name": torch.cuda.get_device_name(d.device) if d.device.type == "cuda" else "cpu",
        "step_seconds": step_seconds})


# ---------------------------------------------------------------- CLI

def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m train.train", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", help="JSON config (train.config.Config) or a preset name; defaults otherwise")
    p.add_argument("--preset", help="preset of train/configs (e.g. paper_synthetic, ddad, nuscenes, kitti) applied "
                                    "over --config / the defaults; sets the dataset factory unless given")
    p.add_argument("--out", help="run folder (train.out)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config value, e.g. objective.w_sdc=0 (repeatable)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its newest intact checkpoint (its config.json; only "
                        "schedule-length, logging and device keys may be changed with --set)")
    p.add_argument("--overwrite", action="store_true",
                   help="delete the run already in --out (checkpoints, metrics, config, logs) and start again")
    p.add_argument("--dataset-factory", help="module:function(cfg, split) returning the training dataset")
    p.add_argument("--eval", action="store_true", help="evaluate on the validation split at the end")
    p.add_argument("--die-after-step", type=int, help=argparse.SUPPRESS)
    return p.parse_args(argv)


def main(argv=None):
    errors = (ConfigError, RunFolderError, CheckpointError, NonFiniteError, FileNotFoundError)
    try:
        from train.data.format import DatasetError   # needs Pillow; a factory dataset may not
        errors += (DatasetError,)
    except ImportError:
        pass
    try:
        return _main(argv)
    except errors as e:
        sys.exit(f"train: error: {e}")


def _main(argv=None):
    args = parse_args(argv)
    if args.resume and args.overwrite:
        raise ConfigError("--resume and --overwrite contradict each other: continue the run, or delete it")
    from train.configs import apply_preset, config_or_preset
    cfg, presets = config_or_preset(args.config, args.preset)
    if args.resume and args.config is None and args.out and (Path(args.out) / "config.json").exists():
        cfg = Config.load(str(Path(args.out) / "config.json"))
    for name in presets:
        factory = apply_preset(cfg, name)
        args.dataset_factory = args.dataset_factory or factory
    if args.out:
        cfg.train.out = args.out
    apply_overrides(cfg, args.set)
    cfg.validate()
    if not args.resume and not args.overwrite and existing_run(Path(cfg.train.out)):
        train_out = Path(cfg.train.out)
        raise RunFolderError(f"{train_out} already holds a run ({', '.join(existing_run(train_out))}); continue it "
                             f"with --resume, or pass --overwrite to delete it and start again, or choose another --out")
    if cfg.train.threads is None and cfg.train.device != "cuda":
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // int(os.environ.get("LOCAL_WORLD_SIZE", "1"))))
    d = setup_distributed(cfg.train.device)
    ds = load_dataset(cfg, cfg.data.split_train, args.dataset_factory)
    val = load_dataset(cfg, cfg.data.split_val, args.dataset_factory) if args.eval or cfg.train.eval_every else None
    train(cfg, ds, resume=args.resume, die_after=args.die_after_step, d=d, val_dataset=val, overwrite=args.overwrite)
    if args.eval and d.main:
        from train.evaluate import evaluate_checkpoint
        evaluate_checkpoint(str(Path(cfg.train.out) / "checkpoints" / "last.pt"), val, cfg.eval,
                            str(Path(cfg.train.out) / "eval"))
    if dist.is_initialized():
        dist.destroy_process_group()


if __name__ == "__main__":
    main()
