"""The full ArticuSurDepth objective as a table of terms, each one call of an articu_ops API.

:data:`TERMS` declares every term once: its name (``w_<name>`` in
:class:`train.config.ObjectiveConfig` is its weight), the fused call that computes it, the
context kinds it reduces and its reduction. :class:`Objective` runs the calls in
:data:`CALLS` order, each for the enabled terms it owns, and sums ``w * term`` in table order.
The context rows of every call come from :meth:`articu_ops.contexts.ContextGraph.plan`: built
once per batch size, reused every step.

Pixel masks: the self-occlusion masks of the sample on targets and sources, the ops'
reprojection validity, and each op's own invalid pixels. Reductions: per (rig, camera)
masked mean, then the mean over cameras (:func:`articu_ops.masked_mean`): normalising per
rig keeps a data-parallel run equal to one process on the same global batch. Photometric
terms and smoothness are averaged over ``model.scales`` (depth upsampled to full resolution,
monodepth2); the geometric terms use scale 0.

A term that the rig cannot have (VPC on a one-body rig) is left out and listed in
``Objective.dropped``; every op is part of articu_ops, so there is nothing else to drop.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Dict, List, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

import articu_ops
from articu_ops import pointwise, reference
from articu_ops._constants import constant
from articu_ops.contexts import MVRC_KIND, ContextConfig, ContextPlan, Kind, build_context_graph
from articu_ops.poses import rig_vpc_loss
from articu_ops.rig import Rig

from train.config import ObjectiveConfig

SPATIAL = (Kind.WV_SPATIAL, Kind.CV_SPATIAL)
SPATIAL_TEMPORAL = (Kind.WV_SPATIAL_TEMPORAL, Kind.CV_SPATIAL_TEMPORAL)


@dataclasses.dataclass(frozen=True)
class Term:
    name: str                  # weight key: ObjectiveConfig.w_<name>
    call: str                  # the fused call that computes it (CALLS)
    kinds: Tuple[int, ...]     # context group kinds it reduces (empty: not a context term)
    reduction: str
    prior: bool = False        # reads the prior's pseudo depth / normals


_CAM = "masked mean per camera, then over cameras"
TERMS: Tuple[Term, ...] = (
    Term("photo_t", "photometric", (Kind.TEMPORAL,), f"min over tau with auto-mask; {_CAM}; mean over scales"),
    Term("photo_wv_s", "photometric", (Kind.WV_SPATIAL,), f"{_CAM}; mean over scales"),
    Term("photo_cv_s", "photometric", (Kind.CV_SPATIAL,), f"{_CAM}; mean over scales"),
    Term("photo_wv_st", "photometric", (Kind.WV_SPATIAL_TEMPORAL,), f"min over tau; {_CAM}; mean over scales"),
    Term("photo_cv_st", "photometric", (Kind.CV_SPATIAL_TEMPORAL,), f"min over tau; {_CAM}; mean over scales"),
    Term("photo_mvrc", "photometric", (MVRC_KIND,), f"spatial vs spatial-temporal warp, min over tau; {_CAM}"),
    Term("smooth", "smoothness", (), "edge-aware, mean-normalised disparity; mean over images, / 2^s over scales"),
    Term("dsc", "smoothness", (), "disparity smoothness consistency with the prior; mean over images", prior=True),
    Term("prior_disp", "prior_disparity", (), "disparity vs prior, scale and shift removed; mean over images and scales",
         prior=True),
    Term("nc", "normal_terms", (), f"1 - |N . N_prior| at the target; {_CAM}", prior=True),
    Term("sdc", "spatial_consistency", SPATIAL, f"|z moved - z sampled| in metres, WV + CV spatial; {_CAM}"),
    Term("snc", "spatial_consistency", SPATIAL, f"estimated normals across spatial contexts; {_CAM}"),
    Term("pnc_t", "prior_normal_consistency", (Kind.TEMPORAL,), f"prior normals, min over tau; {_CAM}", prior=True),
    Term("pnc_s", "prior_normal_consistency", SPATIAL, f"prior normals; {_CAM}", prior=True),
    Term("pnc_st", "prior_normal_consistency", SPATIAL_TEMPORAL, f"prior normals, min over tau; {_CAM}", prior=True),
    Term("pnc_mvrc", "prior_normal_consistency", (MVRC_KIND,), f"prior normals; {_CAM}", prior=True),
    Term("ch", "camera_height", (), f"|h - h_GT| on the ground mask, metres; {_CAM}", prior=True),
    Term("vpc", "vpc", (), "cross-vehicle pose consistency of the body motions"),
)
TERM = {t.name: t for t in TERMS}


@dataclasses.dataclass(frozen=True)
class Backend:
    """The functions the objective calls: the fused articu ops, or their eager references
    (whole-image warps and per-group Python loops, the way the peers' loss code is written),
    so that the same objective can be timed both ways (:mod:`train.experiments.benchmark`)."""
    name: str
    photometric_loss: Callable
    depth_consistency: Callable
    normal_consistency: Callable
    spatial_consistency: Callable   # depth_consistency and normal_consistency of one rows -> SpatialConsistency
    depth_to_normals: Callable
    smoothness: Callable            # (disp, image, prior) -> (smoothness (N,), dsc (N,)); (0,) for a None input
    normal_terms: Callable          # (n_est, n_prior, mask, depth, K_inv, ground, h) -> nc, nc_valid, ch, ch_valid
    target_normal_consistency: Callable
    camera_height_loss: Callable


def _eager_smoothness(disp, image=None, prior_disp=None, edge_scale=1.0):
    empty = disp.new_zeros(0)
    smooth = reference.edge_aware_smoothness(disp, image) if image is not None else empty
    dsc = reference.disparity_smoothness_consistency(disp, prior_disp, edge_scale) if prior_disp is not None else empty
    return smooth, dsc


def _eager_normal_terms(n_est, n_prior=None, nc_mask=None, depth=None, K_inv=None, ground=None, h_gt=None):
    nc, nc_valid = reference.target_normal_consistency(n_est, n_prior, nc_mask)
    ch, ch_valid = reference.camera_height_loss(depth, K_inv, n_est, ground, h_gt)
    return nc, nc_valid, ch, ch_valid


def _eager_spatial_consistency(*args, **kw):
    return articu_ops.SpatialConsistency(*reference.spatial_consistency(*args, **kw))


def _without_plan(fn: Callable) -> Callable:
    def call(*args, plan=None, **kw):
        return fn(*args, **kw)
    return call


BACKENDS = {
    "articu": Backend("articu", articu_ops.photometric_loss, articu_ops.depth_consistency, articu_ops.normal_consistency,
                      articu_ops.spatial_consistency,
                      articu_ops.depth_to_normals, articu_ops.smoothness, articu_ops.normal_terms,
                      pointwise.target_normal_consistency, pointwise.camera_height_loss),
    "eager": Backend("eager", _without_plan(reference.photometric_loss), _without_plan(reference.depth_consistency),
                     _without_plan(reference.normal_consistency), _without_plan(_eager_spatial_consistency),
                     reference.depth_to_normals, _eager_smoothness,
                     _eager_normal_terms, reference.target_normal_consistency, reference.camera_height_loss),
}


@dataclasses.dataclass
class Step:
    """What the calls of one objective evaluation share."""
    batch: Dict[str, Tensor]
    disp: Dict[int, Tensor]
    depth: Dict[int, Tensor]
    body_motion: Optional[Tensor]
    targets: Tensor            # (B*n, C, H, W) images at t
    pool: Tensor               # (B*S*n, C, H, W) every image of the sample
    K: Tensor                  # (B, n, 3, 3)
    K_inv: Tensor              # (B*n, 3, 3)
    tmask: Optional[Tensor]
    smask: Optional[Tensor]
    rows: object               # articu_ops.contexts.ContextRows of this step
    B: int
    S: int
    n: int
    H: int
    W: int
    normals: Optional[Tensor] = None
    prior_t: Optional[Tensor] = None           # prior disparity at t (B*n, 1, H, W)
    pseudo: Optional[Tensor] = None            # pseudo depth of every prior in the pool
    prior_normals: Optional[Tensor] = None     # their normals (B*S*n, 3, H, W)
    pseudo_t: Optional[Tensor] = None
    prior_normals_t: Optional[Tensor] = None
    ground: Optional[Tensor] = None
    prior_far_t: Optional[Tensor] = None       # target pixels the fitted prior puts beyond sdc_prior_far

    @property
    def n_targets(self) -> int:
        return self.B * self.n


class Objective:
    """``objective(batch, disp, depth, body_motion) -> (total, terms, aux)``.

    ``batch``: a collated SAMPLE_SPEC dict; ``disp`` / ``depth``: {scale: (B*n_cams, 1, ., .)}
    from :class:`train.nets.SurroundModel` (depth at full resolution); ``body_motion``
    ``(B, n_taus, n_bodies, 4, 4)``. ``terms`` holds every enabled term unweighted, in
    :data:`TERMS` order; ``total = sum(w * term)``. ``backend``: ``"articu"`` (the fused ops) or
    ``"eager"`` (their references, for timing the peers' way of writing the same objective).
    """

    def __init__(self, rig: Rig, cfg: ObjectiveConfig, backend: str = "articu"):
        self.rig, self.cfg = rig, cfg
        if backend not in BACKENDS:
            raise ValueError(f"Objective: backend must be one of {sorted(BACKENDS)}, got {backend!r}")
        self.ops = BACKENDS[backend]
        self.context_config = ContextConfig(
            temporal=cfg.temporal, wv_spatial=cfg.wv_spatial, cv_spatial=tuple(cfg.cv_spatial),
            wv_spatial_temporal=cfg.wv_spatial_temporal, cv_spatial_temporal=tuple(cfg.cv_spatial_temporal),
            mvrc=cfg.mvrc, taus=tuple(cfg.taus))
        self.graph = build_context_graph(rig, self.context_config)
        self.slots = self.graph.slots
        self.slot_t = self.graph.slot(0)
        for key, allowed in (("snc_mode", ("direct", "depth")), ("ch_mask", ("prior", "estimated")),
                             ("ch_normals", ("prior", "estimated")), ("prior_affine", ("fit", "zero_shift"))):
            if getattr(cfg, key) not in allowed:
                raise ValueError(f"objective.{key} must be one of {allowed}, got {getattr(cfg, key)!r}")
        weights = cfg.term_weights()
        unknown = set(weights) - set(TERM)
        if unknown:
            raise ValueError(f"ObjectiveConfig has weights of unknown terms {sorted(unknown)}")
        self.dropped: Dict[str, str] = {}
        if not rig.joints and weights.get("vpc", 0) != 0:
            self.dropped["vpc"] = "objective term 'vpc' needs a joint; the rig has one body"
        self.weights = {t.name: float(weights[t.name]) for t in TERMS
                        if weights[t.name] != 0 and t.name not in self.dropped}
        self._has_motion = any(e.kind not in SPATIAL for e in self.graph.edges)
        self._has_cv = any(e.kind in (Kind.CV_SPATIAL, Kind.CV_SPATIAL_TEMPORAL) for e in self.graph.edges)
        # NC and the paper-form CH both read the estimated normals: one call of normal_terms.
        self._nc_ch_fused = self.enabled("nc") and self.enabled("ch") and cfg.ch_normals == "estimated"
        self._fit_rows: Dict[tuple, Tensor] = {}

    def enabled(self, name: str) -> bool:
        return name in self.weights

    def _enabled(self, call: str) -> List[str]:
        return [t.name for t in TERMS if t.call == call and t.name in self.weights]

    # ------------------------------------------------------------------ plans (built once per batch size)
    def _plan(self, call: str, B: int, device) -> ContextPlan:
        names = self._enabled(call)
        if call == "photometric":
            return self.graph.plan({t: TERM[t].kinds for t in names}, B, device, with_mvrc="photo_mvrc" in names,
                                   automask=self.cfg.automask, temporal_border=self.cfg.temporal_border)
        if call == "prior_normal_consistency":
            return self.graph.plan({t: TERM[t].kinds for t in names}, B, device, with_mvrc="pnc_mvrc" in names)
        if call == "prior_fit":   # the rows that carry target depth into every other frame's prior
            return self.graph.plan({"fit": (Kind.TEMPORAL,) + SPATIAL_TEMPORAL}, B, device)
        # SDC and SNC share one plan: the spatial rows, sources read at t.
        return self.graph.plan({"spatial": SPATIAL}, B, device, source_at_t=True)

    # ------------------------------------------------------------------ main entry
    def __call__(self, batch: Dict[str, Tensor], disp: Dict[int, Tensor], depth: Dict[int, Tensor],
                 body_motion: Optional[Tensor]) -> Tuple[Tensor, Dict[str, Tensor], Dict[str, Tensor]]:
        images = batch["images"].float()
        B, S, n, _, H, W = images.shape
        if S != len(self.slots):
            raise ValueError(f"batch['images'] has {S} time slots, the objective's taus {self.cfg.taus} need {len(self.slots)}")
        K = batch["K"].float()
        tmask = smask = None
        if self.cfg.use_masks and "mask" in batch:
            m = batch["mask"].float()
            tmask, smask = m[:, self.slot_t].flatten(0, 1), m.flatten(0, 2)
        motion = body_motion.float() if body_motion is not None and self._has_motion else None
        ref_t = batch["ref_T_body"][:, self.slot_t].float() if self._has_cv else None
        rows = self.graph.compose(body_motion=motion, ref_T_body=ref_t, K=K)
        st = Step(batch, disp, depth, body_motion, images[:, self.slot_t].flatten(0, 1), images.flatten(0, 2), K,
                  torch.linalg.inv_ex(K).inverse.flatten(0, 1), tmask, smask, rows, B, S, n, H, W)
        values: Dict[str, Tensor] = {}
        aux: Dict[str, Tensor] = {}
        for call in CALLS:
            with torch.profiler.record_function(CALL_RANGE + call):   # lets a profile attribute time to each call
                CALLS[call](self, st, values, aux)
        terms = {t.name: values[t.name] for t in TERMS if t.name in self.weights}
        total = sum(self.weights[k] * v for k, v in terms.items())
        if not torch.is_tensor(total):
            total = depth[0].sum() * 0
        return total, terms, aux

    # ------------------------------------------------------------------ the calls, in CALLS order
    def _photometric(self, st: Step, values, aux) -> None:
        names = self._enabled("photometric")
        if not names:
            return
        plan = self._plan("photometric", st.B, st.targets.device)
        src_T_tgt, K_src, K_tgt_inv = plan.select(st.rows)
        scales = sorted(st.depth)
        acc = {t: 0.0 for t in names}
        for s in scales:
            loss, valid, _ = self.ops.photometric_loss(
                st.targets, st.depth[s], st.pool, plan.contexts, src_T_tgt, K_src, K_tgt_inv, plan.mvrc, plan.groups,
                st.tmask, st.smask, plan=plan.op_plan)
            for t, v in plan.reduce(loss, valid).items():
                acc[t] = acc[t] + v / len(scales)
            if s == 0:
                aux["photo_loss"], aux["photo_valid"], aux["photo_group_kind"] = loss.detach(), valid, plan.group_kind
        values.update(acc)

    def _smoothness(self, st: Step, values, aux) -> None:
        names = self._enabled("smoothness")
        if "prior" in st.batch:
            st.prior_t = st.batch["prior"][:, self.slot_t].flatten(0, 1).float()
        if not names:
            return

        def at(x: Tensor, like: Tensor) -> Tensor:
            return x if like.shape[-2:] == (st.H, st.W) else F.interpolate(x, size=like.shape[-2:], mode="area")

        scales = sorted(st.depth)
        dsc = None
        if "smooth" in names:
            acc = 0.0
            for s in scales:
                d = st.disp[s].float()
                # The scale-0 call also gives DSC (one read of the disparity).
                prior = at(st.prior_t, d) if s == 0 and "dsc" in names else None
                smooth, dsc_s = self.ops.smoothness(d, at(st.targets, d), prior)
                if prior is not None:
                    dsc = dsc_s
                acc = acc + smooth.mean() / (2 ** s) / len(scales)
            values["smooth"] = acc
        if "dsc" in names:
            if dsc is None:
                d0 = st.disp[0].float()
                dsc = self.ops.smoothness(d0, None, at(st.prior_t, d0))[1]
            values["dsc"] = dsc.mean()

    def _prior_disparity(self, st: Step, values, aux) -> None:
        if not self.enabled("prior_disp"):
            return
        acc = 0.0
        for s in sorted(st.depth):
            loss, valid = pointwise.affine_invariant_disparity_loss(1.0 / st.depth[s].float(), st.prior_t, st.tmask)
            loss, valid = loss.view(st.B, st.n), valid.view(st.B, st.n)   # per rig, then over rigs
            acc = acc + (loss.sum(1) / valid.sum(1).clamp_min(1)).mean() / len(st.depth)
        values["prior_disp"] = acc

    def _normal_terms(self, st: Step, values, aux) -> None:
        D0 = st.depth[0]
        st.normals = self.ops.depth_to_normals(D0, st.K_inv)
        aux["normals"] = st.normals.detach()
        fit = self.cfg.prior_affine == "fit"
        if any(TERM[t].prior for t in self.weights if t not in ("dsc", "prior_disp")) or (self.enabled("snc") and self.cfg.snc_mode == "depth") \
                or (self.enabled("sdc") and self.cfg.sdc_prior_far and fit and "prior" in st.batch):
            B, S, n, H, W = st.B, st.S, st.n, st.H, st.W
            with torch.no_grad():
                K_pool_inv = torch.linalg.inv_ex(st.K).inverse[:, None].expand(B, S, n, 3, 3).flatten(0, 2)
                prior_pool = st.batch["prior"].flatten(0, 2).float()
                if fit:   # the prior's disparity shift tilts its normals: fit the affine map per image
                    plan = self._plan("prior_fit", B, D0.device)
                    src_T_tgt, K_src, K_tgt_inv = plan.select(st.rows)
                    targets = self._pool_targets(st)
                    key = (B, D0.device)
                    if key not in self._fit_rows:   # fixed by the plan: the step's only host sync, once
                        self._fit_rows[key] = pointwise.prior_source_rows(plan.contexts, targets, prior_pool.shape[0])
                    p_scale, shift = pointwise.pool_prior_affine(prior_pool, D0.detach(), targets, plan.contexts,
                                                                 src_T_tgt, K_src, K_tgt_inv, self._fit_rows[key],
                                                                 self.cfg.prior_fit_stride)
                    st.pseudo = pointwise.pseudo_depth_from_prior(prior_pool, shift=shift)
                    if self.cfg.sdc_prior_far:
                        st.prior_far_t = pointwise.prior_far_mask(prior_pool, p_scale, shift, self.cfg.sdc_prior_far) \
                            .view(B, S, n, 1, H, W)[:, self.slot_t].flatten(0, 1)
                else:
                    st.pseudo = pointwise.pseudo_depth_from_prior(prior_pool)
                st.prior_normals = self.ops.depth_to_normals(st.pseudo, K_pool_inv)
                st.pseudo_t = st.pseudo.view(B, S, n, 1, H, W)[:, self.slot_t].flatten(0, 1)
                st.prior_normals_t = st.prior_normals.view(B, S, n, 3, H, W)[:, self.slot_t].flatten(0, 1)
            aux["prior_normals"] = st.prior_normals_t
        if self.enabled("ch"):
            if self.cfg.ch_mask == "prior" and fit and self.cfg.ch_normals == "estimated":
                # The paper's M_g^DA from the prior's own (zero-shift) normals: the fitted shift follows the
                # predicted depth, which early in training is nearly flat, and then tilts the ground out of it
                # (an untrained network left 6 of 10 cameras without ground). With h from the prior's fitted
                # normals (ch_normals=prior) the mask comes from those same normals, which keeps that form unbiased.
                with torch.no_grad():
                    pseudo0 = pointwise.pseudo_depth_from_prior(st.prior_t)
                    st.ground = self._ground(self.ops.depth_to_normals(pseudo0, st.K_inv), pseudo0, st.K_inv)
            elif self.cfg.ch_mask == "prior":
                st.ground = self._ground(st.prior_normals_t, st.pseudo_t, st.K_inv)
            else:
                st.ground = self._ground(st.normals.detach(), D0.detach(), st.K_inv)
            if st.tmask is not None:
                st.ground = st.ground & (st.tmask != 0)
        if not self.enabled("nc"):
            return
        cams = torch.arange(st.n_targets, device=D0.device)
        if self._nc_ch_fused:
            nc, nc_valid, ch, ch_valid = self.ops.normal_terms(st.normals, st.prior_normals_t, st.tmask, D0,
                                                                 st.K_inv, st.ground, self._heights(st))
            values["ch"] = articu_ops.masked_mean(ch, ch_valid, cams, st.n_targets, self._ch_support(st), st.B)
        else:
            nc, nc_valid = self.ops.target_normal_consistency(st.normals, st.prior_normals_t, st.tmask)
        values["nc"] = articu_ops.masked_mean(nc, nc_valid, cams, st.n_targets, num_rigs=st.B)

    def _spatial_consistency(self, st: Step, values, aux) -> None:
        sdc, snc = self.enabled("sdc"), self.enabled("snc")
        if not (sdc or snc):
            return
        D0 = st.depth[0]
        plan = self._plan("spatial_consistency", st.B, D0.device)
        src_T_tgt, K_src, K_tgt_inv = plan.select(st.rows)
        rows = (plan.contexts, src_T_tgt, K_src, K_tgt_inv)
        visibility = {}
        if sdc and self.cfg.sdc_occlusion is not None:   # the source sees another surface: no word on the depth
            visibility = dict(occluded_rel=self.cfg.sdc_occlusion, seen_through_rel=self.cfg.sdc_seen_through)
            if self.cfg.sdc_edge is not None:
                visibility["taps_mask"] = ~pointwise.source_depth_edges(D0.detach(), self.cfg.sdc_edge)
        if sdc and snc and self.cfg.snc_mode == "direct":   # one pass: both share the rows and the projection
            out = self.ops.spatial_consistency(D0, D0, st.normals, st.normals, *rows, plan.groups, plan.mvrc, st.tmask,
                                               st.tmask, plan=plan.op_plan, **visibility)
            values["sdc"] = self._sdc_value(st, plan, out.depth_loss, out.depth_valid)
            values["snc"] = plan.reduce(out.normal_loss, out.normal_valid)["spatial"]
            return
        if sdc:
            loss, valid, _ = self.ops.depth_consistency(D0, D0, *rows, plan.groups, st.tmask, st.tmask,
                                                          plan=plan.op_plan, **visibility)
            values["sdc"] = self._sdc_value(st, plan, loss, valid)
        if not snc:
            return
        if self.cfg.snc_mode == "direct":
            loss, valid, _ = self.ops.normal_consistency(st.normals, D0, st.normals, *rows, plan.mvrc, plan.groups,
                                                         st.tmask, st.tmask, plan=plan.op_plan)
            values["snc"] = plan.reduce(loss, valid)["spatial"]
        else:   # GeoSurDepth's ~L_NC: one row per spatial group, reduced per target camera
            loss, valid = pointwise.depth_interpolation_normal_consistency(D0, D0, st.pseudo_t, st.pseudo_t, *rows)
            if st.tmask is not None:
                valid = valid & (st.tmask[plan.contexts[:, 0]] != 0)
            values["snc"] = articu_ops.masked_mean(loss, valid, plan.contexts[:, 0], st.n_targets, num_rigs=st.B)

    def _sdc_value(self, st: Step, plan: ContextPlan, loss: Tensor, valid: Tensor) -> Tensor:
        if st.prior_far_t is not None:   # sky / far background by the fitted prior: no metric information
            # Spatial groups hold one row each, so a group's row is its target's context.
            row_of_group = plan.contexts[:, 2].argsort()
            valid = valid & ~st.prior_far_t[plan.contexts[row_of_group, 0]]
        valid = articu_ops.losses.trimmed_valid(loss, valid, self.cfg.sdc_keep)   # edge blends: a robust mean
        return plan.reduce(loss, valid, self.cfg.sdc_min_support * st.H * st.W)["spatial"]

    def _prior_normal_consistency(self, st: Step, values, aux) -> None:
        if not self._enabled("prior_normal_consistency"):
            return
        D0 = st.depth[0]
        plan = self._plan("prior_normal_consistency", st.B, D0.device)
        src_T_tgt, K_src, K_tgt_inv = plan.select(st.rows)
        loss, valid, _ = self.ops.normal_consistency(
            st.prior_normals_t, D0, st.prior_normals, plan.contexts, src_T_tgt, K_src, K_tgt_inv, plan.mvrc,
            plan.groups, st.tmask, st.smask, plan=plan.op_plan)
        values.update(plan.reduce(loss, valid))

    def _camera_height(self, st: Step, values, aux) -> None:
        if not self.enabled("ch"):
            return
        if not self._nc_ch_fused:
            n_h = st.normals if self.cfg.ch_normals == "estimated" else st.prior_normals_t
            ch, ch_valid = self.ops.camera_height_loss(st.depth[0], st.K_inv, n_h, st.ground, self._heights(st))
            cams = torch.arange(st.n_targets, device=ch.device)
            values["ch"] = articu_ops.masked_mean(ch, ch_valid, cams, st.n_targets, self._ch_support(st), st.B)
        aux["ground"] = st.ground

    def _vpc(self, st: Step, values, aux) -> None:
        if not self.enabled("vpc"):
            return
        ref = st.batch["ref_T_body"].float()
        # index_select with a kept device tensor: indexing with a list copies it from the host every step
        tau_slots = constant(self, "tau_slots", [self.graph.slot(t) for t in self.cfg.taus], torch.long, ref.device)
        values["vpc"] = rig_vpc_loss(self.rig, st.body_motion.float(), ref[:, self.slot_t], ref.index_select(1, tau_slots),
                                     self.cfg.vpc_lambda_r, self.cfg.vpc_lambda_t)

    # ------------------------------------------------------------------ helpers
    def _pool_targets(self, st: Step) -> Tensor:
        """Pool index of every target image (the slot of t of each rig)."""
        rig = torch.arange(st.B, device=st.pool.device)[:, None]
        return ((rig * st.S + self.slot_t) * st.n + torch.arange(st.n, device=st.pool.device)).flatten()

    def _ch_support(self, st: Step) -> float:
        """A camera's CH weight grows with its ground support up to ch_min_support of the image."""
        return self.cfg.ch_min_support * st.H * st.W

    @staticmethod
    def _heights(st: Step) -> Tensor:
        return st.batch["camera_height"].float().flatten(0, 1)

    def _ground(self, normals: Tensor, depth: Tensor, K_inv: Tensor) -> Tensor:
        if self.cfg.ground_thr_deg is None:
            return pointwise.ground_mask(normals, depth, K_inv)
        return pointwise.ground_mask(normals, depth, K_inv, self.cfg.ground_thr_deg)


#: Prefix of the profiler range around each call of the objective's forward.
CALL_RANGE = "objective."

# The calls in the order they run (and so the order of their ops on the autograd tape).
CALLS: Dict[str, Callable[[Objective, Step, Dict[str, Tensor], Dict[str, Tensor]], None]] = {
    "photometric": Objective._photometric,
    "smoothness": Objective._smoothness,
    "prior_disparity": Objective._prior_disparity,
    "normal_terms": Objective._normal_terms,
    "spatial_consistency": Objective._spatial_consistency,
    "prior_normal_consistency": Objective._prior_normal_consistency,
    "camera_height": Objective._camera_height,
    "vpc": Objective._vpc,
}
