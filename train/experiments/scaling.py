"""Data-parallel scaling of the training driver: throughput at 1, 2, 4, 8 processes and the
agreement of a multi-process run's losses with one process on the same global batch.

    python -m train.experiments.scaling --out runs/scaling --procs 1,2,4,8 --height 384 --width 640 \\
        --steps 30 --warmup 5 --batch-size 1          # one GPU per process (torchrun, NCCL)
    python -m train.experiments.scaling --out runs/scaling_cpu --procs 1,2 --set train.device=cpu ...  # gloo

Every run is ``torchrun --standalone --nproc_per_node=N -m train.train`` with the same per-process
batch and the full objective; throughput = N x batch x (steps after the warm-up) / their wall
time, read from each run's ``timing.json`` (data loading included, the first ``--warmup`` steps
left out); efficiency = throughput(N) / (N x throughput(1)). The agreement check trains the
largest N with per-process batch b and one process with batch N x b for ``--agree-steps`` steps,
both with GroupNorm (BatchNorm statistics are per process by design), and reports the largest
relative difference of the per-step losses. The per-camera masked mean pools the valid pixels of
a process's batch, so the two runs differ by the spread of valid pixels between samples (about
1e-3 relative on the synthetic data), not only by rounding. NVLink multicast stays off (NCCL_NVLS_ENABLE=0 and
the like are set for every run). Writes ``scaling.json`` and ``scaling.md``.
"""
import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List

# The GPU machine's rule: a program using NVLink multicast can take a shared host's GPUs down.
NO_MULTICAST = {"NCCL_NVLS_ENABLE": "0", "TORCH_SYMM_MEM_DISABLE_MULTICAST": "1", "NVSHMEM_DISABLE_NVLS": "1"}


def run_training(out: Path, procs: int, batch: int, steps: int, common: List[str], threads: int) -> float:
    """One torchrun training; returns its wall time in seconds (raises on failure)."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={procs}",
           "-m", "train.train", "--out", str(out), "--overwrite", "--set", f"train.batch_size={batch}",
           "--set", f"train.max_steps={steps}", "--set", f"train.ckpt_every={steps}", "--set", "train.image_every=0",
           "--set", f"train.log_every={max(1, steps // 5)}"] + common
    env = dict(os.environ, **NO_MULTICAST, OMP_NUM_THREADS=str(threads))
    t0 = time.time()
    res = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({res.returncode}):\n{res.stderr[-4000:]}")
    return time.time() - t0


def throughput(run: Path, warmup: int) -> Dict[str, float]:
    t = json.loads((run / "timing.json").read_text())
    secs = t["step_seconds"][warmup:]
    if not secs:
        raise ValueError(f"{run}: {len(t['step_seconds'])} steps, none after a warm-up of {warmup}")
    samples = t["world"] * t["batch_size"] * len(secs)
    return {"world": t["world"], "batch_per_process": t["batch_size"], "device_name": t["device_name"],
            "timed_steps": len(secs), "s_per_step": sum(secs) / len(secs), "samples_per_s": samples / sum(secs)}


def losses(run: Path) -> List[float]:
    return [json.loads(l)["loss"] for l in (run / "metrics.jsonl").read_text().splitlines() if l]


def max_rel_diff(a: List[float], b: List[float]) -> float:
    if len(a) != len(b):
        raise ValueError(f"{len(a)} vs {len(b)} steps")
    return max(abs(x - y) / max(abs(y), 1e-12) for x, y in zip(a, b))


def table(res: dict) -> str:
    lines = [f"## Data-parallel scaling ({res['device_name']})", "", res["setup"], "",
             "| processes | batch / process | global batch | s / step | samples / s | efficiency |",
             "|---|---|---|---|---|---|"]
    for r in res["runs"]:
        lines.append(f"| {r['world']} | {r['batch_per_process']} | {r['world'] * r['batch_per_process']} | "
                     f"{r['s_per_step']:.3f} | {r['samples_per_s']:.2f} | {r['efficiency']:.2f} |")
    a = res.get("agreement")
    if a:
        lines += ["", f"Losses of {a['procs']} processes x batch {a['batch']} against 1 process x batch "
                      f"{a['procs'] * a['batch']} (GroupNorm, {a['steps']} steps): largest relative difference "
                      f"{a['max_rel_diff']:.2e} (step 1: {a['step1_rel_diff']:.2e})."]
    return "\n".join(lines) + "\n"


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m train.experiments.scaling", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True)
    p.add_argument("--procs", default="1,2,4,8", help="process counts; on GPUs those above the GPU count are skipped")
    p.add_argument("--height", type=int, default=384)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--data", default="data/synthetic_scaling", help="dataset folder (generated if missing)")
    p.add_argument("--sequences", type=int, default=3)
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--batch-size", type=int, default=1, help="per process")
    p.add_argument("--agree-steps", type=int, default=3, help="0: no agreement check")
    p.add_argument("--threads", type=int, default=None, help="CPU threads per process (default: cores / processes)")
    p.add_argument("--dataset-factory", help="passed to train.train (tests)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    a = p.parse_args(argv)
    import torch
    procs = [int(n) for n in a.procs.split(",") if n]
    gpus = torch.cuda.device_count()
    on_cpu = any(s.strip() == "train.device=cpu" for s in a.set) or gpus == 0
    if not on_cpu:
        procs = [n for n in procs if n <= gpus]
    if not procs or procs[0] != 1:
        raise SystemExit(f"--procs must start at 1 (the baseline); usable here: {procs} ({gpus} GPUs)")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    common = ["--set", f"data.height={a.height}", "--set", f"data.width={a.width}"]
    if a.dataset_factory:
        common += ["--dataset-factory", a.dataset_factory]
    else:
        from train.main import ensure_dataset
        ensure_dataset(Path(a.data), a.height, a.width, a.sequences, a.frames, os.cpu_count() or 1)
        common += ["--set", f"data.root={a.data}"]
    for s in a.set:
        common += ["--set", s]
    cores = os.cpu_count() or 1
    runs = []
    for n in procs:
        threads = a.threads or max(1, cores // n)
        wall = run_training(out / f"procs{n}", n, a.batch_size, a.steps, common, threads)
        r = throughput(out / f"procs{n}", a.warmup)
        r["wall_s"] = wall
        runs.append(r)
        print(f"scaling: {n} processes: {r['samples_per_s']:.2f} samples/s, {r['s_per_step']:.3f} s/step", flush=True)
    base = runs[0]["samples_per_s"]
    for r in runs:
        r["efficiency"] = r["samples_per_s"] / (r["world"] * base)
    res = {"device_name": runs[0]["device_name"], "runs": runs, "command": " ".join(sys.argv),
           "setup": (f"{a.height}x{a.width}, full objective, {a.steps} steps per run ({a.warmup} warm-up steps not "
                     f"timed), batch {a.batch_size} per process, `torchrun --standalone`; overrides: "
                     f"{' '.join(a.set) or 'none'}.")}
    if a.agree_steps and len(procs) > 1:
        n = procs[-1]
        gn = common + ["--set", "model.norm=group"]
        threads = a.threads or max(1, cores // n)
        run_training(out / f"agree_procs{n}", n, a.batch_size, a.agree_steps, gn, threads)
        run_training(out / "agree_procs1", 1, n * a.batch_size, a.agree_steps, gn, a.threads or cores)
        la, lb = losses(out / f"agree_procs{n}"), losses(out / "agree_procs1")
        res["agreement"] = {"procs": n, "batch": a.batch_size, "steps": a.agree_steps, "losses_ddp": la,
                            "losses_single": lb, "max_rel_diff": max_rel_diff(la, lb),
                            "step1_rel_diff": max_rel_diff(la[:1], lb[:1])}
    (out / "scaling.json").write_text(json.dumps(res, indent=2))
    (out / "scaling.md").write_text(table(res))
    print(table(res))


if __name__ == "__main__":
    main()
