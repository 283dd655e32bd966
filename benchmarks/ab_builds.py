"""One op in two builds of the extension, timed in alternating processes: the photometric
loss (default) or PNC (``--op pnc``: normal_consistency over the full context set with MVRC).

A kernel change is measured against the build before it on the same machine in one run: each
round starts one process per build (order A B, then B A, ...), so load from other work on a
shared host falls on both. Every process also hashes its outputs and gradients; the table says
whether the two builds computed the same bits.

    python -m benchmarks.ab_builds --snapshot /tmp/base     # before the change: keep this build
    # ... change the kernels, rebuild ...
    python -m benchmarks.ab_builds --a /tmp/base --b . --label warp_cache --size 64x112 --size 128x224
    # -> benchmarks/results/ops/<op>-<device>-<N>threads-ab-<label>.{md,json}
    # --device cuda: the same on the GPU (wall seconds after synchronising; no thread count in the name)

A build is a folder holding an ``articu_ops`` package with its compiled ``_C*.so``. A snapshot
drops the binary's debug info; a snapshot under the tree's ignored ``build/`` can travel to the
GPU machine with the device call's ``carry``.
"""
import argparse
import glob
import hashlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

import torch

from benchmarks import harness

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def snapshot(dest: str) -> None:
    """Copies the importable articu_ops package, binary included, to dest/articu_ops."""
    import articu_ops

    src = os.path.dirname(articu_ops.__file__)
    if not glob.glob(os.path.join(src, "_C*.so")):
        raise SystemExit(f"{src} has no compiled _C*.so: build the extension first")
    target = os.path.join(dest, "articu_ops")
    if os.path.exists(target):
        raise SystemExit(f"--snapshot: {target} exists; give an empty folder")
    shutil.copytree(src, target, ignore=shutil.ignore_patterns("__pycache__"))
    # Without debug info the binary is ~8 MB instead of ~70: small enough to carry to a GPU machine.
    if shutil.which("strip"):
        for so in glob.glob(os.path.join(target, "_C*.so")):
            subprocess.run(["strip", "--strip-debug", so], check=True)
    print(f"snapshot of {src} in {target}")


# op -> the articu_ops function (also the result's name), called with its workload's arguments.
OPS = {"photometric": "photometric_loss", "pnc": "normal_consistency"}


def workload(op: str, H: int, W: int, device: str, dt: torch.dtype) -> dict:
    if op == "pnc":
        from benchmarks.geometric_consistency import workload as consistency_workload

        return consistency_workload("pnc", H, W, device, dt)
    from benchmarks.photometric_loss import paper_workload

    return paper_workload(H, W, device, dt)


def worker(H: int, W: int, dtype: str, reps: int, threads: int, save: str = "", device: str = "cpu",
           op: str = "photometric") -> dict:
    import articu_ops

    torch.set_num_threads(threads)
    dt = {"float32": torch.float32, "float64": torch.float64}[dtype]
    a = workload(op, H, W, device, dt)
    a["target_depth"].requires_grad_()
    a["src_T_tgt"].requires_grad_()
    op_fn = getattr(articu_ops, OPS[op])

    def forward():
        return op_fn(**a)

    # Uneven weights, so that every pixel's gradient path is exercised; made once, on the loss's device.
    shape = forward()[0].shape
    w = torch.linspace(0.5, 1.5, shape.numel(), dtype=dt, device=device).view(shape)

    def forward_backward():
        return torch.autograd.grad((forward()[0] * w).sum(), (a["target_depth"], a["src_T_tgt"]))

    outputs = {k: [t.detach().cpu() for t in v] for k, v in (("forward", forward()), ("gradients", forward_backward()))}
    if save:
        torch.save(outputs, save)
    digests = {}
    for name, ts in outputs.items():
        digest = hashlib.sha256()
        for t in ts:
            digest.update(t.detach().contiguous().numpy().tobytes())
        digests[name] = digest.hexdigest()
    # On the CPU, CPU seconds of this process (one thread): other work on a shared host delays a
    # call but does not add to them. On a GPU, wall seconds to the end of the call's kernels.
    times = {"forward": [], "forward+backward": []}
    wall = {"forward": [], "forward+backward": []}
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    for _ in range(reps):
        for name, fn in (("forward", forward), ("forward+backward", forward_backward)):
            sync()
            t0, w0 = time.process_time(), time.perf_counter()
            fn()
            sync()
            wall[name].append(time.perf_counter() - w0)
            times[name].append(wall[name][-1] if device == "cuda" else time.process_time() - t0)
    return {"module": articu_ops.__file__, "sha256": digests, "min_s": {k: min(v) for k, v in times.items()},
            "min_wall_s": {k: min(v) for k, v in wall.items()}, "groups": int(a["groups"].shape[0]),
            "contexts": int(a["contexts"].shape[0]), "mvrc": int(a["mvrc"].shape[0])}


def max_rel_difference(path_a: str, path_b: str) -> dict:
    """Largest |B - A| / max|A| of each output of the two builds' first calls."""
    a, b = torch.load(path_a), torch.load(path_b)
    names = {"forward": ("loss", "valid", "selection"), "gradients": ("grad_depth", "grad_pose")}
    out = {}
    for group, labels in names.items():
        for label, x, y in zip(labels, a[group], b[group]):
            x, y = x.detach().double(), y.detach().double()
            scale = x.abs().max().clamp_min(1e-300)
            out[label] = float((y - x).abs().max() / scale) if x.numel() else 0.0
    return out


def run_worker(build: str, H: int, W: int, dtype: str, reps: int, threads: int, save: str = "",
               device: str = "cpu", op: str = "photometric") -> dict:
    env = {**os.environ, "PYTHONPATH": os.path.abspath(build) + os.pathsep + ROOT}
    cmd = [sys.executable, "-m", "benchmarks.ab_builds", "--worker", f"{H}x{W}", "--dtype", dtype,
           "--reps", str(reps), "--threads", str(threads), "--device", device, "--op", op] + (
               ["--save", save] if save else [])
    # cwd is the build: `python -m` puts it first on sys.path.
    out = subprocess.run(cmd, env=env, cwd=os.path.abspath(build), capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"worker for {build} failed:\n{out.stderr[-3000:]}")
    res = json.loads(out.stdout.strip().splitlines()[-1])
    want = os.path.realpath(os.path.join(build, "articu_ops"))
    if os.path.dirname(os.path.realpath(res["module"])) != want:
        raise SystemExit(f"worker for {build} imported {res['module']}, not the build's own package")
    return res


def render(res: dict) -> str:
    e = res["env"]
    op = res.get("op", "photometric")
    what = ("the paper workload (`benchmarks.photometric_loss.paper_workload`: 10 cameras, every context type, "
            "MVRC)") if op == "photometric" else (
        "PNC on the paper workload's rows (`benchmarks.geometric_consistency.workload('pnc')`: 10 cameras, every "
        "context type, MVRC; prior normals without gradient)")
    lines = [f"# {OPS[op]}: build A vs build B ({res['label']}), {e['device_name']}, {e['threads']} thread(s)",
             "", f"A: `{res['a']}`; B: `{res['b']}`. {what[0].upper() + what[1:]}, batch 1, {res['device']}. Seconds: "
             + ("wall seconds to the end of the call's kernels" if res["device"] == "cuda" else
                "CPU seconds of the process") + ", the median "
             f"over rounds of each process's best of {res['reps']} calls; rounds alternate the order of A and B. "
             "Wall: the same for wall-clock seconds. Same bits: whether every process computed the same outputs "
             "(forward: loss, valid, selection) and gradients (depth, pose); where not, the largest difference of "
             "B from A relative to A's largest value.", "",
             "| size | dtype | groups / rows / MVRC | pass | A (s) | B (s) | B / A | A spread | B spread | "
             "wall A / B (s) | same bits |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        same = "yes" if r["same"] else "no: " + ", ".join(f"{k} {v:.1e}" for k, v in r["max_rel_diff"].items())
        lines.append(f"| {r['size']} | {r['dtype']} | {r['groups']} / {r['contexts']} / {r['mvrc']} | {r['pass']} | "
                     f"{r['a_s']:.3f} | {r['b_s']:.3f} | {r['b_s'] / r['a_s']:.2f} | "
                     f"{r['a_min_s']:.3f}-{r['a_max_s']:.3f} | {r['b_min_s']:.3f}-{r['b_max_s']:.3f} | "
                     f"{r['a_wall_s']:.3f} / {r['b_wall_s']:.3f} | {same} |")
    lines += ["", f"Load average at the start {e['loadavg_start'][0]:.2f}, at the end {res['loadavg_end'][0]:.2f} "
              f"({os.cpu_count()} cores). Command: `{res['command']}`.", ""]
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--snapshot", metavar="DIR", help="copy the current build into DIR and stop")
    p.add_argument("--a", help="the build before the change (a folder holding articu_ops)")
    p.add_argument("--b", default=ROOT, help="the build after it (default: this tree)")
    p.add_argument("--label", default="", help="what changed, for the result's name")
    p.add_argument("--size", action="append", help="HxW (repeatable; default 64x112)")
    p.add_argument("--dtype", action="append", choices=("float32", "float64"), help="default float32")
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    p.add_argument("--op", choices=sorted(OPS), default="photometric")
    p.add_argument("--out", default=harness.OPS_RESULTS)
    p.add_argument("--worker", metavar="HxW", help=argparse.SUPPRESS)
    p.add_argument("--save", default="", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.snapshot:
        return snapshot(args.snapshot)
    if args.worker:
        H, W = (int(v) for v in args.worker.split("x"))
        print(json.dumps(worker(H, W, (args.dtype or ["float32"])[0], args.reps, args.threads, args.save,
                                args.device, args.op)))
        return None
    if not args.a:
        p.error("--a (the build to compare against) is required")
    if args.rounds < 1 or args.reps < 1:
        p.error("--rounds and --reps must be at least 1")
    sizes = [tuple(int(v) for v in s.split("x")) for s in (args.size or ["64x112"])]
    torch.set_num_threads(args.threads)
    env = harness.env_header(args.device)
    start = time.perf_counter()
    rows = []
    for H, W in sizes:
        for dtype in args.dtype or ["float32"]:
            runs = {"a": [], "b": []}
            with tempfile.TemporaryDirectory() as tmp:
                saved = {w: os.path.join(tmp, f"{w}.pt") for w in "ab"}
                for r in range(args.rounds):
                    for which in ("ab" if r % 2 == 0 else "ba"):
                        runs[which].append(run_worker(getattr(args, which), H, W, dtype, args.reps, args.threads,
                                                      saved[which] if r == 0 else "", args.device, args.op))
                diff = max_rel_difference(saved["a"], saved["b"])
            for pass_, part in (("forward", ("forward",)), ("forward+backward", ("forward", "gradients"))):
                same = all(len({x["sha256"][p] for x in runs["a"] + runs["b"]}) == 1 for p in part)
                ta = [x["min_s"][pass_] for x in runs["a"]]
                tb = [x["min_s"][pass_] for x in runs["b"]]
                rows.append({"size": f"{H}x{W}", "dtype": dtype, "pass": pass_, "a_s": statistics.median(ta),
                             "b_s": statistics.median(tb), "a_min_s": min(ta), "a_max_s": max(ta),
                             "b_min_s": min(tb), "b_max_s": max(tb), "a_all_s": ta, "b_all_s": tb,
                             "a_wall_s": statistics.median(x["min_wall_s"][pass_] for x in runs["a"]),
                             "b_wall_s": statistics.median(x["min_wall_s"][pass_] for x in runs["b"]), "same": same,
                             "max_rel_diff": {k: v for k, v in diff.items()
                                              if pass_ == "forward+backward" or k in ("loss", "valid", "selection")},
                             **{k: runs["a"][0][k] for k in ("groups", "contexts", "mvrc")}})
            print(f"{H}x{W} {dtype}: " + ", ".join(f"{r['pass']} {r['a_s']:.3f} -> {r['b_s']:.3f} s"
                                                   for r in rows[-2:]) + f", same bits: {same}", flush=True)
    res = {"env": env, "device": args.device, "op": args.op, "label": args.label, "a": args.a, "b": args.b, "rounds": args.rounds, "reps": args.reps,
           "rows": rows, "loadavg_end": os.getloadavg(),
           "command": "python -m benchmarks.ab_builds " + " ".join(argv if argv is not None else sys.argv[1:])}
    stem = harness.result_stem(args.out, OPS[args.op], args.device, "ab", args.label, threads=args.threads)
    harness.write_results(stem, res, render(res), time.perf_counter() - start)
    return res


if __name__ == "__main__":
    main()
