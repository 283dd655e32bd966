"""The full ArticuSurDepth objective: every term is one call of an articu_ops API.

Terms (names as in :class:`train.config.ObjectiveConfig`, ``w_<name>`` is the weight):

==============  ==============================================================================
photo_t         temporal photometric, min over tau, auto-mask (one fused photometric call for
photo_wv_s      WV spatial                                       all six photometric terms;
photo_cv_s      CV spatial (types of ``cv_spatial``)             each term is the masked mean
photo_wv_st     WV spatial-temporal, min over tau                of its groups, per camera then
photo_cv_st     CV spatial-temporal                              over cameras)
photo_mvrc      MVRC (spatial warp vs spatial-temporal warp), min over tau
smooth          edge-aware smoothness of the mean-normalised disparity, / 2^scale
sdc             spatial depth consistency (CVCDepth), WV + CV spatial contexts
nc              target-view NC between estimated normals and the prior's normals
dsc             disparity smoothness consistency with the prior (GeoSurDepth)
snc             cross-view SNC on spatial contexts (estimated normals, direct interpolation);
                ``snc_mode="depth"``: GeoSurDepth's depth-interpolation ~L_NC instead
                (``pointwise.depth_interpolation_normal_consistency``)
pnc_t/s/st/mvrc pseudo (prior) normal consistency in every context, min over tau
ch              camera height on the ground mask (prior normals; or estimated: ablation)
vpc             cross-vehicle pose consistency of the predicted body motions
==============  ==============================================================================

Pixel masks: the self-occlusion masks of the sample on targets and sources, the ops'
reprojection validity, and each op's own invalid pixels. Reductions: per (rig, camera)
masked mean, then the mean over cameras (:func:`articu_ops.masked_mean`) - normalising
per rig keeps a data-parallel run equal to one process on the same global batch.
Photometric terms and smoothness are averaged over ``model.scales`` (depth upsampled to
full resolution, monodepth2); the geometric terms use scale 0.
"""
from __future__ import annotations

import dataclasses
import warnings
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

import articu_ops
from articu_ops import pointwise
from articu_ops.contexts import ContextConfig, ContextRows, Kind, build_context_graph
from articu_ops.poses import rig_vpc_loss
from articu_ops.rig import Rig

from train.config import ObjectiveConfig

MVRC_KIND = 5  # group kind of MVRC groups (after the five context kinds)

PHOTO_KINDS = {"photo_t": (Kind.TEMPORAL,), "photo_wv_s": (Kind.WV_SPATIAL,), "photo_cv_s": (Kind.CV_SPATIAL,),
               "photo_wv_st": (Kind.WV_SPATIAL_TEMPORAL,), "photo_cv_st": (Kind.CV_SPATIAL_TEMPORAL,),
               "photo_mvrc": (MVRC_KIND,)}
PNC_KINDS = {"pnc_t": (Kind.TEMPORAL,), "pnc_s": (Kind.WV_SPATIAL, Kind.CV_SPATIAL),
             "pnc_st": (Kind.WV_SPATIAL_TEMPORAL, Kind.CV_SPATIAL_TEMPORAL), "pnc_mvrc": (MVRC_KIND,)}
SPATIAL = (Kind.WV_SPATIAL, Kind.CV_SPATIAL)


def _lookup(*paths: str) -> Optional[Callable]:
    """First attribute path (``module.name``) under articu_ops that exists."""
    for p in paths:
        obj = articu_ops
        try:
            for part in p.split("."):
                if not hasattr(obj, part):
                    import importlib
                    obj = importlib.import_module(f"{obj.__name__}.{part}")
                else:
                    obj = getattr(obj, part)
            return obj
        except (ImportError, AttributeError):
            continue
    return None


def resolve_ops() -> Dict[str, Optional[Callable]]:
    """The loss ops this objective calls; None where not installed yet (issue 4)."""
    return {
        "depth_consistency": _lookup("depth_consistency", "reference.depth_consistency"),
        "normal_consistency": _lookup("normal_consistency", "reference.normal_consistency"),
        "pseudo_depth_from_prior": _lookup("pointwise.pseudo_depth_from_prior"),
        "target_normal_consistency": _lookup("pointwise.target_normal_consistency"),
        "edge_aware_smoothness": _lookup("pointwise.edge_aware_smoothness"),
        "disparity_smoothness_consistency": _lookup("pointwise.disparity_smoothness_consistency"),
        "ground_mask": _lookup("pointwise.ground_mask"),
        "camera_height_loss": _lookup("pointwise.camera_height_loss"),
        "depth_interpolation_normal_consistency": _lookup("pointwise.depth_interpolation_normal_consistency"),
    }


# Ops each term needs (besides the always-present photometric / depth_to_normals / poses).
TERM_OPS = {
    "smooth": ("edge_aware_smoothness",),
    "sdc": ("depth_consistency",),
    "nc": ("pseudo_depth_from_prior", "target_normal_consistency"),
    "dsc": ("disparity_smoothness_consistency",),
    "snc": ("normal_consistency",),
    "pnc_t": ("pseudo_depth_from_prior", "normal_consistency"),
    "pnc_s": ("pseudo_depth_from_prior", "normal_consistency"),
    "pnc_st": ("pseudo_depth_from_prior", "normal_consistency"),
    "pnc_mvrc": ("pseudo_depth_from_prior", "normal_consistency"),
    "ch": ("pseudo_depth_from_prior", "ground_mask", "camera_height_loss"),
}


@dataclasses.dataclass
class RowSet:
    """A subset of the context rows, renumbered for one fused call."""
    contexts: Tensor       # (C, 3) (target, source, group)
    src_T_tgt: Tensor
    K_src: Tensor
    K_tgt_inv: Tensor
    mvrc: Tensor           # (R, 3) (context_a, context_b, group)
    group_kind: Tensor     # (G,)
    group_target: Tensor   # (G,)

    @property
    def n_groups(self) -> int:
        return self.group_kind.shape[0]


def select_rows(rows: ContextRows, kinds: Sequence[int], with_mvrc: bool, source_to_target: int = 0) -> RowSet:
    """Rows of the given kinds (+ the MVRC rows if asked, whose rows are then included).

    ``source_to_target``: n_slots * n_cams per rig > 0 remaps pool indices to the target
    index of the same camera at t (SDC / SNC read the depths or normals at t)."""
    dev = rows.target.device
    kinds_t = torch.tensor([int(k) for k in kinds if k != MVRC_KIND], dtype=torch.int64, device=dev)
    keep = torch.isin(rows.kind, kinds_t)
    use_mvrc = with_mvrc and rows.mvrc_a.numel() > 0
    if use_mvrc:
        keep[rows.mvrc_a] = True
        keep[rows.mvrc_b] = True
    idx = keep.nonzero().flatten()
    new_index = torch.cumsum(keep.long(), 0) - 1
    # Context groups in order; only groups of the wanted kinds are reported (others are still
    # reduced by the op but carry no term: MVRC needs their rows).
    groups, ginv = torch.unique(rows.group[idx], return_inverse=True)
    group_kind = rows.group_kind[groups]
    group_target = rows.group_target[groups]
    source = rows.source[idx]
    if source_to_target:
        n_cams = rows.n_targets // (rows.n_sources // source_to_target)
        source = (source // source_to_target) * n_cams + source % n_cams
    contexts = torch.stack([rows.target[idx], source, ginv], 1)
    mvrc = torch.zeros(0, 3, dtype=torch.int64, device=dev)
    if use_mvrc:
        mgroups, minv = torch.unique(rows.mvrc_group, return_inverse=True)
        mvrc = torch.stack([new_index[rows.mvrc_a], new_index[rows.mvrc_b], minv + groups.numel()], 1)
        group_kind = torch.cat([group_kind, torch.full((mgroups.numel(),), MVRC_KIND, dtype=torch.int64, device=dev)])
        mtarget = torch.zeros(mgroups.numel(), dtype=torch.int64, device=dev).scatter_(0, minv, rows.target[rows.mvrc_a])
        group_target = torch.cat([group_target, mtarget])
    return RowSet(contexts, rows.src_T_tgt[idx], rows.K_src[idx], rows.K_tgt_inv[idx], mvrc, group_kind, group_target)


def _groups(rs: RowSet, reduce_min: bool = True, automask: bool = False, temporal_border: bool = False) -> Tensor:
    g = torch.zeros(rs.n_groups, 3, dtype=torch.int64, device=rs.contexts.device)
    g[:, 0] = 0 if reduce_min else 1
    temporal = rs.group_kind == int(Kind.TEMPORAL)
    if automask:
        g[temporal, 1] = 1
    if temporal_border:
        g[temporal, 2] = 1
    return g


def _term_means(loss: Tensor, valid: Tensor, rs: RowSet, kinds_of: Dict[str, Sequence[int]], n_cams: int,
                wanted: Sequence[str]) -> Dict[str, Tensor]:
    out = {}
    for name in wanted:
        sel = torch.isin(rs.group_kind, torch.tensor([int(k) for k in kinds_of[name]], device=loss.device))
        if bool(sel.any()):
            out[name] = articu_ops.masked_mean(loss[sel], valid[sel], rs.group_target[sel], n_cams)
        else:
            out[name] = loss.new_zeros(())
    return out


class Objective:
    """``objective(batch, disp, depth, body_motion) -> (total, terms, aux)``.

    ``batch``: a collated SAMPLE_SPEC dict; ``disp`` / ``depth``: {scale: (B*n_cams, 1, ., .)}
    from :class:`train.nets.SurroundModel` (depth at full resolution); ``body_motion``
    ``(B, n_taus, n_bodies, 4, 4)``. ``terms`` holds every enabled term unweighted,
    ``total = sum(w * term)``.
    """

    def __init__(self, rig: Rig, cfg: ObjectiveConfig, ops: Optional[Dict[str, Optional[Callable]]] = None):
        self.rig, self.cfg = rig, cfg
        self.context_config = ContextConfig(
            temporal=cfg.temporal, wv_spatial=cfg.wv_spatial, cv_spatial=tuple(cfg.cv_spatial),
            wv_spatial_temporal=cfg.wv_spatial_temporal, cv_spatial_temporal=tuple(cfg.cv_spatial_temporal),
            mvrc=cfg.mvrc, taus=tuple(cfg.taus))
        self.graph = build_context_graph(rig, self.context_config)
        self.slots = self.graph.slots
        self.slot_t = self.graph.slot(0)
        self.ops = resolve_ops() if ops is None else ops
        if cfg.snc_mode not in ("direct", "depth"):
            raise ValueError(f"objective.snc_mode must be 'direct' or 'depth', got {cfg.snc_mode!r}")
        if cfg.ch_mask not in ("prior", "estimated"):
            raise ValueError(f"objective.ch_mask must be 'prior' or 'estimated', got {cfg.ch_mask!r}")
        if cfg.prior_affine not in ("fit", "zero_shift"):
            raise ValueError(f"objective.prior_affine must be 'fit' or 'zero_shift', got {cfg.prior_affine!r}")
        if cfg.ch_normals not in ("prior", "estimated"):
            raise ValueError(f"objective.ch_normals must be 'prior' or 'estimated', got {cfg.ch_normals!r}")
        self.weights = {k: float(v) for k, v in cfg.term_weights().items() if v != 0}
        self.dropped: Dict[str, str] = {}
        for name in list(self.weights):
            need = TERM_OPS.get(name, ())
            if name == "snc" and cfg.snc_mode == "depth":
                need = ("pseudo_depth_from_prior", "depth_interpolation_normal_consistency")
            missing = [op for op in need if self.ops.get(op) is None]
            if name == "vpc" and not rig.joints:
                missing = ["a joint (one-body rig)"]
            if missing:
                msg = f"objective term '{name}' needs {', '.join(missing)}, which is not available"
                if not cfg.allow_missing:
                    raise RuntimeError(msg + " (set objective.allow_missing=true to drop it, or its weight to 0)")
                warnings.warn(msg + ": term dropped")
                self.dropped[name] = msg
                del self.weights[name]

    def enabled(self, name: str) -> bool:
        return name in self.weights

    # ------------------------------------------------------------------ main entry
    def __call__(self, batch: Dict[str, Tensor], disp: Dict[int, Tensor], depth: Dict[int, Tensor],
                 body_motion: Optional[Tensor]) -> Tuple[Tensor, Dict[str, Tensor], Dict[str, Tensor]]:
        images = batch["images"].float()
        B, S, n, _, H, W = images.shape
        if S != len(self.slots):
            raise ValueError(f"batch['images'] has {S} time slots, the objective's taus {self.cfg.taus} need {len(self.slots)}")
        nT = B * n
        K = batch["K"].float()
        K_inv = torch.linalg.inv(K).flatten(0, 1)                                     # (B*n, 3, 3)
        pool = images.flatten(0, 2)
        targets = images[:, self.slot_t].flatten(0, 1)
        tmask = smask = None
        if self.cfg.use_masks and "mask" in batch:
            m = batch["mask"].float()
            tmask, smask = m[:, self.slot_t].flatten(0, 1), m.flatten(0, 2)
        ref_t = batch["ref_T_body"][:, self.slot_t].float()
        rows = self.graph.compose(body_motion=body_motion.float() if body_motion is not None and self._has_motion() else None,
                                  ref_T_body=ref_t if self._has_cv() else None, K=K)
        terms: Dict[str, Tensor] = {}
        aux: Dict[str, Tensor] = {}
        D0 = depth[0]
        w = self.weights
        scales = sorted(depth)

        # --- photometric: one fused call per scale with every enabled photometric term's rows
        photo = [t for t in PHOTO_KINDS if t in w]
        if photo:
            kinds = sorted({k for t in photo for k in PHOTO_KINDS[t]})
            rs = select_rows(rows, kinds, "photo_mvrc" in w)
            groups = _groups(rs, True, self.cfg.automask, self.cfg.temporal_border)
            acc = {t: 0.0 for t in photo}
            for s in scales:
                loss, valid, _ = articu_ops.photometric_loss(
                    targets, depth[s], pool, rs.contexts, rs.src_T_tgt, rs.K_src, rs.K_tgt_inv, rs.mvrc, groups, tmask, smask)
                for t, v in _term_means(loss, valid, rs, PHOTO_KINDS, nT, photo).items():
                    acc[t] = acc[t] + v / len(scales)
                if s == 0:
                    aux["photo_loss"], aux["photo_valid"], aux["photo_group_kind"] = loss.detach(), valid, rs.group_kind
            terms.update(acc)

        # --- smoothness (per scale, image at that scale), DSC
        prior_t = batch["prior"][:, self.slot_t].flatten(0, 1).float() if "prior" in batch else None

        def prior_at(d):
            return prior_t if d.shape[-2:] == (H, W) else F.interpolate(prior_t, size=d.shape[-2:], mode="area")

        # Both terms of the scale-0 disparity in one call of the fused op (one read of it).
        fused_dsc = "smooth" in w and "dsc" in w and 0 in scales and \
            self.ops["edge_aware_smoothness"] is pointwise.edge_aware_smoothness and \
            self.ops["disparity_smoothness_consistency"] is pointwise.disparity_smoothness_consistency
        if "smooth" in w:
            acc = 0.0
            for s in scales:
                d = disp[s].float()
                img = targets if d.shape[-2:] == (H, W) else F.interpolate(targets, size=d.shape[-2:], mode="area")
                if s == 0 and fused_dsc:
                    smooth, dsc = articu_ops.smoothness(d, img, prior_at(d))
                else:
                    smooth = self.ops["edge_aware_smoothness"](d, img)
                acc = acc + smooth.mean() / (2 ** s) / len(scales)
            terms["smooth"] = acc
        if "dsc" in w:   # after "smooth" on both paths: the total sums in one order
            if not fused_dsc:
                d0 = disp[0].float()
                dsc = self.ops["disparity_smoothness_consistency"](d0, prior_at(d0))
            terms["dsc"] = dsc.mean()

        # --- normals
        normals = articu_ops.depth_to_normals(D0, K_inv)
        aux["normals"] = normals.detach()
        prior_needed = any(t in w for t in ("nc", "pnc_t", "pnc_s", "pnc_st", "pnc_mvrc", "ch")) or \
            ("snc" in w and self.cfg.snc_mode == "depth") or \
            ("sdc" in w and self.cfg.sdc_prior_far and self.cfg.prior_affine == "fit" and "prior" in batch)
        prior_far_t = None
        if prior_needed:
            with torch.no_grad():
                K_pool_inv = torch.linalg.inv(K)[:, None].expand(B, S, n, 3, 3).flatten(0, 2)
                prior_pool = batch["prior"].flatten(0, 2).float()
                if self.cfg.prior_affine == "fit":   # the prior's shift tilts its normals: fit it per image
                    rs_p = select_rows(rows, (Kind.TEMPORAL, Kind.WV_SPATIAL_TEMPORAL, Kind.CV_SPATIAL_TEMPORAL), False)
                    pool_t = (torch.arange(B, device=D0.device)[:, None] * S + self.slot_t) * n + \
                        torch.arange(n, device=D0.device)
                    p_scale, shift = pointwise.pool_prior_affine(prior_pool, D0.detach(), pool_t.flatten(),
                                                                 rs_p.contexts, rs_p.src_T_tgt, rs_p.K_src,
                                                                 rs_p.K_tgt_inv)
                    pseudo = self.ops["pseudo_depth_from_prior"](prior_pool, shift=shift)
                    prior_far_t = pointwise.prior_far_mask(prior_pool, p_scale, shift, self.cfg.sdc_prior_far) \
                        .view(B, S, n, 1, H, W)[:, self.slot_t].flatten(0, 1) if self.cfg.sdc_prior_far else None
                else:
                    pseudo = self.ops["pseudo_depth_from_prior"](prior_pool)
                prior_normals = articu_ops.depth_to_normals(pseudo, K_pool_inv)
                pseudo_t = pseudo.view(B, S, n, 1, H, W)[:, self.slot_t].flatten(0, 1)
                prior_normals_t = prior_normals.view(B, S, n, 3, H, W)[:, self.slot_t].flatten(0, 1)
            aux["prior_normals"] = prior_normals_t

        per_camera = torch.arange(nT, device=D0.device)
        if "ch" in w:
            if self.cfg.ch_mask == "prior":
                ground = self._ground(prior_normals_t, pseudo_t, K_inv)
            else:
                ground = self._ground(normals.detach(), D0.detach(), K_inv)
            if tmask is not None:
                ground = ground & (tmask != 0)
            h = batch["camera_height"].float().flatten(0, 1)
        # NC and the paper-form CH both read the estimated normals: one call of the fused op
        # (the terms keep their places in `terms`, so the total sums in the same order).
        fused_nc_ch = "nc" in w and "ch" in w and self.cfg.ch_normals == "estimated" and \
            self.ops["target_normal_consistency"] is pointwise.target_normal_consistency and \
            self.ops["camera_height_loss"] is pointwise.camera_height_loss
        if fused_nc_ch:
            nc, nc_valid, ch, ch_valid = articu_ops.normal_terms(normals, prior_normals_t, tmask, D0, K_inv, ground, h)
        elif "nc" in w:
            nc, nc_valid = self.ops["target_normal_consistency"](normals, prior_normals_t, tmask)
        if "nc" in w:
            terms["nc"] = articu_ops.masked_mean(nc, nc_valid, per_camera, nT)

        spatial_map = S * n   # pool -> targets at t
        if "sdc" in w:
            rs = select_rows(rows, SPATIAL, False, spatial_map)
            loss, valid, _ = self.ops["depth_consistency"](
                D0, D0, rs.contexts, rs.src_T_tgt, rs.K_src, rs.K_tgt_inv, _groups(rs), tmask, tmask)
            if self.cfg.sdc_occlusion is not None:   # occluded in the source: the error says nothing (one row a group)
                occ = pointwise.source_occlusion(D0.detach(), D0.detach(), rs.contexts, rs.src_T_tgt, rs.K_src,
                                                 rs.K_tgt_inv, self.cfg.sdc_occlusion)
                valid = valid & ~occ[torch.argsort(rs.contexts[:, 2])]
            if prior_far_t is not None:   # sky / far background by the fitted prior: no metric information
                valid = valid & ~prior_far_t[rs.contexts[torch.argsort(rs.contexts[:, 2]), 0]]
            valid = articu_ops.losses.trimmed_valid(loss, valid, self.cfg.sdc_keep)   # edge blends: robust mean
            terms["sdc"] = articu_ops.masked_mean(loss, valid, rs.group_target, nT,
                                                  min_count=self.cfg.sdc_min_support * H * W)

        if "snc" in w:
            rs = select_rows(rows, SPATIAL, False, spatial_map)
            if self.cfg.snc_mode == "direct":
                loss, valid, _ = self.ops["normal_consistency"](
                    normals, D0, normals, rs.contexts, rs.src_T_tgt, rs.K_src, rs.K_tgt_inv, rs.mvrc, _groups(rs),
                    tmask, tmask)
                terms["snc"] = articu_ops.masked_mean(loss, valid, rs.group_target, nT)
            else:   # GeoSurDepth's ~L_NC: one row per spatial group, reduced per target camera
                loss, valid = self.ops["depth_interpolation_normal_consistency"](
                    D0, D0, pseudo_t, pseudo_t, rs.contexts, rs.src_T_tgt, rs.K_src, rs.K_tgt_inv)
                if tmask is not None:
                    valid = valid & (tmask[rs.contexts[:, 0]] != 0)
                terms["snc"] = articu_ops.masked_mean(loss, valid, rs.contexts[:, 0], nT)

        pnc = [t for t in PNC_KINDS if t in w]
        if pnc:
            kinds = sorted({k for t in pnc for k in PNC_KINDS[t]})
            rs = select_rows(rows, kinds, "pnc_mvrc" in w)
            loss, valid, _ = self.ops["normal_consistency"](
                prior_normals_t, D0, prior_normals, rs.contexts, rs.src_T_tgt, rs.K_src, rs.K_tgt_inv, rs.mvrc,
                _groups(rs), tmask, smask)
            terms.update(_term_means(loss, valid, rs, PNC_KINDS, nT, pnc))

        if "ch" in w:
            if not fused_nc_ch:
                n_h = normals if self.cfg.ch_normals == "estimated" else prior_normals_t
                ch, ch_valid = self.ops["camera_height_loss"](D0, K_inv, n_h, ground, h)
            # A camera's weight grows with its ground support up to ch_min_support of the image.
            terms["ch"] = articu_ops.masked_mean(ch, ch_valid, per_camera, nT, min_count=self.cfg.ch_min_support * H * W)
            aux["ground"] = ground

        if "vpc" in w:
            ref = batch["ref_T_body"].float()
            tau_slots = [self.slots.index(t) for t in self.cfg.taus]
            terms["vpc"] = rig_vpc_loss(self.rig, body_motion.float(), ref[:, self.slot_t], ref[:, tau_slots],
                                        self.cfg.vpc_lambda_r, self.cfg.vpc_lambda_t)

        total = sum(w[k] * v for k, v in terms.items())
        if not torch.is_tensor(total):
            total = D0.sum() * 0
        return total, terms, aux

    # ------------------------------------------------------------------ helpers
    def _has_motion(self) -> bool:
        return any(e.kind not in SPATIAL for e in self.graph.edges)

    def _has_cv(self) -> bool:
        return any(e.kind in (Kind.CV_SPATIAL, Kind.CV_SPATIAL_TEMPORAL) for e in self.graph.edges)

    def _ground(self, normals: Tensor, depth: Tensor, K_inv: Tensor) -> Tensor:
        if self.cfg.ground_thr_deg is None:
            return self.ops["ground_mask"](normals, depth, K_inv)
        return self.ops["ground_mask"](normals, depth, K_inv, self.cfg.ground_thr_deg)

