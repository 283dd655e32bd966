"""CLI: python -m benchmarks.run --device cpu|cuda [--ops a,b] [--quick] [--threads N] [--out DIR].

Writes ``<ops>-<device>[-<N>threads][-quick].{md,json}`` (``all`` for every op) into --out,
by default benchmarks/results/ops (index: benchmarks/results/README.md).
"""
import argparse
import importlib
import os
import time

import torch

from benchmarks import harness

ALL_OPS = ("depth_to_normals", "reproject", "photometric_loss", "geometric_consistency", "icp", "pointwise",
           "smoothness", "normal_terms")
BUDGETS = {  # (device, quick) -> per-(impl, pass) timing budget
    ("cpu", False): harness.Budget(warmup=1, min_repeats=5, max_repeats=50, seconds=1.5),
    ("cpu", True): harness.Budget(warmup=1, min_repeats=3, max_repeats=10, seconds=0.2),
    ("cuda", False): harness.Budget(warmup=10, min_repeats=20, max_repeats=200, seconds=1.0),
    ("cuda", True): harness.Budget(warmup=3, min_repeats=5, max_repeats=20, seconds=0.2),
}


def _fmt(x, spec):
    return "–" if x is None else format(x, spec)


def render(rows, env) -> str:
    cuda = env["device"] == "cuda"
    head = ["op", "shape", "pass", "impl", "median ms", "min ms", "p90 ms"]
    head += ["peak MiB"] if cuda else []
    head += ["articu speedup"]
    lines = [
        f"**{env['device_name']}** · torch {env['torch']} · CUDA {env['cuda']} · threads {env['threads']}"
        f" · {env['date']} · commit {env['git_commit']}",
        f"load avg start/end {env['loadavg_start'][0]:.2f}/{env['loadavg_end'][0]:.2f} · wall {env['wall_s']:.0f}s",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "|".join("---" for _ in head) + "|",
    ]
    for r in rows:
        cells = [r["op"], r["shape"], r["pass"], r["impl"]]
        if "error" in r or "skipped" in r:
            msg = f"error: {r['error']}" if "error" in r else f"skipped ({r['skipped']})"
            cells += [msg.replace("|", "/")] + [""] * (len(head) - 5)
        else:
            cells += [_fmt(r["median_ms"], ".3f"), _fmt(r["min_ms"], ".3f"), _fmt(r["p90_ms"], ".3f")]
            cells += [_fmt(r["peak_mib"], ".1f")] if cuda else []
            if r["impl"] == "articu":
                sp = [f"{r[k]:.2f}x vs {k[11:]}" for k in sorted(r) if k.startswith("speedup_vs_")]
                cells.append(", ".join(sp) or "–")
            else:
                cells.append(_fmt(r.get("articu_speedup"), ".2f") + ("x" if "articu_speedup" in r else ""))
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "articu speedup = impl median / articu median (>1: articu faster)."]
    if cuda:
        lines.append("peak MiB = " + env["peak_memory_note"] + ".")
    return "\n".join(lines) + "\n"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--device", choices=("cpu", "cuda"), required=True)
    p.add_argument("--ops", default=",".join(ALL_OPS), help="comma-separated op names")
    p.add_argument("--quick", action="store_true", help="small shapes, few repeats, no torch.compile")
    p.add_argument("--no-compile", action="store_true", help="skip the torch.compile baseline")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: os.cpu_count())")
    p.add_argument("--out", default=harness.OPS_RESULTS)
    a = p.parse_args(argv)
    if a.device == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda but torch.cuda.is_available() is False")
    ops = [o.strip() for o in a.ops.split(",") if o.strip()]
    if unknown := set(ops) - set(ALL_OPS):
        p.error(f"unknown ops: {sorted(unknown)}")

    threads = harness.set_threads(a.threads)
    torch.manual_seed(0)
    env = harness.env_header(a.device)
    # Compile is skipped under --quick: inductor's first CPU compile alone takes longer than the smoke budget.
    compile_ = not (a.quick or a.no_compile)

    t0 = time.perf_counter()
    rows, notes = [], []
    for op in ops:
        module = importlib.import_module(f"benchmarks.{op}")
        # An op module may set its own BUDGETS (same keys), e.g. where the eager reference is slow.
        budget = getattr(module, "BUDGETS", BUDGETS)[(a.device, a.quick)]
        if hasattr(module, "run"):  # ops not shaped like the harness cases (icp: against Open3D)
            print(f"[{time.perf_counter() - t0:6.1f}s] {op}", flush=True)
            op_rows = module.run(a.device, a.quick, budget)
            rows += op_rows
            if op_rows and hasattr(module, "notes"):
                notes.append(module.notes(op_rows))
            continue
        for case in module.cases(a.device, a.quick):
            print(f"[{time.perf_counter() - t0:6.1f}s] {op} {case.shape}", flush=True)
            # A case may bring its own compiled baseline (where torch.compile of the whole reference
            # is impractical); it replaces the harness's and obeys --quick / --no-compile the same way.
            own = case.impls.pop("compiled", None)
            if own is not None and compile_:
                case.impls["compiled"] = own
            rows += harness.run_case(case, a.device, budget, compile_ and own is None)
    env["wall_s"] = time.perf_counter() - t0
    env["loadavg_end"] = os.getloadavg()
    env["quick"] = a.quick

    # A run of some ops gets its own files, so it never overwrites the full set; the same set
    # gets the same name whatever the order of --ops.
    what = "all" if set(ops) == set(ALL_OPS) else "-".join(o for o in ALL_OPS if o in ops)
    stem = harness.result_stem(a.out, what, a.device, "quick" if a.quick else "", threads=threads)
    harness.write_results(stem, {"env": env, "rows": rows}, render(rows, env) + "".join("\n" + n for n in notes),
                          env["wall_s"])


if __name__ == "__main__":
    main()
