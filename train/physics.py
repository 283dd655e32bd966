"""Physics check of the objective: every term at the ground truth, swept in depth scale and
under smooth depth noise, on generated samples with exact depth and motion.

A term is right only if, fed the true depth and the true body motion, it is minimal at the
true scale (where physics makes it scale-sensitive) and rises when the depth is disturbed.
This module builds small generated samples (a straight drive and a turn), sweeps
``depth * s`` for every term of :class:`train.objective.Objective` in two variants (the body
translation kept, and scaled with ``s``) and writes the table::

    python -m train.physics --out benchmarks/results/training/physics_terms-cpu-intel-xeon-processor-1threads.md

(``--height/--width`` for the sample size; ``--stored-height/--stored-width`` generate at
another size and let the loader resize.) tests/test_physics.py asserts the same properties.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F

from train.config import ObjectiveConfig
from train.data import format as fmt
from train.data.generate import GeneratorConfig, render_sequence_frame, setup_sequence
from train.data.loader import RigDataset

SKY_DEPTH = 120.0   # metres given to pixels without depth (the model's max_depth)
# Scales of the sweep: 3% steps near 1 (the tolerance of the check), coarser outside.
SCALES = (0.5, 0.6, 0.7, 0.8, 0.85, 0.9, 0.94, 0.97, 1.0, 1.03, 1.06, 1.1, 1.15, 1.25, 1.5, 1.75, 2.0)
TURN_DEG = -33.0
SEARCH_FRAMES = 400   # frames of the generated path searched for a straight and a turning frame

# Terms and the sweep variants in which physics makes them scale-sensitive:
#   "kept":   body translation kept metric while depth is scaled (every warp sees the error);
#   "scaled": translation scaled with the depth (temporal warps are then nearly invariant;
#             only the metric extrinsics and the camera height pin the scale).
SCALE_SENSITIVE = {
    "photo_t": ("kept",), "photo_wv_s": ("kept", "scaled"), "photo_cv_s": ("kept", "scaled"),
    "photo_wv_st": ("kept", "scaled"), "photo_cv_st": ("kept", "scaled"),
    "sdc": ("kept", "scaled"), "snc": ("kept", "scaled"), "ch": ("kept", "scaled"), "vpc": ("scaled",),
}
# Measured, not pinned: MVRC compares two warps into the same source camera at t and t+tau,
# i.e. a temporal consistency of that camera; with the motion scaled with the depth it is
# minimised by the smallest motion (s = 0.5 on the straight drive), and with the motion
# kept its minimum is shallow (1-2% deep, at s = 1-1.06 at 48x80). It is a consistency
# term, not a scale term; the table lists its sweep.
WEAK = {"photo_mvrc": ("kept",)}
# Terms exempt from the scale checks by nature (each op's docstring says why):
EXEMPT = {
    "nc": "scale-invariant (normals of s*D are those of D)",
    "smooth": "scale-invariant (mean-normalised disparity) and minimised by a constant disparity, not the truth",
    "dsc": "scale-invariant (mean-normalised disparity) and minimised by a constant disparity, not the truth",
    "prior_disp": "scale-invariant (disparity and prior both with scale and shift removed)",
}
# Terms exempt from the noise check, and why (measured: benchmarks/results/training/physics_terms-cpu-intel-xeon-processor-1threads.md).
NOISE_EXEMPT = {
    "smooth": EXEMPT["smooth"], "dsc": EXEMPT["dsc"],
    "vpc": "no depth input (motion only)",
    "pnc_t": "the prior's normals on both sides: the depth only moves where they are sampled, the prior's normals "
             "are nearly constant on each surface and carry their own error (1 - |cos| ~0.1-0.2 at the truth), so "
             "smooth depth noise changes the term by less than that error, in either direction",
    "pnc_s": "as pnc_t", "pnc_st": "as pnc_t", "pnc_mvrc": "as pnc_t",
}


@dataclasses.dataclass
class Case:
    name: str
    angle_deg: float
    batch: Dict[str, torch.Tensor]
    rig: object
    root: str = ""


def _pick_frames(cfg: GeneratorConfig, n: int = SEARCH_FRAMES) -> Dict[str, int]:
    """Frame indices (with a neighbour either side) of a straight drive and of the turn whose
    articulation is closest to TURN_DEG."""
    setup = setup_sequence(cfg, 0, n)
    a = setup.motion.articulation[:, 0]
    k = torch.arange(n)
    inner = (k >= 1) & (k <= n - 2)
    # Straight: smallest articulation whose neighbours are also straight (no yaw rate).
    straightness = a.abs() + torch.roll(a, 1).abs() + torch.roll(a, -1).abs()
    straight = int(torch.where(inner, straightness, torch.full_like(a, math.inf)).argmin())
    turn = int(torch.where(inner, (a - math.radians(TURN_DEG)).abs(), torch.full_like(a, math.inf)).argmin())
    return {"straight": straight, "turning": turn}


def write_cases(root: os.PathLike, height: int, width: int, seed: int = 0) -> Dict[str, float]:
    """A dataset at ``root`` with one 3-frame sequence per case (frames k-1, k, k+1 of the
    generated path), rendered at ``height x width``; returns case -> articulation (deg)."""
    from articu_ops.rig import load_rig
    root = Path(root)
    cfg = GeneratorConfig(height=height, width=width, movers=0, lidar_azimuth_steps=256, seed=seed)
    rig = load_rig(cfg.rig)
    picks = _pick_frames(cfg)
    setup = setup_sequence(cfg, 0, SEARCH_FRAMES, rig)
    root.mkdir(parents=True, exist_ok=True)
    fmt.write_json_atomic(root / fmt.RIG_JSON, rig.to_dict())
    fmt.write_json_atomic(root / fmt.DATASET_JSON, {"format": fmt.FORMAT_NAME, "version": fmt.FORMAT_VERSION,
                                                    "rig": fmt.RIG_JSON, "sequences": sorted(picks)})
    angles = {}
    for name, k in picks.items():
        seq = root / name
        seq.mkdir(exist_ok=True)
        fmt.write_json_atomic(seq / fmt.SEQUENCE_JSON, {
            "n_frames": 3, "fps": cfg.fps, "image_size": {"height": height, "width": width},
            "cameras": list(rig.camera_names), "bodies": [b.name for b in rig.bodies],
            "lidars": {b.name: b.lidar for b in rig.bodies}, "depth_scale": fmt.DEPTH_SCALE})
        for j, kk in enumerate((k - 1, k, k + 1)):
            if fmt.frame_complete(seq / fmt.frame_name(j)):
                continue
            f = render_sequence_frame(cfg, setup, 0, kk)
            f["meta"]["index"] = j
            fmt.write_frame(seq / fmt.frame_name(j), f["meta"], f["image"], f["depth"], f["label"], f["prior"],
                            f["lidar"], rig.camera_names, {b.name: b.lidar for b in rig.bodies})
        angles[name] = math.degrees(float(setup.motion.articulation[k, 0]))
    return angles


def load_cases(root: os.PathLike, height: Optional[int] = None, width: Optional[int] = None) -> List[Case]:
    """The samples of :func:`write_cases` through the loader (at ``height x width``)."""
    out = []
    for name in ("straight", "turning"):
        ds = RigDataset(root, height, width, sequences=[name])
        b = torch.utils.data.default_collate([ds[0]])
        angle = math.degrees(float(b["articulation"][0, 1, 0]))
        out.append(Case(name, angle, b, ds.rig, str(root)))
    return out


def cached_cases(height: int, width: int, stored: Optional[Tuple[int, int]] = None, seed: int = 0) -> List[Case]:
    """:func:`load_cases` of a dataset generated once per size in the temp folder."""
    sh, sw = stored or (height, width)
    root = Path(tempfile.gettempdir()) / f"articu_physics_v1_{sh}x{sw}_{seed}"
    done = root / ".complete"
    if not done.exists():
        write_cases(root, sh, sw, seed)
        done.write_text("ok")
    return load_cases(root, height, width)


def stored_depth(case: Case) -> torch.Tensor:
    """``(n_cams, 1, h, w)`` dense depth at t as stored (before the loader resizes it)."""
    seq = Path(case.root) / case.name / fmt.frame_name(1)
    meta = fmt.read_json(seq / fmt.FRAME_JSON)
    return torch.stack([fmt.read_depth(seq / meta["cameras"][c]["depth"], fmt.DEPTH_SCALE)
                        for c in case.rig.camera_names])


def hidden_prior_shifts(case: Case) -> torch.Tensor:
    """``(3 * n_cams,)`` the generator's hidden prior shifts, slots t-1, t, t+1 (tests only)."""
    out = []
    for j in range(3):
        meta = fmt.read_json(Path(case.root) / case.name / fmt.frame_name(j) / fmt.FRAME_JSON)
        out += [meta["prior_affine"][c][1] for c in case.rig.camera_names]
    return torch.tensor(out, dtype=torch.float32)


# ---------------------------------------------------------------- evaluating terms

def all_terms_config(**kw) -> ObjectiveConfig:
    """Every term on with weight 1 (the weights do not enter the unweighted terms)."""
    base = ObjectiveConfig()
    w = {f"w_{k}": 1.0 for k in base.term_weights()}
    w.update(kw)
    return dataclasses.replace(base, **w)


def only_config(terms: Sequence[str], **kw) -> ObjectiveConfig:
    """Only ``terms`` on (weight 1): a cheaper objective for one term's variants."""
    base = ObjectiveConfig()
    w = {f"w_{k}": (1.0 if k in terms else 0.0) for k in base.term_weights()}
    w.update(kw)
    return dataclasses.replace(base, **w)


def make_objective(rig, cfg: ObjectiveConfig):
    from train.objective import Objective
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return Objective(rig, cfg)


def gt_depth(batch) -> torch.Tensor:
    D = batch["depth_gt"].flatten(0, 1).float()
    return torch.where(D > 0, D, torch.full_like(D, SKY_DEPTH))


def smooth_noise(D: torch.Tensor, amplitude: float, seed: int, cells: Tuple[int, int] = (3, 5)) -> torch.Tensor:
    """``D * exp(amplitude * n)`` with ``n`` a smooth unit-variance field per image (a network's
    low-frequency error, as in the prior's simulation)."""
    g = torch.Generator().manual_seed(seed)
    n = torch.randn(D.shape[0], 1, *cells, generator=g, dtype=torch.float64)
    n = F.interpolate(n, size=D.shape[-2:], mode="bicubic", align_corners=False)
    n = n / n.flatten(1).std(1).clamp_min(1e-6)[:, None, None, None]
    return D * torch.exp(amplitude * n).to(D.dtype)


def evaluate(obj, batch, D: torch.Tensor, motion: torch.Tensor) -> Dict[str, float]:
    with torch.no_grad():
        _, terms, _ = obj(batch, {0: 1.0 / D}, {0: D}, motion)
    return {k: float(v) for k, v in terms.items()}


def scaled_motion(batch, s: float, variant: str) -> torch.Tensor:
    T = batch["gt_body_motion"].clone().float()
    if variant == "scaled":
        T[..., :3, 3] *= s
    return T


def sweep(obj, batch, variant: str, scales: Sequence[float] = SCALES) -> Dict[str, List[float]]:
    """term -> its values at ``gt_depth * s`` for ``s`` in ``scales``."""
    D = gt_depth(batch)
    out: Dict[str, List[float]] = {}
    for s in scales:
        for k, v in evaluate(obj, batch, D * s, scaled_motion(batch, s, variant)).items():
            out.setdefault(k, []).append(v)
    return out


def argmin_scale(values: Sequence[float], scales: Sequence[float] = SCALES) -> float:
    """The scale of the smallest value (of the one nearest 1 among equal smallest values: a
    term invariant in a case, VPC on a straight drive, is minimal at 1 too)."""
    lo = min(values)
    return float(min((s for s, v in zip(scales, values) if v <= lo), key=lambda s: abs(math.log(s))))


# ---------------------------------------------------------------- the table

_PLAIN = {"prior_affine": "zero_shift", "ch_min_support": 0.0, "sdc_occlusion": None, "sdc_prior_far": None,
          "sdc_min_support": 0.0, "sdc_keep": 1.0}
VARIANTS = {   # name -> ObjectiveConfig overrides (on top of all terms at weight 1)
    "before: main job (ch_normals=prior, zero-shift prior, plain means)": {"ch_normals": "prior", **_PLAIN},
    "before: paper CH (estimated normals), zero-shift prior, plain means": dict(_PLAIN),
    "after: defaults (estimated-normal CH, fitted prior, support-weighted CH, robust SDC)": {},
    "after: ch_normals=prior (fitted prior)": {"ch_normals": "prior"},
    "after: ch_mask=estimated, ch_normals=prior": {"ch_mask": "estimated", "ch_normals": "prior"},
}


def valid_fractions(obj, batch, s: float) -> Dict[str, float]:
    """Fraction of valid pixels per photometric group kind at ``gt_depth * s`` (kept motion)."""
    from articu_ops.contexts import Kind
    D = gt_depth(batch) * s
    with torch.no_grad():
        _, _, aux = obj(batch, {0: 1.0 / D}, {0: D}, batch["gt_body_motion"].float())
    v, k = aux["photo_valid"], aux["photo_group_kind"]
    names = {int(Kind.TEMPORAL): "T", int(Kind.WV_SPATIAL): "WV-S", int(Kind.CV_SPATIAL): "CV-S",
             int(Kind.WV_SPATIAL_TEMPORAL): "WV-ST", int(Kind.CV_SPATIAL_TEMPORAL): "CV-ST", 5: "MVRC"}
    return {names[int(kk)]: float(v[k == kk].float().mean()) for kk in torch.unique(k)}


def report(cases: List[Case], variants: Dict[str, dict], noise=(0.1, 0.2), seeds=(0, 1)) -> str:
    lines = [f"Scales s: {' '.join(str(s) for s in SCALES)}. 'kept': body translation kept metric; 'scaled': "
             f"translation scaled with s. 'noise': min over amplitudes {noise} x seeds {seeds} of "
             "term(noisy) / term(GT) (> 1: the term rises). Exempt from the scale check by nature: "
             + "; ".join(f"{k}: {v}" for k, v in EXEMPT.items()) + ". Exempt from the noise check: "
             + "; ".join(f"{k}: {v}" for k, v in NOISE_EXEMPT.items()) + ". Weak scale terms (listed, not "
             "required): " + ", ".join(WEAK) + "."]
    for vname, kw in variants.items():
        obj = make_objective(cases[0].rig, all_terms_config(**kw))
        lines.append(f"\n### {vname}\n\noverrides: `{kw or 'none'}`\n")
        for case in cases:
            b = case.batch
            D = gt_depth(b)
            T = b["gt_body_motion"].float()
            at_gt = evaluate(obj, b, D, T)
            noisy: Dict[str, List[float]] = {}
            for a in noise:
                for sd in seeds:
                    for k, v in evaluate(obj, b, smooth_noise(D, a, sd), T).items():
                        noisy.setdefault(k, []).append(v / at_gt[k] if at_gt[k] else math.inf)
            sw = {v: sweep(obj, b, v) for v in ("kept", "scaled")}
            lines.append(f"\n{case.name} (articulation {case.angle_deg:+.1f} deg, "
                         f"{b['images'].shape[-2]}x{b['images'].shape[-1]})\n")
            lines.append("| term | at GT | argmin s kept | argmin s scaled | noise | sweep kept | sweep scaled |")
            lines.append("|---|---|---|---|---|---|---|")
            for k in at_gt:
                flag = lambda v: "" if (k not in SCALE_SENSITIVE or v not in SCALE_SENSITIVE[k]) else (  # noqa: E731
                    " ok" if 0.97 <= argmin_scale(sw[v][k]) <= 1.03 else " **FAIL**")
                if k in NOISE_EXEMPT:
                    noise_flag = ""
                else:
                    noise_flag = " ok" if min(noisy[k]) > 1 else " **FAIL**"
                lines.append(f"| {k} | {at_gt[k]:.4g} | {argmin_scale(sw['kept'][k])}{flag('kept')} | "
                             f"{argmin_scale(sw['scaled'][k])}{flag('scaled')} | {min(noisy[k]):.3f}{noise_flag} | "
                             + " ".join(f"{v:.4g}" for v in sw["kept"][k]) + " | "
                             + " ".join(f"{v:.4g}" for v in sw["scaled"][k]) + " |")
    fr = {s: valid_fractions(make_objective(cases[0].rig, all_terms_config()), cases[0].batch, s)
          for s in (0.5, 1.0, 1.5, 2.0)}
    lines.append(f"\nValid-pixel fractions of the photometric groups ({cases[0].name}, kept motion): "
                 + "; ".join(f"s={s}: " + ", ".join(f"{k} {v:.2f}" for k, v in f.items()) for s, f in fr.items()))
    return "\n".join(lines)


def extras(h: int = 48, w: int = 80, stored: Tuple[int, int] = (64, 112)) -> str:
    """Two checks beside the sweeps: CH at the truth with ground truth resized by the loader
    (resize_depth) and by nearest neighbour, and the ground support per camera with and
    without ch_min_support."""
    lines = [f"\n## Ground truth resized: generated at {stored[0]}x{stored[1]}, loaded at {h}x{w}\n",
             "| CH variant | case | CH at GT native | resize_depth (argmin s, scaled) | nearest (argmin s, scaled) |",
             "|---|---|---|---|---|"]
    native, resized = cached_cases(h, w), cached_cases(h, w, stored)
    for name, kw in (("ch_normals=estimated", {}), ("ch_normals=prior", {"ch_normals": "prior"})):
        for nat, rs in zip(native, resized):
            obj = make_objective(rs.rig, only_config(("ch",), **kw))
            T = rs.batch["gt_body_motion"].float()
            b = dict(rs.batch)
            b["depth_gt"] = F.interpolate(stored_depth(rs), size=(h, w), mode="nearest-exact")[None]
            row = [evaluate(obj, nat.batch, gt_depth(nat.batch), T)["ch"]]
            for bb in (rs.batch, b):
                sw = sweep(obj, bb, "scaled")["ch"]
                row += [sw[SCALES.index(1.0)], argmin_scale(sw)]
            lines.append(f"| {name} | {nat.name} | {row[0]:.4f} | {row[1]:.4f} ({row[2]}) | {row[3]:.4f} ({row[4]}) |")
    lines += [f"\n## Ground support per camera ({stored[0]}x{stored[1]}, generated at this size)\n",
              "| case | ch_mask | CH at GT, plain per-camera mean | with ch_min_support 0.01 | ground pixels per camera |",
              "|---|---|---|---|---|"]
    for c in cached_cases(*stored):
        D = gt_depth(c.batch)
        for mask in ("prior", "estimated"):
            vals = []
            for kw in ({"ch_min_support": 0.0}, {}):
                obj = make_objective(c.rig, only_config(("ch",), ch_mask=mask, **kw))
                with torch.no_grad():
                    _, t, aux = obj(c.batch, {0: 1 / D}, {0: D}, c.batch["gt_body_motion"].float())
                vals.append(float(t["ch"]))
            px = aux["ground"].flatten(1).sum(1).tolist()
            lines.append(f"| {c.name} | {mask} | {vals[0]:.4f} | {vals[1]:.4f} | {px} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=None, help="markdown file to write (default: print)")
    p.add_argument("--height", type=int, default=64)
    p.add_argument("--width", type=int, default=112)
    p.add_argument("--stored-height", type=int, default=None, help="generate at this size, let the loader resize")
    p.add_argument("--stored-width", type=int, default=None)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--extras", action="store_true", help="only the resize and ground-support checks")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    sizes = [((args.height, args.width), None)]
    if args.stored_height:
        sizes.append(((args.height, args.width), (args.stored_height, args.stored_width)))
    t0 = time.time()
    if args.extras:
        text = ("# Physics of the objective: resize and ground-support checks (CPU)\n\nRegenerate: "
                "`python -m train.physics " + " ".join(argv if argv is not None else sys.argv[1:]) + "`\n" + extras()
                + f"\n\n({time.time() - t0:.0f} s)\n")
        _write(args.out, text)
        return 0
    parts = ["# Physics of the objective's terms at the ground truth (CPU)\n",
             "Regenerate: `python -m train.physics " + " ".join(argv if argv is not None else sys.argv[1:]) + "`\n",
             "Generated samples (train.data.generate, no moving cars): a straight drive and the turn closest to "
             f"{TURN_DEG:.0f} deg articulation, frames t-1, t, t+1; ground-truth depth (sky {SKY_DEPTH:.0f} m) and "
             "ground-truth body motion fed into train.objective.Objective with every term at weight 1.\n"]
    for (h, w), stored in sizes:
        cases = cached_cases(h, w, stored)
        parts.append(f"\n## {h}x{w}" + (f", generated at {stored[0]}x{stored[1]} and resized by the loader"
                                         if stored else ", generated at this size") + "\n")
        parts.append(report(cases, VARIANTS))
    parts.append(f"\n\n({time.time() - t0:.0f} s on {torch.get_num_threads()} threads)\n")
    _write(args.out, "\n".join(parts))
    return 0


def _write(out: Optional[str], text: str) -> None:
    if not out:
        print(text)
        return
    fmt.write_text_atomic(out, text)


if __name__ == "__main__":
    raise SystemExit(main())
