"""Benchmark of the synthetic-data renderer (articu::render_cameras + articu::render_lidar, CPU).

One rig frame = the 10 cameras of the default articulated rig at 384x640 plus the two
32-beam x 2048-step LiDAR sweeps (one per body), in the default town of the generator
(sequence 0). Timed per frame over frames spread along the sequence (straights and
turns): the render ops alone (the issue's figure), and the whole generator frame
(render + labels + prior + PNG/npy writing). Wall and process CPU seconds are both
recorded: on a shared host the CPU seconds per frame divided by the threads is the
figure an idle machine would give.

    python -m benchmarks.render [--threads N] [--frames F] [--height H --width W]

Results: benchmarks/results/ops/render-<cpu>-<threads>threads.{json,md}.
"""
import argparse
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the generator: no spinning idle workers

import shutil
import statistics
import tempfile
import time

import torch

from benchmarks import harness
from train.data import format as fmt
from train.data.generate import GeneratorConfig, render_sequence_frame, setup_sequence
from train.data.render import LidarConfig, camera_poses, render_cameras, render_lidar
from train.data.scene import TAG_BODY, ego_scene, movers_scene

OP = "render"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=0, help="torch threads (default: os.cpu_count())")
    p.add_argument("--frames", type=int, default=6, help="timed frames")
    p.add_argument("--height", type=int, default=384)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--out", default=harness.OPS_RESULTS)
    a = p.parse_args(argv)
    threads = harness.set_threads(a.threads or None)
    t_start = time.time()
    cfg = GeneratorConfig(height=a.height, width=a.width)
    n_seq = 250
    setup = setup_sequence(cfg, 0, n_seq)
    rig = setup.rig
    K = rig.intrinsics(a.height, a.width)
    lidar = LidarConfig(azimuth_steps=cfg.lidar_azimuth_steps)
    frames = torch.linspace(0, n_seq - 1, a.frames + 1).long().tolist()  # first one is the warm-up

    def render_only(k):
        full = setup.scene + movers_scene(setup.movers[k]) + ego_scene(rig, setup.motion.world_T_body[k])
        img, depth, tag = render_cameras(full, camera_poses(rig, setup.motion.world_T_body[k]), K, a.height,
                                         a.width, TAG_BODY + rig.cam_body())
        ranges, tags = render_lidar(full, setup.motion.world_T_body[k], lidar, TAG_BODY + torch.arange(rig.n_bodies))
        return img, ranges

    rows = []
    tmp = tempfile.mkdtemp(prefix="articu-render-bench-")
    try:
        for i, k in enumerate(frames):
            c0, w0 = time.process_time(), time.perf_counter()
            render_only(k)
            c1, w1 = time.process_time(), time.perf_counter()
            f = render_sequence_frame(cfg, setup, 0, k)
            c2, w2 = time.process_time(), time.perf_counter()
            fmt.write_frame(os.path.join(tmp, fmt.frame_name(k)), f["meta"], f["image"], f["depth"], f["label"],
                            f["prior"], f["lidar"], rig.camera_names, {b.name: b.lidar for b in rig.bodies})
            c3, w3 = time.process_time(), time.perf_counter()
            if i == 0:
                continue
            rows.append({"frame": k, "articulation_deg": float(setup.motion.articulation[k, 0].rad2deg()),
                         "render_wall_s": w1 - w0, "render_cpu_s": c1 - c0,
                         "frame_wall_s": (w2 - w1) + (w3 - w2), "frame_cpu_s": (c2 - c1) + (c3 - c2),
                         "write_wall_s": w3 - w2})
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    med = {key: statistics.median(r[key] for r in rows) for key in rows[0] if key.endswith("_s")}
    payload = {"env": dict(harness.env_header("cpu"), loadavg_end=os.getloadavg()), "op": OP,
               "workload": {"cameras": rig.n_cams, "height": a.height, "width": a.width, "lidar_sweeps": rig.n_bodies,
                            "beams": lidar.beams, "azimuth_steps": lidar.azimuth_steps,
                            "primitives": setup.scene.n_primitives, "road_segments": len(setup.scene.road)},
               "rows": rows, "median": med}
    env = payload["env"]
    md = [f"# Synthetic renderer, CPU ({env['device_name']}, {threads} threads)", "",
          f"{env['date']}, commit {env['git_commit']}, load average {env['loadavg_start'][0]:.1f} at start, "
          f"{env['loadavg_end'][0]:.1f} at end (the host is shared: CPU s / threads is the idle-machine figure).", "",
          f"Frame: {rig.n_cams} cameras at {a.height}x{a.width} + {rig.n_bodies} LiDAR sweeps "
          f"({lidar.beams} beams x {lidar.azimuth_steps}); town of {setup.scene.n_primitives} primitives, "
          f"{len(setup.scene.road)} road segments. Median over {len(rows)} frames along sequence 0.", "",
          "| what | wall s / frame | frames/s (wall) | CPU s / frame | frames/s at CPU s / threads |",
          "|---|---|---|---|---|"]
    for name, key in (("render ops (10 cameras + 2 sweeps)", "render"), ("whole generator frame (+ prior, labels, "
                                                                         "PNG/npy writing)", "frame")):
        w, c = med[f"{key}_wall_s"], med[f"{key}_cpu_s"]
        md.append(f"| {name} | {w:.3f} | {1 / w:.2f} | {c:.3f} | {threads / c:.2f} |")
    md += ["", "| frame | articulation deg | render wall s | render CPU s | frame wall s | frame CPU s |",
           "|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['frame']} | {r['articulation_deg']:.1f} | {r['render_wall_s']:.3f} | {r['render_cpu_s']:.3f} | "
                  f"{r['frame_wall_s']:.3f} | {r['frame_cpu_s']:.3f} |")
    stem = harness.result_stem(a.out, OP, "cpu", threads=threads)
    harness.write_results(stem, payload, "\n".join(md) + "\n", time.time() - t_start)


if __name__ == "__main__":
    main()
