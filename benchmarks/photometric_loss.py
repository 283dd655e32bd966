"""Benchmark cases and scaling study for articu_ops.photometric_loss on the paper's workload.

Paper workload: an articulated vehicle with 10 cameras, C0..C4 on the rear body and C5..C9 on
the front body, every camera looking outwards (100 deg FoV pinhole). Per camera at time t:
temporal (t-1, t+1; min + auto-mask), spatial (2 ring neighbours in its body + the
cross-vehicle partners of the paper's table; one mean group), spatial-temporal (every
spatial source at t-1, t+1; one min group per source) and MVRC (spatial warp vs
spatial-temporal warp at each tau; one min group per source). Zeros padding everywhere.

    python -m benchmarks.photometric_loss --device cuda|cpu --out DIR   # scaling + bandwidth
    # -> DIR/photometric_loss-<device>[-<N>threads]-scaling.{md,json} (default benchmarks/results/ops)
"""
import argparse
import math
import os
import time
import types

import torch
import torch.nn.functional as F

import articu_ops
from articu_ops import reference
from benchmarks import harness
from benchmarks.harness import Case

OP = "photometric_loss"
N_CAMS = 5 * 2
# Cumulative context subsets, for the scaling table; "mvrc" (alias "all") is the full paper workload.
SUBSETS = ("temporal", "wv", "cv", "st", "mvrc")
SUBSET_LABEL = {"temporal": "temporal", "wv": "+WV spatial", "cv": "+CV spatial", "st": "+spatial-temporal",
                "mvrc": "+MVRC (all)"}
# Cross-vehicle pairs (front cam, rear cam) by overlap type, from the paper's table; used both ways.
CV_PAIRS = {0: ((8, 2), (7, 3)), 1: ((9, 2), (6, 3), (8, 1), (7, 4)),
            2: ((5, 2), (5, 3), (9, 1), (6, 4), (8, 0), (7, 0))}
# Rig frame: x right, y down, z forward (driving axis); yaw 0 looks forward, 90 right.
# Rear body centred at z=0 (8 m long, 2.5 m wide), front body centred 8 m ahead (6 m long).
# Yaws increase along each body's ring (index order), so ring neighbours are index neighbours;
# this layout makes the table's type-0 pairs the same-side cameras nearest the hitch.
CAMS = (  # (yaw deg, x, z)
    (180, 0.0, -4.0), (240, -1.25, -2.0), (300, -1.25, 3.0), (60, 1.25, 3.0), (120, 1.25, -2.0),    # rear
    (0, 0.0, 11.0), (60, 1.25, 10.0), (120, 1.25, 6.0), (240, -1.25, 6.0), (300, -1.25, 10.0),     # front
)
HITCH_Z, HITCH_YAW_DEG = 4.5, 4.0   # front body articulated a few degrees about the hitch


def _yaw(deg: float) -> torch.Tensor:
    a = math.radians(deg)
    return torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]],
                        dtype=torch.float64)   # rotation about y (down): takes +z towards +x


def rig_T_cam() -> torch.Tensor:
    T = torch.eye(4, dtype=torch.float64).repeat(N_CAMS, 1, 1)
    for i, (yaw, x, z) in enumerate(CAMS):
        T[i, :3, :3] = _yaw(yaw)
        T[i, :3, 3] = torch.tensor([x, -1.5, z], dtype=torch.float64)
    hitch = torch.eye(4, dtype=torch.float64)
    hitch[:3, :3] = _yaw(HITCH_YAW_DEG)
    c = torch.tensor([0.0, 0.0, HITCH_Z], dtype=torch.float64)
    hitch[:3, 3] = c - hitch[:3, :3] @ c
    T[5:] = hitch @ T[5:]
    return T


def rig_motion(slot: int) -> torch.Tensor:
    """Target rig frame (t) -> source rig frame at slot (0: t-1, 1: t, 2: t+1): ~1 m forward, ~1 deg yaw."""
    M = torch.eye(4, dtype=torch.float64)
    if slot != 1:
        s = 1 if slot == 0 else -1   # the rig was 1 m behind at t-1: points sit 1 m further ahead
        M[:3, :3] = _yaw(1.0 * s)
        M[:3, 3] = torch.tensor([0.03 * s, 0.0, 1.0 * s], dtype=torch.float64)
    return M


def spatial_sources(i: int, cross: bool):
    """Ring neighbours within camera i's body, then its cross-vehicle partners (type order)."""
    b, k = divmod(i, 5)
    out = [5 * b + (k - 1) % 5, 5 * b + (k + 1) % 5]
    if cross:
        for pairs in CV_PAIRS.values():
            out += [a if b_ == i else b_ for a, b_ in pairs if i in (a, b_)]
    return out


def _smooth(n: int, ch: int, H: int, W: int, g: torch.Generator, device) -> torch.Tensor:
    """Low-frequency field + finer texture (~8 px cells), both upsampled on the device: cheap at 768x1280."""
    coarse = torch.rand(n, ch, 6, 8, generator=g).to(device)
    fine = torch.rand(n, ch, max(H // 8, 2), max(W // 8, 2), generator=g).to(device)
    up = lambda t: F.interpolate(t, size=(H, W), mode="bicubic", align_corners=True)  # noqa: E731
    f = 0.7 * up(coarse) + 0.3 * up(fine)
    return ((f - f.amin()) / (f.amax() - f.amin())).clamp(0, 1)


def paper_workload(H: int, W: int, device="cpu", dtype=torch.float32, contexts_subset: str = "all", seed: int = 0):
    """The op's arguments (dict, in signature order) for one 10-camera rig; see the module docstring.
    contexts_subset: one of SUBSETS (cumulative: temporal, +WV, +CV, +spatial-temporal, +MVRC) or "all"."""
    level = SUBSETS.index("mvrc" if contexts_subset == "all" else contexts_subset)
    g = torch.Generator().manual_seed(seed)
    f = (W / 2) / math.tan(math.radians(50.0))
    K = torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]], dtype=torch.float64)
    T = rig_T_cam()
    pool = _smooth(3 * N_CAMS, 3, H, W, g, device).to(dtype)       # source index = slot * 10 + cam
    depth = (1.0 + 99.0 * _smooth(N_CAMS, 1, H, W, g, device)).to(dtype)

    contexts, poses, groups, mvrc = [], [], [], []

    def ctx(i, j, slot, group):
        contexts.append([i, slot * N_CAMS + j, group])
        poses.append(torch.linalg.inv(T[j]) @ rig_motion(slot) @ T[i])
        return len(contexts) - 1

    def group(reduce, automask=0):
        groups.append([reduce, automask, 0])   # zeros padding everywhere
        return len(groups) - 1

    for i in range(N_CAMS):
        gt = group(0, 1)
        for slot in (0, 2):
            ctx(i, i, slot, gt)
        if level < 1:
            continue
        srcs = spatial_sources(i, cross=level >= 2)
        gs = group(1)
        spatial = {j: ctx(i, j, 1, gs) for j in srcs}
        if level < 3:
            continue
        st = {}
        for j in srcs:
            gst = group(0)
            st[j] = [ctx(i, j, slot, gst) for slot in (0, 2)]
        if level < 4:
            continue
        for j in srcs:
            gm = group(0)
            mvrc += [[spatial[j], k, gm] for k in st[j]]

    c = torch.tensor(contexts, dtype=torch.int64)
    idx = lambda t: t.to(device)  # noqa: E731
    return dict(
        target_images=pool[N_CAMS:2 * N_CAMS].clone(), target_depth=depth, source_images=pool,
        contexts=idx(c), src_T_tgt=torch.stack(poses).to(device, dtype),
        K_src=K.expand(len(contexts), 3, 3).to(device, dtype).contiguous(),
        K_tgt_inv=torch.linalg.inv(K).expand(len(contexts), 3, 3).to(device, dtype).contiguous(),
        mvrc=idx(torch.tensor(mvrc, dtype=torch.int64).reshape(-1, 3)),
        groups=idx(torch.tensor(groups, dtype=torch.int64)),
    )


def shape_str(a: dict) -> str:
    H, W = a["target_images"].shape[-2:]
    return f"{N_CAMS}cam-{H}x{W}-C{len(a['contexts'])}-R{len(a['mvrc'])}-G{len(a['groups'])}"


def _check(a, r):
    both = a[1] & r[1]
    d = (a[0] - r[0]).abs()[both]
    return d.max().item() if d.numel() else 0.0


def _loss_fn(G: int, H: int, W: int, device):
    # Positive per-group weights over H*W: a training-like weighted mean, no (G,H,W) weight tensor.
    w = (0.5 + torch.rand(G, 1, 1, 1, generator=torch.Generator().manual_seed(5))).to(device) / (H * W)
    return lambda out: (out[0] * w).sum()


COMPILED_NOTE = ("reference loop (eager Python) calling torch.compile'd warp_image and photometric_error; "
                 "compiling the whole reference unrolls its loop over every context (>10 min to trace on CPU)")


def compiled_reference():
    """The reference's own code with its two per-context blocks compiled (same maths, same loop)."""
    torch._dynamo.reset()   # fresh caches, as the harness does for its own compiled baseline
    g = dict(vars(reference), warp_image=torch.compile(reference.warp_image),
             photometric_error=torch.compile(reference.photometric_error))
    f = reference.photometric_loss
    return types.FunctionType(f.__code__, g, f.__name__, f.__defaults__, f.__closure__)


def make_case(H: int, W: int, device, contexts_subset="all") -> Case:
    a = paper_workload(H, W, device, contexts_subset=contexts_subset)
    return Case(
        op=OP, shape=shape_str(a), inputs=tuple(a.values()),
        grad_args=(1, 4),   # target_depth, src_T_tgt: what the depth and pose nets train through
        # "compiled" is our own (run.py uses it instead of torch.compile(eager)); see COMPILED_NOTE.
        impls={"articu": articu_ops.photometric_loss, "eager": reference.photometric_loss,
               "compiled": compiled_reference()},
        loss=_loss_fn(len(a["groups"]), H, W, device), check=_check, extra={"compiled_impl": COMPILED_NOTE},
    )


# run.py's budgets for this op: the eager reference takes ~0.3-1 s a call at 384x640 on a GPU, so
# fewer forced repeats than run.py's defaults (articu still gets up to max_repeats within `seconds`).
BUDGETS = {
    ("cpu", False): harness.Budget(warmup=1, min_repeats=5, max_repeats=50, seconds=1.5),
    ("cpu", True): harness.Budget(warmup=1, min_repeats=3, max_repeats=10, seconds=0.2),
    ("cuda", False): harness.Budget(warmup=3, min_repeats=5, max_repeats=200, seconds=1.0),
    ("cuda", True): harness.Budget(warmup=2, min_repeats=3, max_repeats=20, seconds=0.2),
}


def cases(device: str, quick: bool):
    if quick:
        sizes = [(24, 40)]
    elif device == "cuda":
        sizes = [(384, 640)]
    else:
        # One size: on CPU eager takes ~1.5 s (fwd) / ~3.5 s (fwd+bwd) per call here and the compiled
        # baseline ~2.5 min to compile; the scaling script covers more sizes for articu.
        sizes = [(96, 160)]
    for H, W in sizes:
        yield make_case(H, W, device)


# ---------------------------------------------------------------- scaling + bandwidth

def byte_model(a: dict) -> dict:
    """Lower-bound DRAM traffic: every input read once, every output written once (no re-reads
    of source tiles, no cache misses). Backward reads the inputs, grad_loss and the saved
    selection, and writes grad_depth and grad_pose."""
    nb = lambda t: t.numel() * t.element_size()  # noqa: E731
    G, _, H, W = len(a["groups"]), *a["target_images"].shape[1:]
    s = a["target_images"].element_size()
    inputs = sum(nb(t) for t in a.values())
    outs = G * H * W * (s + 1 + 4)                      # loss, valid (bool), selection (int32)
    fwd = inputs + outs
    bwd = inputs + G * H * W * (s + 4) + nb(a["target_depth"]) + nb(a["src_T_tgt"])
    return {"fwd_bytes": fwd, "bwd_bytes": bwd, "fwdbwd_bytes": fwd + bwd}


def copy_bandwidth(device, budget) -> dict:
    """Device-to-device copy_ of a 1 GiB tensor: GB/s counting read + write."""
    n = 2**30 // 4
    x = torch.empty(n, device=device).uniform_()
    y = torch.empty_like(x)
    t = harness.time_fn(lambda: y.copy_(x), device, budget)
    return {"bytes": 2**30, "median_ms": t["median_ms"], "gbps": 2 * 2**30 / (t["median_ms"] * 1e-3) / 1e9}


def _fwd(fn, a):
    args = list(a.values())
    return lambda: fn(*args)


def _fwdbwd(fn, a, loss):
    args = [t.detach().clone().requires_grad_(k in ("target_depth", "src_T_tgt")) for k, t in a.items()]
    wrt = [args[1], args[4]]
    return lambda: torch.autograd.grad(loss(fn(*args)), wrt)


def measure(a: dict, impl: str, device, budget, fn=None) -> dict:
    fn = fn or {"articu": articu_ops.photometric_loss, "eager": reference.photometric_loss}[impl]
    H, W = a["target_images"].shape[-2:]
    loss = _loss_fn(len(a["groups"]), H, W, device)
    row = {"shape": shape_str(a), "impl": impl}
    for name, make in (("fwd", _fwd(fn, a)), ("fwdbwd", _fwdbwd(fn, a, loss))):
        try:
            if impl == "compiled":   # first call compiles: untimed, its duration recorded
                t0 = time.perf_counter()
                make()
                harness._sync(device)
                row[f"{name}_compile_s"] = time.perf_counter() - t0
            t = harness.time_fn(make, device, budget)
            row[f"{name}_ms"], row[f"{name}_repeats"] = t["median_ms"], t["repeats"]
            row[f"{name}_peak_mib"] = harness.peak_mib(make, device)
        except Exception as e:  # noqa: BLE001 -- one failure (OOM, compile) must not lose the run
            row[f"{name}_error"] = f"{type(e).__name__}: {str(e).strip().splitlines()[0][:200] if str(e).strip() else ''}"
        del make
        if device == "cuda":
            torch.cuda.empty_cache()
    if impl == "articu":
        row.update(byte_model(a))
    return row


def _bw(row, copy):
    """Model GB/s and, with a measured copy bandwidth, its fraction."""
    out = {}
    for p in ("fwd", "fwdbwd"):
        if f"{p}_ms" in row and f"{p}_bytes" in row:
            gbps = row[f"{p}_bytes"] / (row[f"{p}_ms"] * 1e-3) / 1e9
            out[f"{p}_model_gbps"] = gbps
            if copy:
                out[f"{p}_frac_of_copy"] = gbps / copy["gbps"]
    return out


def _cell(r, k, spec=".2f"):
    err = r.get(k.split("_")[0] + "_error") if k.endswith("_ms") else None   # fwd_ms -> fwd_error
    if err:
        return "error: " + err.replace("|", "/")[:80]
    return format(r[k], spec) if r.get(k) is not None else "–"


def _pct(r, k):
    return f"{100 * r[k]:.1f}" if k in r else "–"


def render(res: dict) -> str:
    env, copy, cuda = res["env"], res.get("copy"), res["env"]["device"] == "cuda"
    L = [f"**{env['device_name']}** · torch {env['torch']} · threads {env['threads']} · {env['date']}"
         f" · commit {env['git_commit']} · load avg {env['loadavg_start'][0]:.2f}/{env['loadavg_end'][0]:.2f}"
         f" · wall {env['wall_s']:.0f}s", ""]
    head = ["shape", "impl", "fwd ms", "fwd+bwd ms", "bwd ms (diff)"] + (["fwd+bwd peak MiB"] if cuda else [])
    head += ["model MB fwd/bwd", "model GB/s fwd", "model GB/s fwd+bwd"] + (["% of copy fwd / fwd+bwd"] if copy else [])
    for title, rows in (("(a) vs resolution, all contexts", res["resolution"]),
                        ("(b) vs context set", res["contexts"])):
        L += [f"### {title}", "", "| " + ("set | " if rows is res["contexts"] else "") + " | ".join(head) + " |"]
        L.append("|" + "---|" * (len(head) + (rows is res["contexts"])))
        for r in rows:
            bwd = r["fwdbwd_ms"] - r["fwd_ms"] if "fwd_ms" in r and "fwdbwd_ms" in r else None
            impl = r["impl"] + (f" (compile {r['fwd_compile_s']:.0f} / {r.get('fwdbwd_compile_s', 0):.0f} s)"
                                if "fwd_compile_s" in r else "")
            c = ([SUBSET_LABEL[r["subset"]]] if rows is res["contexts"] else []) + [r["shape"], impl]
            c += [_cell(r, "fwd_ms", ".3f"), _cell(r, "fwdbwd_ms", ".3f"), "–" if bwd is None else f"{bwd:.3f}"]
            c += [_cell(r, "fwdbwd_peak_mib", ".1f")] if cuda else []
            if r["impl"] == "articu":
                c += [f"{r['fwd_bytes'] / 1e6:.1f} / {r['bwd_bytes'] / 1e6:.1f}",
                      _cell(r, "fwd_model_gbps", ".3g"), _cell(r, "fwdbwd_model_gbps", ".3g")]
                if copy:
                    c += [f"{_pct(r, 'fwd_frac_of_copy')} / {_pct(r, 'fwdbwd_frac_of_copy')}"]
            else:
                c += ["", "", ""] + ([""] if copy else [])
            L.append("| " + " | ".join(c) + " |")
        L.append("")
    if copy:
        L.append(f"Copy bandwidth: 1 GiB `copy_` in {copy['median_ms']:.3f} ms = **{copy['gbps']:.0f} GB/s** (read+write).")
    L += ["", "Byte model (lower bound, not a counter; ncu not used): forward = all inputs read once + loss (float), "
          "valid (bool), selection (int32) written once; backward = all inputs + grad_loss + selection read once, "
          "grad_depth + grad_pose written once. Model GB/s = model bytes / median time; real traffic is higher "
          "(source tiles gathered per context, re-read across contexts). bwd ms = fwd+bwd − fwd medians. "
          "Timed fwd+bwd includes the weighted-sum loss and its backward."]
    return "\n".join(L) + "\n"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", choices=("cpu", "cuda"), required=True)
    p.add_argument("--out", default=harness.OPS_RESULTS)
    p.add_argument("--threads", type=int, default=None)
    a = p.parse_args(argv)
    dev = a.device
    if dev == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda but torch.cuda.is_available() is False")
    threads = harness.set_threads(a.threads)
    env = harness.env_header(dev)
    cuda = dev == "cuda"
    fast = harness.Budget(warmup=5, min_repeats=10, max_repeats=100, seconds=0.5) if cuda else \
        harness.Budget(warmup=1, min_repeats=3, max_repeats=10, seconds=1.0)
    slow = harness.Budget(warmup=1, min_repeats=3, max_repeats=5, seconds=0.5)   # eager / compiled: few repeats
    # (size, impls): eager only where a call is well under a second; compile (long first compile) only tiny.
    sizes = [((96, 160), ("articu", "eager", "compiled")), ((192, 320), ("articu", "eager")),
             ((384, 640), ("articu", "eager")), ((768, 1280), ("articu",))] if cuda else \
        [((96, 160), ("articu", "eager")), ((192, 320), ("articu",))]
    ctx_hw = (384, 640) if cuda else (96, 160)
    t0 = time.perf_counter()
    res = {"env": env, "copy": copy_bandwidth(dev, fast) if cuda else None, "resolution": [], "contexts": []}

    for (H, W), impls in sizes:
        w = paper_workload(H, W, dev)
        for impl in impls:
            print(f"[{time.perf_counter() - t0:6.1f}s] {shape_str(w)} {impl}", flush=True)
            fn = None
            if impl == "compiled":
                fn = compiled_reference()
            r = measure(w, impl, dev, fast if impl == "articu" else slow, fn)
            res["resolution"].append({**r, **_bw(r, res["copy"])})
        del w
    for subset in SUBSETS:
        w = paper_workload(*ctx_hw, dev, contexts_subset=subset)
        for impl in ("articu", "eager"):
            print(f"[{time.perf_counter() - t0:6.1f}s] {subset} {shape_str(w)} {impl}", flush=True)
            r = measure(w, impl, dev, fast if impl == "articu" else slow)
            res["contexts"].append({"subset": subset, **r, **_bw(r, res["copy"])})
        del w
    env["wall_s"], env["loadavg_end"] = time.perf_counter() - t0, os.getloadavg()

    stem = harness.result_stem(a.out, OP, dev, "scaling", threads=threads)
    harness.write_results(stem, res, render(res), env["wall_s"])


if __name__ == "__main__":
    main()
