"""Throughput of the training data pipeline against what the training step consumes.

    python -m train.experiments.data_bench --data DIR --height 384 --width 640 --batch 8 \\
        --workers 0,2,4,8 [--step-json benchmarks/results/training/train_step-DEVICE.json] [--out DIR]

Three measurements of the training split of ``DIR`` (a generated or converted rig dataset):

* ``parts``: milliseconds per sample spent in each part of ``RigDataset.__getitem__`` (PNG decode
  per kind, resizing, LiDAR projection, augmentation), in this process, for the training
  loop's compact samples (uint8, jitter drawn only), the same as float32 (jitter applied on the
  CPU), and with the evaluation targets (dense depth, LiDAR depth, dynamic flags) as well;
* ``loader``: samples/s of compact samples through ``torch.utils.data.DataLoader`` with each
  ``--workers`` count (persistent workers, ``--prefetch`` batches each, pinned memory on a GPU),
  after one batch of warm-up, over ``--batches`` batches; float32 samples at the last count;
  the same compact samples read through a filled decoded-frame cache (``RigDataset``'s
  ``decode_cache``, ``data.decode_cache``; filled once first, its time reported);
  on a GPU also the time of :func:`train.data.loader.expand_compact` per batch;
* ``need``: the samples/s the training step consumes at ``--batch``: ``batch / step seconds``
  from ``--step-seconds`` or the ``step`` row of a ``train.experiments.benchmark`` JSON; the
  loader should deliver at least twice that.

Writes ``data_bench.json`` and ``data_bench.md`` into ``--out``.
"""
from __future__ import annotations

import argparse
import cProfile
import json
import os
import platform
import pstats
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional

import torch
from torch.utils.data import DataLoader

from train.data import format as fmt
from train.data import loader as loader_mod
from train.data import render as render_mod

#: The parts of a sample reported by ``parts``: label -> (module, function name).
PARTS = {
    "json": (fmt, "read_json"),
    "image png": (fmt, "read_image_u8"),
    "prior png": (fmt, "read_prior_levels"),
    "label png": (fmt, "read_label"),
    "depth png": (fmt, "read_depth"),
    "lidar npy": (fmt, "read_lidar"),
    "resize": (loader_mod, "resize"),
    "resize depth": (loader_mod, "resize_depth"),
    "lidar projection": (render_mod, "points_to_camera_depth"),
    "augment": (loader_mod.ColourAugment, "__call__"),
    "decoded-frame read": (loader_mod, "_read_cached_frame"),
}


def _code_key(obj, name):
    fn = getattr(obj, name)
    code = fn.__code__
    return code.co_filename, code.co_firstlineno, code.co_name


def sample_parts(ds, indices: List[int]) -> Dict[str, float]:
    """Milliseconds per sample in each of :data:`PARTS` and in total (cProfile's cumulative times,
    so a part's own callees count in it; the profiler's overhead is in ``total`` too)."""
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    for i in indices:
        ds[i]
    prof.disable()
    wall = time.perf_counter() - t0
    stats = pstats.Stats(prof).stats
    out = {}
    for label, (obj, name) in PARTS.items():
        key = _code_key(obj, name)
        out[label] = 1e3 * (stats[key][3] if key in stats else 0.0) / len(indices)
    out["total"] = 1e3 * wall / len(indices)
    return out


def loader_rate(ds, batch: int, workers: int, batches: int, prefetch: int, pin: bool, seed: int = 0) -> Dict[str, float]:
    """Samples/s of a shuffled DataLoader over ``ds`` after one warm-up batch."""
    g = torch.Generator().manual_seed(seed)
    kw = dict(persistent_workers=True, prefetch_factor=prefetch) if workers > 0 else {}
    dl = DataLoader(ds, batch_size=batch, shuffle=True, drop_last=True, num_workers=workers,
                    pin_memory=pin, generator=g, **kw)
    it = iter(dl)
    t_first = time.perf_counter()
    next(it)
    first = time.perf_counter() - t_first
    n, t0 = 0, time.perf_counter()
    for _ in range(batches):
        try:
            next(it)
        except StopIteration:   # a short dataset: start another epoch
            it = iter(dl)
            next(it)
        n += batch
    dt = time.perf_counter() - t0
    del it, dl
    return {"workers": workers, "samples_per_s": n / dt, "first_batch_s": first, "batches": batches}


def step_seconds_from(path: Path, batch: int) -> Optional[float]:
    """The ``step`` seconds of the articu objective at ``batch`` in a train.experiments.benchmark JSON."""
    data = json.loads(path.read_text())
    for row in data.get("rows", []):
        if int(row.get("batch", -1)) == batch and row.get("objective_variant", "articu") == "articu" and "step_s" in row:
            return float(row["step_s"])
    return None


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="rig dataset folder")
    p.add_argument("--height", type=int, default=None, help="training height (default: stored)")
    p.add_argument("--width", type=int, default=None, help="training width (default: stored)")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--workers", default="0,2,4,8", help="comma-separated DataLoader worker counts")
    p.add_argument("--batches", type=int, default=10, help="timed batches per worker count")
    p.add_argument("--prefetch", type=int, default=2, help="batches prefetched per worker")
    p.add_argument("--parts-samples", type=int, default=4, help="samples profiled for the per-part times")
    p.add_argument("--val-sequences", type=int, default=1, help="held-out sequences left out (the training split)")
    p.add_argument("--step-seconds", type=float, default=None, help="seconds per training step at --batch")
    p.add_argument("--step-json", default=None, help="a train.experiments.benchmark JSON to read the step time from")
    p.add_argument("--threads", type=int, default=1, help="torch threads of this process (workers use 1)")
    p.add_argument("--out", default="runs/data_bench")
    p.add_argument("--decode-cache", default=None, help="decoded-frame cache folder (default: OUT/decode_cache)")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    root = Path(a.data)
    seqs = list(fmt.read_json(root / fmt.DATASET_JSON)["sequences"])
    train_seqs = seqs[:-a.val_sequences] if 0 < a.val_sequences < len(seqs) else seqs
    pin = torch.cuda.is_available()

    out = Path(a.out)
    cache = Path(a.decode_cache) if a.decode_cache else out / "decode_cache"

    def dataset(targets: bool, compact: bool, cached: bool = False):
        return loader_mod.RigDataset(root, a.height, a.width, augment=loader_mod.ColourAugment(),
                                     sequences=train_seqs, targets=targets, compact=compact,
                                     decode_cache=cache if cached else None)

    kinds = {"training (compact)": (False, True), "training, float32": (False, False),
             "with evaluation targets": (True, False), "compact, decoded-frame cache": (False, True, True)}
    ds = dataset(False, True)
    cached = dataset(False, True, True)
    t0 = time.perf_counter()
    for i in range(len(cached)):   # fills the cache: every frame of the split decoded once
        cached[i]
    fill_s = time.perf_counter() - t0
    n_parts = min(a.parts_samples, len(ds))
    idx = [round(i * (len(ds) - 1) / max(1, n_parts - 1)) for i in range(n_parts)]
    dataset(True, False)[idx[0]], ds[idx[0]]     # warm the file cache and lazy imports
    parts = {k: sample_parts(dataset(*v), idx) for k, v in kinds.items()}
    workers = [int(w) for w in a.workers.split(",")]
    rates = [dict(loader_rate(ds, a.batch, w, a.batches, a.prefetch, pin), samples="compact") for w in workers]
    rates.append(dict(loader_rate(dataset(False, False), a.batch, workers[-1], a.batches, a.prefetch, pin),
                      samples="float32"))
    rates += [dict(loader_rate(cached, a.batch, w, a.batches, a.prefetch, pin), samples="compact, cached")
              for w in workers]
    expand_ms = None
    if torch.cuda.is_available():   # the compact batch's expansion on the device, per batch
        batch = next(iter(DataLoader(ds, batch_size=a.batch, pin_memory=True)))
        batch = {k: v.cuda(non_blocking=True) for k, v in batch.items()}
        for _ in range(3):
            loader_mod.expand_compact(batch)
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(10):
            loader_mod.expand_compact(batch)
        torch.cuda.synchronize()
        expand_ms = 1e3 * (time.perf_counter() - t0) / 10
    step_s = a.step_seconds
    if step_s is None and a.step_json:
        step_s = step_seconds_from(Path(a.step_json), a.batch)
    need = a.batch / step_s if step_s else None
    result = {"data": str(root), "height": ds.height, "width": ds.width, "cameras": ds.rig.n_cams,
              "slots": len(ds.slot_offsets), "samples": len(ds), "batch": a.batch, "parts_ms": parts,
              "loader": rates, "cache_fill_s": fill_s, "cache_frames": sum(s["n_frames"] for s in ds.sequences),
              "expand_on_device_ms": expand_ms, "step_seconds": step_s, "need_samples_per_s": need,
              "cpus": os.cpu_count(), "host": platform.processor() or platform.machine(),
              "torch": torch.__version__, "command": "python -m train.experiments.data_bench "
              + " ".join(sys.argv[1:] if argv is None else argv)}
    out.mkdir(parents=True, exist_ok=True)
    fmt.write_text_atomic(out / "data_bench.json", json.dumps(result, indent=1))
    lines = [f"# Data pipeline: {ds.rig.n_cams} cameras x {len(ds.slot_offsets)} slots at {ds.height}x{ds.width}, "
             f"batch {a.batch}, {os.cpu_count()} CPUs", "",
             "Milliseconds per sample (cProfile, cumulative, one process):", "",
             "| part | " + " | ".join(parts) + " |", "|---|" + "---|" * len(parts)]
    for label in list(PARTS) + ["total"]:
        lines.append(f"| {label} | " + " | ".join(f"{parts[k][label]:.1f}" for k in parts) + " |")
    lines += ["", "| samples | DataLoader workers | samples/s | first batch (s) |", "|---|---|---|---|"]
    for r in rates:
        lines.append(f"| {r['samples']} | {r['workers']} | {r['samples_per_s']:.2f} | {r['first_batch_s']:.2f} |")
    lines += ["", f"Filling the decoded-frame cache (one pass over the {len(ds)} samples, "
                  f"{result['cache_frames']} frames): {fill_s:.1f} s."]
    if expand_ms is not None:
        lines += ["", f"Expanding a compact batch on the GPU (uint8 -> float32, colour jitter): {expand_ms:.2f} ms."]
    if need:
        for kind in ("compact", "compact, cached"):
            best = max(r["samples_per_s"] for r in rates if r["samples"] == kind)
            lines += ["", f"The step consumes {need:.1f} samples/s ({step_s:.3f} s per step at batch {a.batch}); "
                          f"the best loader of {kind} samples delivers {best:.1f} samples/s = {best / need:.2f}x that "
                          "(target >= 2x)."]
    fmt.write_text_atomic(out / "data_bench.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
