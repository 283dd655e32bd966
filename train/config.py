"""One configuration for networks, objective, data, training and evaluation.

Every loss weight below states where its default comes from. The paper (ArticuSurDepth)
gives alpha = 0.85 in pe, Adam(0.9, 0.999), lr 1e-4, 20 epochs, 384x640, tau in {t-1, t+1},
batch 1 per GPU, and no loss weights; where a peer codebase sets the same term we take
its value (see /work/shared/notes/peer-codebases.md), otherwise the value is ours and says
so. A weight of 0 switches its term off (it is then not computed at all).

Overrides from the command line: ``--set objective.w_sdc=0 --set model.layers=34``
(:func:`apply_overrides`); tuples as ``0,1,2`` (empty: ``--set objective.cv_spatial=``).
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple


@dataclass
class ModelConfig:
    layers: int = 18                    # ResNet-18 or 34 (CVCDepth/VFDepth/MCDP: 18 or 34)
    weights: Optional[str] = None       # encoders' initial weights: None random, "imagenet" torchvision's from the
                                        # local torch hub cache, or a path to a ResNet state_dict
    norm: str = "batch"                 # batch | group (per-sample: DDP-exact without SyncBN) | syncbatch (GPU DDP)
    min_depth: float = 0.1              # disparity range of the sigmoid (SurroundDepth 0.1-200 m)
    max_depth: float = 120.0
    focal_scale: float = 300.0          # CVCDepth's depth *= fx / 300, with fx of a 640-wide image (below)
    focal_ref_width: int = 640          # fx is rescaled to this width first, so the range does not shrink at low resolution
    init_depth: Optional[float] = 10.0  # disparity head bias giving this depth (m) at init; None: monodepth2's 0
                                        # (~0.2 m: fine monocularly, but spatial contexts with metric extrinsics
                                        # then see no overlap and give no gradient until depth grows)
    scales: Tuple[int, ...] = (0,)      # decoder output scales used by the loss (CVCDepth: [0]; monodepth2: 0-3)
    pose: str = "joint"                 # joint: all cameras of a body, learnable weights (GeoSurDepth / paper J_f-J_r)
                                        # single: one camera per body (the paper's C6-C4 variant)
    pose_cameras: Tuple[str, ...] = ("C6", "C4")   # for pose=single: one camera name per body, body order
    pose_rot_scale: float = 0.01        # decoder output -> axis-angle (monodepth2: 0.01)
    pose_trans_scale: float = 0.1       # decoder output -> metres; monodepth2's 0.01 suits its ~0.2 m initial depth
                                        # (metre motions need large outputs); 1.0 let the translation, and the
                                        # depth scale with it, drift up 2.5-3x on the short CPU schedule
    pose_scale: float = 1.0             # pose encoder input resized by this factor (monodepth2: 1; <1 saves CPU time)


@dataclass
class ObjectiveConfig:
    # --- which contexts exist (articu_ops.contexts.ContextConfig); CV types 0/1/2 of Table I
    temporal: bool = True
    wv_spatial: bool = True
    cv_spatial: Tuple[int, ...] = (0, 1, 2)
    wv_spatial_temporal: bool = True
    cv_spatial_temporal: Tuple[int, ...] = (0, 1, 2)
    mvrc: bool = True
    taus: Tuple[int, ...] = (-1, 1)                 # paper: t-1, t+1
    # --- photometric terms (one fused call; a term's weight 0 drops its groups)
    w_photo_t: float = 1.0        # monodepth2 / all peers: the temporal term has weight 1
    w_photo_wv_s: float = 0.03    # CVCDepth / VFDepth spatio_coeff 0.03
    w_photo_cv_s: float = 0.03    # paper adds CV contexts to the same L_p^S: same weight as WV
    w_photo_wv_st: float = 0.1    # CVCDepth / VFDepth spatio_tempo_coeff 0.1
    w_photo_cv_st: float = 0.1    # same as WV (paper: one lambda_ST)
    w_photo_mvrc: float = 0.2     # CVCDepth sp_tp_recon_con_loss_weight 0.2 (DDAD)
    automask: bool = True         # monodepth2 auto-mask on the temporal min
    temporal_border: bool = True  # FSM_stable temporal_border: border padding for temporal warps (spatial: zeros)
    # --- depth smoothness and geometric terms
    w_smooth: float = 1e-3        # monodepth2 / SurroundDepth / MCDP disparity_smoothness 1e-3 (/2^scale)
    w_sdc: float = 1e-3           # CVCDepth spatial_depth_consistency_loss_weight 0.001 (metres)
    w_nc: float = 0.05            # GeoSurDepth L_NC: no public value; ours (~0.1 x photometric at init)
    w_dsc: float = 0.01           # GeoSurDepth L_DSC: no public value; ours
    w_prior_disp: float = 1.0     # not in the paper: the disparity against the prior, scale and shift removed
                                  # (articu_ops.pointwise.affine_invariant_disparity_loss), mean over model.scales.
                                  # On by default: without it a from-scratch network copies texture into depth
                                  # (held-out median-scaled Abs Rel 0.76-0.95 with the true motion, 0.17-0.19 with it,
                                  # benchmarks/results/training/learning-cpu-*.md); 0: the paper's objective
    w_snc: float = 0.05           # paper L_SNC: no value given; ours, same as NC
    snc_mode: str = "direct"      # direct: L_SNC (paper); depth: GeoSurDepth's depth-interpolation ~L_NC (ablation)
    w_pnc_t: float = 0.05         # paper L_PNC (T, S, ST, MVRC): no value given; ours, same as NC
    w_pnc_s: float = 0.05
    w_pnc_st: float = 0.05
    w_pnc_mvrc: float = 0.05
    w_ch: float = 0.1             # paper L_CH (metres): no value given; ours. With prior_disp holding the shape,
                                  # 0.1 keeps the scale at 0.95-1.12 of the truth; 0.01 let it drift to 3.6x
                                  # (benchmarks/results/training/learning-cpu-*.md)
    ch_mask: str = "prior"        # prior: ground from the prior's normals (paper); estimated: from the estimated depth (ablation)
    ch_normals: str = "estimated" # normals in h = N . P: estimated (paper) | prior: the prior's normals, so the term
                                  # moves only the depth (the paper form at 10x weight drags depth far too low early on).
                                  # Default estimated: at the truth 2 cm and minimal at s = 1; prior (shift fitted,
                                  # prior_affine=fit) is minimal at s = 1-1.03 but reads the prior's normal error as
                                  # ~0.15 m (benchmarks/results/training/physics_terms-cpu-intel-xeon-processor-1threads.md)
    ground_thr_deg: Optional[float] = None   # s_thr; None: articu_ops.pointwise's default
    ch_min_support: float = 0.01  # ground pixels (fraction of the image) a camera needs for full weight in CH; fewer
                                  # weigh proportionally (one stray "ground" pixel cannot dominate); 0: plain per-camera mean
    prior_affine: str = "fit"     # fit: the prior's disparity shift fitted per image to the detached predicted depth
                                  # before its normals are taken (unbiased prior normals: CH, NC, PNC); zero_shift:
                                  # GeoSurDepth's pseudo depth mean/prior (tilted normals, CH 15-20% too near)
    prior_fit_stride: int = 4     # that fit reads every 4th pixel each way: two parameters per image need far fewer
                                  # samples than a map holds (same shifts as the full fit on the physics cases)
    sdc_occlusion: Optional[float] = 0.05   # SDC skips target pixels the source sees a surface >5% nearer in front of
                                            # (occluded there); None: CVCDepth's form (every valid pixel)
    sdc_seen_through: Optional[float] = 1.0 # with sdc_occlusion: also where the source sees past the target point
                                            # (>2x farther: aliasing at thin or grazing surfaces); None: keep them
    sdc_edge: Optional[float] = 0.1         # with sdc_occlusion: also where a bilinear tap sits on a source depth edge
                                            # (3x3 span >10%: the sample blends two surfaces); None: keep them
    sdc_prior_far: Optional[float] = 100.0  # SDC skips pixels the fitted prior puts beyond 100 m (sky: a made-up
                                            # depth, tens of metres of "error" at the truth); None: keep them
    sdc_min_support: float = 0.01 # as ch_min_support, for a camera's SDC pixels (a few aliased pixels of a small overlap)
    sdc_keep: float = 0.9         # SDC per-group trimmed mean: the 90% smallest errors (edge blends dominate the rest);
                                  # 1: plain mean (CVCDepth)
    w_vpc: float = 0.1            # paper L_VPC: no value; VFDepth's FSM pose-consistency weight 0.1
    vpc_lambda_r: float = 1.0     # paper lambda_R, lambda_t: no values; 1
    vpc_lambda_t: float = 1.0
    use_masks: bool = True        # self-occlusion masks on targets and sources

    def term_weights(self) -> Dict[str, float]:
        return {f.name[2:]: getattr(self, f.name) for f in dataclasses.fields(self) if f.name.startswith("w_")}


@dataclass
class DataConfig:
    root: str = "data/synthetic"  # on-disk dataset (train.data); generated by the main job if missing
    rig: str = "articulated_10cam"
    height: int = 64
    width: int = 112
    split_train: str = "train"
    split_val: str = "val"
    num_workers: int = 0
    val_sequences: int = 1        # the last N sequences of the dataset are the evaluation split
    augment: bool = True          # colour augmentation of the network input (train split only)
    mask_source: str = "label"    # label (stored self-occlusion labels) | boxes (ray-cast body boxes)
    ref_pose_source: str = "angle"   # angle (ball joint) | icp: T_LiLj source of the dataset
    decode_cache: Optional[str] = None   # folder of decoded frames (RigDataset's decode_cache): PNGs decoded once


@dataclass
class TrainConfig:
    out: str = "runs/default"
    epochs: int = 20              # paper: 20
    max_steps: Optional[int] = None   # stop after this many optimiser steps (short schedules); None: epochs
    max_minutes: Optional[float] = None   # wall-clock cap of one run (checkpoints and stops); None: none
    batch_size: int = 1           # per process (paper: 1 per GPU)
    lr: float = 1e-4              # paper / all peers
    betas: Tuple[float, float] = (0.9, 0.999)   # paper
    lr_step: int = 15             # StepLR step in epochs (monodepth2 / CVCDepth StepLR(15, 0.1))
    lr_step_unit: str = "epoch"   # epoch | step
    lr_gamma: float = 0.1
    warmup_steps: int = 0         # linear learning-rate ramp over the first steps; 0: none (paper, peers)
    amp: bool = False             # bf16/fp16 autocast on GPU for the networks (losses stay float32)
    channels_last: bool = False   # the networks' weights and inputs in channels-last memory order (GPU tensor cores)
    cudnn_benchmark: bool = True  # cuDNN autotuning on GPU (the shapes of a run do not change)
    compile_networks: bool = False   # torch.compile the depth and pose networks (first steps compile)
    cuda_graph: bool = False      # replay the objective's forward and backward from CUDA graphs (GPU; train.graphs)
    seed: int = 0
    log_every: int = 10
    image_every: int = 200
    ckpt_every: int = 500
    device: str = "auto"          # auto | cpu | cuda
    threads: Optional[int] = None
    deterministic: bool = True    # torch deterministic algorithms on CPU (exact resume)
    eval_every: int = 0           # evaluate on the held-out split every N steps into eval_curve.jsonl (0: never)
    eval_samples: int = 0         # held-out samples of each such evaluation, evenly spaced (0: all)
    gt_motion: bool = False       # diagnostic: warp with the dataset's true body motions instead of the pose network's
    keep_checkpoints: Optional[int] = 3   # newest step_XXXXXXX.pt files kept (older ones deleted); None: all
    on_nonfinite: str = "stop"    # a non-finite loss or gradient: stop (error naming step, samples, terms) | skip
                                  # (no update for that step; counted and reported)


@dataclass
class EvalConfig:
    min_depth: float = 0.1
    max_depth: float = 100.0      # the paper evaluates metric depth up to 100 m
    gt: str = "dense"             # dense | lidar
    median_scaling: bool = False  # metric (paper) vs per-image median-scaled
    mask_dynamic: bool = False
    mask_self: bool = True        # leave out the rig's own bodies (the samples' self-occlusion masks): the other
                                  # chassis at 1-3 m is masked out of training and says nothing of the scene
                                  # (VFDepth / SurroundDepth evaluate DDAD with its self-occlusion masks)
    num_vis: int = 4


@dataclass
class Config:
    model: ModelConfig = field(default_factory=ModelConfig)
    objective: ObjectiveConfig = field(default_factory=ObjectiveConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def to_dict(self) -> Dict[str, Any]:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: Dict[str, Any]) -> "Config":
        cfg = Config()
        for section, values in d.items():
            sub = getattr(cfg, section)
            for k, v in values.items():
                if f"{section}.{k}" in REMOVED_KEYS:   # configs saved by older versions still load
                    continue
                _set(sub, f"{section}.{k}", k, v)
        return cfg

    def validate(self) -> "Config":
        """:func:`validate`: every value's type and range, all problems in one :class:`ConfigError`."""
        return validate(self)

    def save(self, path: str) -> None:
        """Written to a temporary file and renamed: a reader sees the old file or the new one."""
        from train.data.format import write_text_atomic
        write_text_atomic(path, json.dumps(self.to_dict(), indent=2))

    @staticmethod
    def load(path: str) -> "Config":
        try:
            with open(path) as f:
                d = json.load(f)
        except FileNotFoundError:
            raise ConfigError(f"{path}: no such config file") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ConfigError(f"{path}: corrupt JSON ({e})") from None
        if not isinstance(d, dict) or not all(isinstance(v, dict) for v in d.values()):
            raise ConfigError(f"{path}: expected an object of sections (model, objective, data, train, eval)")
        return Config.from_dict(d)


class ConfigError(ValueError):
    """A configuration value is out of its range; the message names every bad key."""


# Keys a resumed run may change: where it stops, how it logs and where it runs. Everything else
# shaped the saved weights, optimiser state or sample order.
# Keys older versions wrote that no longer exist (every op is part of articu_ops: nothing to drop).
REMOVED_KEYS = frozenset({"objective.allow_missing"})

RESUME_CHANGEABLE = ("train.out", "train.epochs", "train.max_steps", "train.max_minutes", "train.log_every",
                     "train.image_every", "train.ckpt_every", "train.keep_checkpoints", "train.on_nonfinite",
                     "train.eval_every", "train.eval_samples", "train.channels_last", "train.cudnn_benchmark",
                     "train.compile_networks", "train.cuda_graph",
                     "train.device", "train.threads", "data.num_workers", "data.decode_cache", "eval.")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_real(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def validate(cfg: "Config") -> "Config":
    """Check every value's type and range; raises :class:`ConfigError` listing all problems at once."""
    errs: List[str] = []

    def need(ok: bool, key: str, expected: str, value) -> None:
        if not ok:
            errs.append(f"config key '{key}' must be {expected}, got {value!r}")

    def integer(key, lo=None, optional=False):
        v = _get(cfg, key)
        if v is None and optional:
            return
        need(_is_int(v) and (lo is None or v >= lo), key, f"an integer >= {lo}" if lo is not None else "an integer", v)

    def real(key, lo=None, hi=None, lo_open=False, hi_open=False, optional=False):
        v = _get(cfg, key)
        if v is None and optional:
            return
        ok = _is_real(v) and math.isfinite(v)
        if ok and lo is not None:
            ok = v > lo if lo_open else v >= lo
        if ok and hi is not None:
            ok = v < hi if hi_open else v <= hi
        rng = ""
        if lo is not None:
            rng += f" {'>' if lo_open else '>='} {lo}"
        if hi is not None:
            rng += f"{' and' if rng else ''} {'<' if hi_open else '<='} {hi}"
        need(ok, key, "a finite number" + rng, v)

    def choice(key, options):
        v = _get(cfg, key)
        need(v in options, key, "one of " + ", ".join(repr(o) for o in options), v)

    def boolean(key):
        v = _get(cfg, key)
        need(isinstance(v, bool), key, "true or false", v)

    # model
    choice("model.layers", (18, 34))
    choice("model.norm", ("batch", "group", "syncbatch"))
    real("model.min_depth", 0, lo_open=True)
    real("model.max_depth", 0, lo_open=True)
    m = cfg.model
    if _is_real(m.min_depth) and _is_real(m.max_depth) and not m.min_depth < m.max_depth:
        errs.append(f"config keys 'model.min_depth' < 'model.max_depth' expected, got {m.min_depth} and {m.max_depth}")
    real("model.focal_scale", 0, lo_open=True)
    integer("model.focal_ref_width", 1)
    real("model.init_depth", 0, lo_open=True, optional=True)
    v = m.scales
    need(isinstance(v, tuple) and len(v) > 0 and all(_is_int(s) and 0 <= s <= 3 for s in v)
         and len(set(v)) == len(v), "model.scales", "distinct decoder scales in 0..3 (e.g. 0 or 0,1,2,3)", v)
    choice("model.pose", ("joint", "single"))
    for k in ("model.pose_rot_scale", "model.pose_trans_scale", "model.pose_scale"):
        real(k, 0, lo_open=True)
    # objective
    for k in ("temporal", "wv_spatial", "wv_spatial_temporal", "mvrc", "automask", "temporal_border", "use_masks"):
        boolean(f"objective.{k}")
    o = cfg.objective
    for k in ("cv_spatial", "cv_spatial_temporal"):
        v = getattr(o, k)
        need(isinstance(v, tuple) and all(t in (0, 1, 2) for t in v) and len(set(v)) == len(v),
             f"objective.{k}", "distinct cross-vehicle types among 0, 1, 2 (empty: none)", v)
    v = o.taus
    need(isinstance(v, tuple) and len(v) > 0 and all(_is_int(t) and t != 0 for t in v) and len(set(v)) == len(v),
         "objective.taus", "distinct non-zero frame offsets (e.g. -1,1)", v)
    weights = o.term_weights()
    for name in weights:
        real(f"objective.w_{name}", 0)
    if all(_is_real(w) and math.isfinite(w) and w >= 0 for w in weights.values()) and not any(weights.values()):
        errs.append("config keys 'objective.w_*': every loss weight is 0, so there is nothing to train; "
                    "set at least one weight > 0 (e.g. objective.w_photo_t=1)")
    choice("objective.snc_mode", ("direct", "depth"))
    choice("objective.ch_mask", ("prior", "estimated"))
    choice("objective.ch_normals", ("estimated", "prior"))
    choice("objective.prior_affine", ("fit", "zero_shift"))
    integer("objective.prior_fit_stride", 1)
    real("objective.ground_thr_deg", 0, 90, lo_open=True, hi_open=True, optional=True)
    real("objective.sdc_occlusion", 0, optional=True)
    real("objective.sdc_seen_through", 0, optional=True)
    real("objective.sdc_edge", 0, lo_open=True, optional=True)
    real("objective.vpc_lambda_r", 0)
    real("objective.vpc_lambda_t", 0)
    # data
    need(isinstance(cfg.data.root, str) and cfg.data.root != "", "data.root", "a dataset folder", cfg.data.root)
    integer("data.height", 1)
    integer("data.width", 1)
    integer("data.num_workers", 0)
    integer("data.val_sequences", 1)
    boolean("data.augment")
    choice("data.mask_source", ("label", "boxes"))
    choice("data.ref_pose_source", ("angle", "icp"))
    need(cfg.data.decode_cache is None or (isinstance(cfg.data.decode_cache, str) and cfg.data.decode_cache != ""),
         "data.decode_cache", "a folder or null", cfg.data.decode_cache)
    # train
    t = cfg.train
    need(isinstance(t.out, str) and t.out != "", "train.out", "a run folder", t.out)
    integer("train.epochs", 1)
    integer("train.max_steps", 1, optional=True)
    real("train.max_minutes", 0, lo_open=True, optional=True)
    integer("train.batch_size", 1)
    real("train.lr", 0, lo_open=True)
    v = t.betas
    need(isinstance(v, tuple) and len(v) == 2 and all(_is_real(b) and 0 <= b < 1 for b in v), "train.betas",
         "two numbers in [0, 1) (Adam's beta1, beta2)", v)
    integer("train.lr_step", 1)
    choice("train.lr_step_unit", ("epoch", "step"))
    real("train.lr_gamma", 0, lo_open=True)
    integer("train.warmup_steps", 0)
    boolean("train.amp")
    boolean("train.channels_last")
    boolean("train.cudnn_benchmark")
    boolean("train.compile_networks")
    boolean("train.cuda_graph")
    integer("train.seed", 0)
    integer("train.log_every", 1)
    integer("train.image_every", 0)
    integer("train.ckpt_every", 1)
    choice("train.device", ("auto", "cpu", "cuda"))
    integer("train.threads", 1, optional=True)
    boolean("train.deterministic")
    integer("train.eval_every", 0)
    integer("train.eval_samples", 0)
    boolean("train.gt_motion")
    integer("train.keep_checkpoints", 1, optional=True)
    choice("train.on_nonfinite", ("stop", "skip"))
    # eval
    real("eval.min_depth", 0, lo_open=True)
    real("eval.max_depth", 0, lo_open=True)
    e = cfg.eval
    if _is_real(e.min_depth) and _is_real(e.max_depth) and not e.min_depth < e.max_depth:
        errs.append(f"config keys 'eval.min_depth' < 'eval.max_depth' expected, got {e.min_depth} and {e.max_depth}")
    choice("eval.gt", ("dense", "lidar"))
    boolean("eval.median_scaling")
    boolean("eval.mask_dynamic")
    boolean("eval.mask_self")
    integer("eval.num_vis", 0)
    if errs:
        raise ConfigError("invalid configuration:\n  " + "\n  ".join(errs))
    return cfg


def _get(cfg: "Config", key: str):
    section, name = key.split(".", 1)
    return getattr(getattr(cfg, section), name)


def resume_changes(saved: Dict[str, Any], cfg: "Config") -> List[str]:
    """``section.key: saved -> new`` for each value of ``cfg`` that differs from the run's saved
    config and that a resumed run may not change (see :data:`RESUME_CHANGEABLE`)."""
    now = json.loads(json.dumps(cfg.to_dict()))
    old = json.loads(json.dumps(Config.from_dict(saved).to_dict()))
    out = []
    for section, values in now.items():
        for k, v in values.items():
            key = f"{section}.{k}"
            if any(key == c or (c.endswith(".") and key.startswith(c)) for c in RESUME_CHANGEABLE):
                continue
            if old.get(section, {}).get(k) != v:
                out.append(f"{key}: {old.get(section, {}).get(k)!r} -> {v!r}")
    return out


def _field(obj, name: str, key: str):
    for f in dataclasses.fields(obj):
        if f.name == name:
            return f
    raise KeyError(f"unknown config key '{key}' (known in this section: {', '.join(f.name for f in dataclasses.fields(obj))})")


def _convert(f, key: str, value: Any) -> Any:
    default = f.default if f.default is not dataclasses.MISSING else None
    ann = str(f.type)
    if isinstance(value, str):
        if ann.startswith("Tuple") or isinstance(default, tuple):
            if "str" in ann:
                return tuple(x for x in value.split(",") if x)
            try:
                if "float" in ann:
                    return tuple(float(x) for x in value.split(",") if x)
                return tuple(int(x) for x in value.split(",") if x)
            except ValueError:
                raise ConfigError(f"config key '{key}' expects comma-separated numbers, got {value!r}") from None
        if value.lower() in ("none", "null") and "Optional" in ann:
            return None
        if "bool" in ann:
            if value.lower() not in ("1", "0", "true", "false", "yes", "no", "on", "off"):
                raise ValueError(f"config key '{key}' expects a boolean, got {value!r}")
            return value.lower() in ("1", "true", "yes", "on")
        try:
            if "int" in ann:
                return int(value)
            if "float" in ann:
                return float(value)
        except ValueError:
            raise ConfigError(f"config key '{key}' expects {'an integer' if 'int' in ann else 'a number'}, "
                              f"got {value!r}") from None
        return value
    if isinstance(value, list):
        return tuple(value)
    return value


def _set(obj, key: str, name: str, value: Any) -> None:
    f = _field(obj, name, key)
    setattr(obj, name, _convert(f, key, value))


def apply_overrides(cfg: Config, overrides: Sequence[str]) -> Config:
    """``section.key=value`` strings applied in order (values parsed by the field's type)."""
    for item in overrides:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ValueError(f"override {item!r} must look like section.key=value (e.g. objective.w_sdc=0)")
        key, value = item.split("=", 1)
        section, name = key.split(".", 1)
        if not hasattr(cfg, section):
            raise KeyError(f"unknown config section '{section}' (model, objective, data, train, eval)")
        _set(getattr(cfg, section), key, name, value)
    return cfg


def within_vehicle_only(obj: ObjectiveConfig) -> ObjectiveConfig:
    """The within-vehicle baseline: no cross-vehicle contexts anywhere, no VPC."""
    return dataclasses.replace(obj, cv_spatial=(), cv_spatial_temporal=(), w_photo_cv_s=0.0, w_photo_cv_st=0.0,
                               w_vpc=0.0)


def term_names() -> List[str]:
    return list(ObjectiveConfig().term_weights())
