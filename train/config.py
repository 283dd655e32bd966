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
    w_snc: float = 0.05           # paper L_SNC: no value given; ours, same as NC
    snc_mode: str = "direct"      # direct: L_SNC (paper); depth: GeoSurDepth's depth-interpolation ~L_NC (ablation)
    w_pnc_t: float = 0.05         # paper L_PNC (T, S, ST, MVRC): no value given; ours, same as NC
    w_pnc_s: float = 0.05
    w_pnc_st: float = 0.05
    w_pnc_mvrc: float = 0.05
    w_ch: float = 0.01            # paper L_CH (metres): no value given; ours (L1 in metres is ~1 at init)
    ch_mask: str = "prior"        # prior: ground from the prior's normals (paper); estimated: from the estimated depth (ablation)
    ch_normals: str = "estimated" # normals in h = N . P: estimated (paper) | prior: the prior's normals, so the term
                                  # moves only the depth (the paper form at 10x weight drags depth far too low early on)
    ground_thr_deg: Optional[float] = None   # s_thr; None: articu_ops.pointwise's default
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
    amp: bool = False             # bf16/fp16 autocast on GPU for the networks (losses stay float32)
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


@dataclass
class EvalConfig:
    min_depth: float = 0.1
    max_depth: float = 100.0      # paper default protocol: 100 m (issue 7)
    gt: str = "dense"             # dense | lidar
    median_scaling: bool = False  # metric (paper) vs per-image median-scaled
    mask_dynamic: bool = False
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
                _set(sub, f"{section}.{k}", k, v)
        return cfg

    def save(self, path: str) -> None:
        with open(path, "w") as f:
            json.dump(self.to_dict(), f, indent=2)

    @staticmethod
    def load(path: str) -> "Config":
        with open(path) as f:
            return Config.from_dict(json.load(f))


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
            if "float" in ann:
                return tuple(float(x) for x in value.split(",") if x)
            return tuple(int(x) for x in value.split(",") if x)
        if value.lower() in ("none", "null") and "Optional" in ann:
            return None
        if "bool" in ann:
            if value.lower() not in ("1", "0", "true", "false", "yes", "no", "on", "off"):
                raise ValueError(f"config key '{key}' expects a boolean, got {value!r}")
            return value.lower() in ("1", "true", "yes", "on")
        if "int" in ann:
            return int(value)
        if "float" in ann:
            return float(value)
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
