"""Benchmark of articu_ops.icp_point_to_plane / estimate_normals against Open3D (CPU only).

Clouds: ray-cast 32-beam sweeps of a synthetic street (articu_ops.synthetic), ~62k points
each for one LiDAR moved by 3 deg / 0.5 m, and the articulated rig's front and rear
sweeps at the same instant (12 deg articulation; the other body occludes part of each
view). Both libraries get the same clouds, the same target normals for the ICP passes,
the same gate, Tukey kernel, iteration limit and convergence criteria; their results are
compared (pose error against the truth, and against each other). Timings alternate
between the two libraries so that load from other processes hits both alike.

Run through the CLI (``python -m benchmarks.run --device cpu --ops icp``), or
``python -m benchmarks.icp --accuracy`` for the convergence study over random starts
that tests/test_icp.py quotes (benchmarks/results/ops/icp-<cpu>-<N>threads-accuracy.{json,md}).
"""
import inspect
import json
import math
import os
import resource
import statistics
import sys
import time

import torch

import articu_ops
from articu_ops.poses import body_poses, make_pose
from articu_ops.rig import load_rig
from articu_ops.synthetic import body_boxes_in_world, lidar_sweep, street_scene
from benchmarks import harness

OP = "icp"
GATE = 1.0
MULTISCALE = (1.0, 0.3, 0.1)
KNN = 30


def _axis_angle(w):
    w = torch.tensor(w, dtype=torch.float64)
    th = w.norm()
    k = w / th
    Kx = torch.tensor([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]], dtype=torch.float64)
    return torch.eye(3, dtype=torch.float64) + th.sin() * Kx + (1 - th.cos()) * Kx @ Kx


def pose_error(truth, T):
    E = torch.linalg.inv(truth) @ T
    c = float(((torch.trace(E[:3, :3]) - 1) / 2).clamp(-1, 1))
    return math.degrees(math.acos(c)), float(E[:3, 3].norm())


def clouds(quick: bool):
    """(name, source, target, init, truth) per case."""
    scene = street_scene(0)
    steps = 512 if quick else 2048
    A = torch.eye(4, dtype=torch.float64)
    A[2, 3] = 2.0
    D = make_pose(_axis_angle([0.01, -0.02, math.radians(3.0)]), torch.tensor([0.45, -0.2, 0.03], dtype=torch.float64))
    tgt = lidar_sweep(scene, A, azimuth_steps=steps, range_noise=0.02, seed=1)
    src = lidar_sweep(scene, A @ D, azimuth_steps=steps, range_noise=0.02, seed=2)
    yield "one LiDAR moved 3 deg / 0.5 m", src, tgt, torch.eye(4, dtype=torch.float64), D

    rig = load_rig("articulated_10cam")
    ref_T_body = body_poses(rig, torch.tensor([[math.radians(12.0)]], dtype=torch.float64))[0]
    W_T_front = torch.eye(4, dtype=torch.float64)
    W_T_front[:3, 3] = torch.tensor([3.0, 0.5, 2.0], dtype=torch.float64)
    W_T = W_T_front @ ref_T_body
    boxes = rig.body_boxes()
    world = scene.with_boxes(body_boxes_in_world(boxes[:, 0], boxes[:, 1], W_T))
    margin = torch.tensor([[-0.1], [0.1]], dtype=torch.float64)
    front = lidar_sweep(world, W_T[0], azimuth_steps=steps, range_noise=0.02, seed=3, crop_box=boxes[0] + margin)
    rear = lidar_sweep(world, W_T[1], azimuth_steps=steps, range_noise=0.02, seed=4, crop_box=boxes[1] + margin)
    init = body_poses(rig, torch.tensor([[math.radians(9.0)]], dtype=torch.float64))[0, 1]
    yield "articulated rear->front, 12 deg, init 9 deg", rear, front, init, ref_T_body[1]


def _stats(ts):
    ts = sorted(1e3 * t for t in ts)
    return {"median_ms": statistics.median(ts), "min_ms": ts[0],
            "p90_ms": ts[min(len(ts) - 1, int(round(0.9 * (len(ts) - 1))))], "repeats": len(ts)}


def _cpu_seconds():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _alternate(fns, repeats, warmup=1):
    """Time each fn in turn, `repeats` rounds; returns ({name: [seconds]}, {name: cpu s per wall s},
    each fn's last result). A pause before every call lets the other library's worker threads
    (OpenMP / TBB spin-waits) go idle first, so neither is timed against the other's spinning."""
    out, times, cpu = {}, {k: [] for k in fns}, {k: 0.0 for k in fns}
    for _ in range(warmup):
        for k, f in fns.items():
            out[k] = f()
    for _ in range(repeats):
        for k, f in fns.items():
            time.sleep(0.05)
            c, t = _cpu_seconds(), time.perf_counter()
            out[k] = f()
            times[k].append(time.perf_counter() - t)
            cpu[k] += _cpu_seconds() - c
    return times, {k: cpu[k] / sum(times[k]) for k in fns}, out


def run(device: str, quick: bool, budget) -> list:
    if device != "cpu":
        print("icp: CPU-only op, skipped on", device)
        return []
    # Open3D parallelises with OpenMP: same thread count as torch, fixed before it loads.
    os.environ["OMP_NUM_THREADS"] = str(torch.get_num_threads())
    import numpy as np
    import open3d as o3d

    reg = o3d.pipelines.registration
    repeats = 3 if quick else 9
    rows = []
    for name, src, tgt, init, truth in clouds(quick):
        shape = f"{name}: N={len(src)}, M={len(tgt)}"
        S = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src.numpy()))
        T = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt.numpy()))

        def o3d_normals():
            T.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(KNN))
            return torch.from_numpy(np.asarray(T.normals).copy())

        times, cpu, res = _alternate({"articu": lambda: articu_ops.estimate_normals(tgt, KNN), "open3d": o3d_normals},
                                     repeats)
        agree = float((res["articu"] * res["open3d"]).sum(1).abs().min())
        normals = res["articu"]
        T.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals.numpy()))
        rows += _rows(shape, "estimate_normals", times, cpu, {"articu": {"min_abs_cos_vs_open3d": agree}, "open3d": {}})

        crit = reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=30)

        def o3d_icp(gates):
            Tm = init.numpy()
            for g in gates:
                r = reg.registration_icp(S, T, g, Tm, reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=g)), crit)
                Tm = r.transformation
            return torch.from_numpy(np.asarray(Tm).copy()), r.fitness, r.inlier_rmse

        def ours(gates):
            res = articu_ops.icp_multiscale(src, tgt, init, gates, 30, target_normals=normals)
            return res.target_T_source, res.fitness, res.inlier_rmse, res.iterations

        for label, gates in (("icp 1 scale (1.0 m), given normals", (GATE,)),
                             ("icp 3 scales (1.0/0.3/0.1 m), given normals", MULTISCALE)):
            times, cpu, res = _alternate({"articu": lambda g=gates: ours(g), "open3d": lambda g=gates: o3d_icp(g)}, repeats)
            a, o = res["articu"], res["open3d"]
            extra = {
                "articu": {"iterations": a[3], "fitness": a[1], "inlier_rmse": a[2],
                           "rot_err_deg": pose_error(truth, a[0])[0], "trans_err_m": pose_error(truth, a[0])[1],
                           "max_abs_diff_vs_open3d": float((a[0] - o[0]).abs().max())},
                "open3d": {"fitness": o[1], "inlier_rmse": o[2], "rot_err_deg": pose_error(truth, o[0])[0],
                           "trans_err_m": pose_error(truth, o[0])[1]},
            }
            rows += _rows(shape, label, times, cpu, extra)
    return rows


def _rows(shape, pass_, times, cpu, extra):
    rows = [{"op": OP, "shape": shape, "pass": pass_, "impl": k, **_stats(v), "peak_mib": None,
             "cpu_per_wall": cpu[k], **extra[k]} for k, v in times.items()]
    s = rows[1]["median_ms"] / rows[0]["median_ms"]
    rows[0]["speedup_vs_open3d"] = s
    rows[1]["articu_speedup"] = s
    return rows


def notes(rows) -> str:
    """Markdown table of what each registration found (the timing table has no room for it)."""
    lines = ["| case | pass | impl | CPU s / wall s | iterations | fitness | inlier RMSE m | rot err deg | trans err cm | "
             "max abs diff vs Open3D |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "rot_err_deg" not in r:
            lines.append(f"| {r['shape']} | {r['pass']} | {r['impl']} | {r['cpu_per_wall']:.2f} | | | | | | |")
            continue
        it = r.get("iterations", "–")
        diff = f"{r['max_abs_diff_vs_open3d']:.1e}" if "max_abs_diff_vs_open3d" in r else "–"
        lines.append(f"| {r['shape']} | {r['pass']} | {r['impl']} | {r['cpu_per_wall']:.2f} | {it} | {r['fitness']:.4f} | "
                     f"{r['inlier_rmse']:.4f} | "
                     f"{r['rot_err_deg']:.4f} | {100 * r['trans_err_m']:.3f} | {diff} |")
    cos = [r["min_abs_cos_vs_open3d"] for r in rows if "min_abs_cos_vs_open3d" in r]
    lines.append("")
    lines.append(f"Normals: min |cos| between articu's and Open3D's {KNN}-NN normals over all points: {min(cos):.9f}. "
                 "Times: one call each, alternating articu / Open3D after a 50 ms pause; the ICP passes get the same "
                 "target normals. articu runs on torch's threads; Open3D gets OMP_NUM_THREADS = torch threads, but its "
                 "TBB loops use every core regardless (CPU s / wall s shows the parallelism each really used).")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- accuracy study

# The same study before the plane test (commit 940c28e, every normal kept), for comparison.
BEFORE = ("Before the plane test (all normals kept): noise-free multi 50/50 converged, max 0.055 deg / 1.12 cm "
          "(draw 45; 0.81 cm draw 44); noisy multi 50/50, max 0.367 deg / 4.49 cm (draw 45); single start 49/50 "
          "and 48/50.")


def accuracy(draws=50, out_dir=None):
    """Registration error from the identity over random 15 deg / 1 m starts (tests/test_icp.py setup),
    single start and multi-hypothesis start (the test's yaw seeds and deviation bound)."""
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tests"))
    from test_icp import KNN as T_KNN, MAX_DEVIATION, SCHEDULE, YAW_SEEDS, partial_pair, perturbation
    from test_icp import pose_error as err

    scene = street_scene(0)
    L = torch.eye(4, dtype=torch.float64)
    L[2, 3] = 2.0
    # The normals icp_multiscale would estimate (its default plane test), computed once per draw.
    sig = inspect.signature(articu_ops.icp_multiscale).parameters
    plane = {k: sig[k].default for k in ("max_plane_rms", "plane_rms_factor")}
    load0 = os.getloadavg()
    methods = {"single": dict(), "multi": dict(yaw_seeds_deg=YAW_SEEDS, max_deviation=MAX_DEVIATION)}
    rows = []
    for noise in (0.0, 0.02):
        for d in range(draws):
            D = perturbation(d, full=d % 4 == 0)
            src, tgt = partial_pair(scene, L, D, noise=noise, seed=d)
            normals = articu_ops.estimate_normals(tgt, T_KNN, **plane)
            start = err(D, torch.eye(4, dtype=torch.float64))
            for method, kw in methods.items():
                t = time.perf_counter()
                r = articu_ops.icp_multiscale(src, tgt, None, SCHEDULE, target_normals=normals, **kw)
                rot, trans = err(D, r.target_T_source)
                rows.append({"noise_m": noise, "draw": d, "method": method, "start_rot_deg": start[0],
                             "start_trans_m": start[1], "rot_err_deg": rot, "trans_err_m": trans, "fitness": r.fitness,
                             "iterations": r.iterations, "seconds": time.perf_counter() - t})
                print(rows[-1], flush=True)
    out_dir = out_dir or harness.OPS_RESULTS
    os.makedirs(out_dir, exist_ok=True)
    stem = harness.result_stem(out_dir, "icp", "cpu", "accuracy")
    env = {"threads": torch.get_num_threads(), "schedule": SCHEDULE, "normal_knn": T_KNN, "yaw_seeds_deg": YAW_SEEDS,
           "max_deviation": MAX_DEVIATION, "draws": draws, "date": time.strftime("%Y-%m-%dT%H:%M:%S"), **plane,
           "loadavg_start": load0, "loadavg_end": os.getloadavg(), "command": "python -m benchmarks.icp --accuracy"}
    env["note"] = (f"Seconds: wall time on a shared {os.cpu_count()}-core box (load average {load0[0]:.1f} at the start, "
                   f"{env['loadavg_end'][0]:.1f} at the end), so only their ratios mean much. " + BEFORE)
    harness.write_text_atomic(stem + ".json", json.dumps({"env": env, "rows": rows}, indent=1))
    text = accuracy_markdown(env, rows)
    harness.write_text_atomic(stem + ".md", text)
    print(text[text.index("noise 0.0 m, single"):])


def accuracy_markdown(env, rows) -> str:
    draws = env["draws"]
    lines = [f"ICP accuracy from the identity (tests/test_icp.py setup): 50% overlap, 10% outliers, "
             f"schedule {tuple(env['schedule'])} m, {env['normal_knn']}-NN normals"
             + (f" with the plane test (max_plane_rms {env['max_plane_rms']} m, plane_rms_factor "
                f"{env['plane_rms_factor']})" if "max_plane_rms" in env else "") +
             f"; every 4th draw starts at the full "
             f"15 deg / 1 m. single: one start; multi: yaw seeds {tuple(env['yaw_seeds_deg'])} deg, answers beyond "
             f"{env['max_deviation'][0]} deg / {env['max_deviation'][1]} m of the start discarded, highest fitness at "
             f"the last gate wins. {env['threads']} threads; seconds per registration include every hypothesis.", "",
             "| noise m | draw | start deg | start m | single: rot err deg | trans err cm | multi: rot err deg | "
             "trans err cm | fitness | iterations | seconds |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    by = {(r["noise_m"], r["draw"], r["method"]): r for r in rows}
    for noise in (0.0, 0.02):
        for d in range(draws):
            a, b = by[(noise, d, "single")], by[(noise, d, "multi")]
            lines.append(f"| {noise} | {d} | {a['start_rot_deg']:.2f} | {a['start_trans_m']:.2f} | "
                         f"{a['rot_err_deg']:.3f} | {100 * a['trans_err_m']:.2f} | {b['rot_err_deg']:.3f} | "
                         f"{100 * b['trans_err_m']:.2f} | {b['fitness']:.3f} | {b['iterations']} | {b['seconds']:.2f} |")
    lines.append("")
    if env.get("note"):
        lines += [env["note"], ""]
    for noise in (0.0, 0.02):
        for method in ("single", "multi"):
            sel = [r for r in rows if r["noise_m"] == noise and r["method"] == method]
            ok = [r for r in sel if r["rot_err_deg"] < 1.0 and r["trans_err_m"] < 0.1]
            rot = max(sel, key=lambda r: r["rot_err_deg"])
            trans = max(sel, key=lambda r: r["trans_err_m"])
            lines.append(f"noise {noise} m, {method}: {len(ok)}/{draws} converged (< 1 deg and < 10 cm); max over all "
                         f"draws {rot['rot_err_deg']:.3f} deg (draw {rot['draw']}) / {100 * trans['trans_err_m']:.2f} cm "
                         f"(draw {trans['draw']}); median {statistics.median(r['seconds'] for r in sel):.2f} s per "
                         "registration\n")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    if "--accuracy" in sys.argv:
        torch.set_num_threads(os.cpu_count())
        accuracy()
    else:
        print(__doc__)
