"""Context graph of a rig and the batched composition of its warps into context rows.

A *context* warps a source image into a target camera with eq. (1) of the paper,
``p' = K_j X_ij D_i K_i^-1 p``. For target camera i at time t and source camera j at
time tau, the five kinds of eq. (2) are, with ``E = L_T_C`` (camera -> its body's LiDAR,
see :mod:`articu_ops.rig`) and every ``X`` a ``src_T_tgt``::

    temporal                  X = T_i^{t tau}                                 (j = i)
    WV spatial                X = E_j^-1 E_i                                  (same body, tau = t)
    CV spatial                X = E_j^-1 T_{Li Lj}(t) E_i                     (other body, tau = t)
    WV spatial-temporal       X = T_j^{t tau} E_j^-1 E_i
    CV spatial-temporal       X = T_j^{t tau} E_j^-1 T_{Li Lj}(t) E_i

The paper prints the spatial factors as ``E_j E_i^-1`` (its E read as LiDAR -> camera
there) but distributes poses as ``E^-1 T E`` (E camera -> LiDAR); both are the same
transforms, written here in the one convention that makes both hold. ``T_{Li Lj} = Lj_T_Li``
comes from the body poses ``ref_T_body`` (articulation model or ICP) at the target time,
and ``T_C^{t tau} = E_C^-1 T_L^{t tau} E_C`` from the predicted body motions
(:func:`articu_ops.poses.distribute_pose`).

Which pairs are contexts (:func:`build_context_graph`):

* WV spatial: neighbours in each body's camera ring (``ring_closed`` joins its ends).
* CV spatial of type k: two cameras of different bodies with exactly k cameras between
  them along the rig's ``perimeter`` (the shorter way round). For the default 10-camera
  rig this gives the paper's Table I (type 0: C8-C2, C7-C3; ...).
* Every pair is used in both directions (each camera is the target once).
* Spatial-temporal contexts use the same pairs at each source time tau.
* MVRC (CVCDepth's multi-view reconstruction consistency) pairs every spatial row (j at t)
  with the spatial-temporal rows of the same (target, source camera) at each tau.

Every kind, and every CV type, is switchable (:class:`ContextConfig`) for ablations.

Layout of the rows (what the fused photometric ops consume). For ``B`` rig instances
(the batch), ``n_cams`` cameras and time slots ``s = 0 .. n_slots-1`` for the sorted times
``taus + {0}`` (default ``t-1, t, t+1`` -> slots 0, 1, 2):

* targets are the images at time t, ordered (rig, camera):
  ``target = rig * n_cams + cam``, i.e. a ``(B * n_cams, C, H, W)`` tensor;
* sources index a pool ordered (rig, time slot, camera):
  ``source = (rig * n_slots + slot) * n_cams + cam``, i.e. a ``(B * n_slots * n_cams, C, H, W)``
  tensor, which is ``images.reshape(B * n_slots * n_cams, C, H, W)`` for images stacked as
  ``(B, n_slots, n_cams, C, H, W)``. The pool holds the targets too (slot of t).
* rows are ordered by rig, target camera, then group; ``src_T_tgt (R, 4, 4)``,
  ``K_src (R, 3, 3)`` and ``K_tgt_inv (R, 3, 3)`` are the row's warp. Index tensors are int64.
* ``group``: rows with the same group id are reduced together by a per-pixel minimum
  (the ``min_tau`` of the temporal and spatial-temporal losses; a spatial group has one
  row). ``group_kind`` / ``group_target`` / ``group_cv_type`` describe each group.
* MVRC rows ``(mvrc_a, mvrc_b, mvrc_group)``: ``mvrc_a`` is the spatial row (source j at t),
  ``mvrc_b`` the spatial-temporal row (source j at tau) whose warped images are compared;
  rows of one ``mvrc_group`` are min-reduced over tau.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum
from typing import Dict, FrozenSet, List, Optional, Sequence, Tuple

import torch
from torch import Tensor

from articu_ops.poses import distribute_pose, rigid_inverse
from articu_ops.rig import Rig


class Kind(IntEnum):
    TEMPORAL = 0
    WV_SPATIAL = 1
    CV_SPATIAL = 2
    WV_SPATIAL_TEMPORAL = 3
    CV_SPATIAL_TEMPORAL = 4


SPATIAL_KINDS = (Kind.WV_SPATIAL, Kind.CV_SPATIAL)
SPATIAL_TEMPORAL_KINDS = (Kind.WV_SPATIAL_TEMPORAL, Kind.CV_SPATIAL_TEMPORAL)


@dataclass(frozen=True)
class ContextConfig:
    """Which contexts to build. ``cv_*`` list the cross-vehicle types used (empty: none)."""
    temporal: bool = True
    wv_spatial: bool = True
    cv_spatial: Tuple[int, ...] = (0, 1, 2)
    wv_spatial_temporal: bool = True
    cv_spatial_temporal: Tuple[int, ...] = (0, 1, 2)
    mvrc: bool = True
    taus: Tuple[int, ...] = (-1, 1)

    def __post_init__(self):
        taus = tuple(self.taus)
        if not taus or 0 in taus or len(set(taus)) != len(taus) or not all(isinstance(t, int) for t in taus):
            raise ValueError(f"ContextConfig.taus must be distinct non-zero integer frame offsets, got {self.taus!r}")
        for name in ("cv_spatial", "cv_spatial_temporal"):
            v = tuple(getattr(self, name))
            if not all(isinstance(k, int) and k >= 0 for k in v):
                raise ValueError(f"ContextConfig.{name} must list cross-vehicle types >= 0, got {v!r}")
            object.__setattr__(self, name, tuple(sorted(set(v))))
        object.__setattr__(self, "taus", taus)


@dataclass(frozen=True)
class Edge:
    """One context of one rig instance: target camera, source camera and time, kind."""
    target: int
    source: int
    tau: int            # source time offset (0 for spatial)
    kind: Kind
    cv_type: int        # -1 unless cross-vehicle
    group: int          # within one rig instance


@dataclass
class ContextRows:
    """Context rows of ``B`` rig instances; see the module docstring for the layout."""
    target: Tensor          # (R,) int64
    source: Tensor          # (R,) int64
    src_T_tgt: Tensor       # (R, 4, 4)
    K_src: Tensor           # (R, 3, 3)
    K_tgt_inv: Tensor       # (R, 3, 3)
    group: Tensor           # (R,) int64
    kind: Tensor            # (R,) int64, Kind
    cv_type: Tensor         # (R,) int64, -1 where not cross-vehicle
    tau: Tensor             # (R,) int64 source time offset
    group_kind: Tensor      # (G,) int64
    group_target: Tensor    # (G,) int64 target index of each group
    group_cv_type: Tensor   # (G,) int64
    mvrc_a: Tensor          # (M,) int64 row index (spatial, at t)
    mvrc_b: Tensor          # (M,) int64 row index (spatial-temporal, at tau)
    mvrc_group: Tensor      # (M,) int64
    n_targets: int
    n_sources: int

    @property
    def n_rows(self) -> int:
        return self.target.shape[0]

    @property
    def n_groups(self) -> int:
        return self.group_kind.shape[0]


def ring_neighbours(rig: Rig) -> List[Tuple[int, int]]:
    """Unordered within-vehicle neighbour pairs (camera indices) from each body's ring."""
    pairs = []
    for b in rig.bodies:
        ring = [rig.camera_index(n) for n in b.ring]
        n = len(ring)
        links = [(ring[k], ring[k + 1]) for k in range(n - 1)]
        if b.ring_closed and n > 2:
            links.append((ring[-1], ring[0]))
        pairs += [tuple(sorted(p)) for p in links]
    return sorted(set(pairs))


def cross_vehicle_pairs(rig: Rig, max_type: int = 2) -> Dict[int, List[Tuple[int, int]]]:
    """Unordered cross-vehicle pairs by type (intermediate cameras along the perimeter)."""
    per = [rig.camera_index(n) for n in rig.perimeter]
    body = rig.cam_body().tolist()
    n = len(per)
    out: Dict[int, List[Tuple[int, int]]] = {k: [] for k in range(max_type + 1)}
    for a in range(n):
        for b in range(a + 1, n):
            i, j = per[a], per[b]
            if body[i] == body[j]:
                continue
            between = min(b - a, n - (b - a)) - 1
            if between <= max_type:
                out[between].append(tuple(sorted((i, j))))
    return {k: sorted(v) for k, v in out.items()}


@dataclass
class ContextGraph:
    """The contexts of one rig instance (:func:`build_context_graph`); compose with :meth:`compose`."""
    rig: Rig
    config: ContextConfig
    edges: List[Edge]
    mvrc: List[Tuple[int, int, int]]        # (edge a, edge b, mvrc group) within one instance
    slots: Tuple[int, ...]                  # sorted time offsets of the pool's slots
    _index: Dict[str, Dict[str, Tensor]] = field(default_factory=dict, repr=False)
    _host: Dict[str, int] = field(default_factory=dict, repr=False)
    _plans: Dict[tuple, "ContextPlan"] = field(default_factory=dict, repr=False)

    @property
    def n_slots(self) -> int:
        return len(self.slots)

    def slot(self, tau: int) -> int:
        return self.slots.index(tau)

    def pairs(self, kind: Kind, cv_type: Optional[int] = None) -> FrozenSet[FrozenSet[str]]:
        """Unordered camera-name pairs of the edges of one kind (and CV type)."""
        names = self.rig.camera_names
        return frozenset(frozenset((names[e.target], names[e.source])) for e in self.edges
                         if e.kind == kind and (cv_type is None or e.cv_type == cv_type))

    def compose(self, body_motion: Optional[Tensor] = None, cam_motion: Optional[Tensor] = None,
                ref_T_body: Optional[Tensor] = None, K: Optional[Tensor] = None) -> ContextRows:
        """Context rows of a batch of ``B`` rig instances, differentiable w.r.t. the poses.

        Args:
            body_motion: ``(B, n_taus, n_bodies, 4, 4)`` predicted motion ``T_L^{t tau}`` of each
                body's LiDAR frame for ``config.taus`` in order; distributed to the cameras with
                ``E^-1 T E``. Give this or ``cam_motion`` when temporal kinds are on.
            cam_motion: ``(B, n_taus, n_cams, 4, 4)`` per-camera motions ``T_C^{t tau}`` instead.
            ref_T_body: ``(B, n_bodies, 4, 4)`` body poses in the reference body at time t
                (:func:`articu_ops.poses.body_poses` or ICP); needed for cross-vehicle kinds.
            K: ``(B, n_cams, 3, 3)`` or ``(n_cams, 3, 3)`` intrinsics of the images warped
                (e.g. ``rig.intrinsics(384, 640)``); default: the rig file's.
        """
        return compose_contexts(self, body_motion, cam_motion, ref_T_body, K)

    def plan(self, terms: Dict[str, Sequence[int]], batch_size: int, device=None, *, with_mvrc: bool = False,
             source_at_t: bool = False, reduce_min: bool = True, automask: bool = False,
             temporal_border: bool = False) -> "ContextPlan":
        """The :class:`ContextPlan` of one fused call over ``batch_size`` rigs (built once, cached).

        Args:
            terms: term name -> the group kinds (:class:`Kind`, or ``MVRC_KIND``) it reduces.
                Rows of every listed kind are in the call.
            batch_size: rig instances ``B`` of the rows :meth:`compose` returns.
            device: where the index tensors live (default CPU).
            with_mvrc: add the MVRC rows (and the spatial / spatial-temporal rows they compare).
            source_at_t: sources index the ``(B * n_cams)`` targets at t (depth or normal maps of
                the target cameras) instead of the ``(B * n_slots * n_cams)`` image pool.
            reduce_min / automask / temporal_border: the ``groups`` columns (min or mean over a
                group's candidates; the auto-mask and border padding on temporal groups).
        """
        device = torch.device("cpu") if device is None else torch.device(device)
        if not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"ContextGraph.plan: argument 'batch_size' must be an int >= 1, got {batch_size!r}")
        key = (tuple((k, tuple(int(x) for x in v)) for k, v in terms.items()), batch_size, str(device), with_mvrc,
               source_at_t, reduce_min, automask, temporal_border)
        if key not in self._plans:
            plan = _make_plan(self, terms, batch_size, device, with_mvrc, source_at_t, reduce_min, automask,
                              temporal_border)
            # The ops' own flattened plan, built (and checked) once here instead of in every call.
            from articu_ops.ops import context_plan
            plan.op_plan = context_plan(plan.contexts, plan.mvrc, plan.groups, plan.n_targets, plan.n_sources,
                                        allow_automask=automask)
            self._plans[key] = plan
        return self._plans[key]


def build_context_graph(rig: Rig, config: ContextConfig = ContextConfig()) -> ContextGraph:
    """The contexts of ``rig`` selected by ``config`` (see the module docstring)."""
    wv = ring_neighbours(rig)
    max_type = max(config.cv_spatial + config.cv_spatial_temporal, default=-1)
    cv = cross_vehicle_pairs(rig, max_type) if max_type >= 0 else {}
    spatial: List[Tuple[int, int, Kind, int]] = []        # (i, j, kind, type) undirected -> directed below
    st: List[Tuple[int, int, Kind, int]] = []
    for a, b in wv:
        for i, j in ((a, b), (b, a)):
            if config.wv_spatial:
                spatial.append((i, j, Kind.WV_SPATIAL, -1))
            if config.wv_spatial_temporal:
                st.append((i, j, Kind.WV_SPATIAL_TEMPORAL, -1))
    for k, pairs in cv.items():
        for a, b in pairs:
            for i, j in ((a, b), (b, a)):
                if k in config.cv_spatial:
                    spatial.append((i, j, Kind.CV_SPATIAL, k))
                if k in config.cv_spatial_temporal:
                    st.append((i, j, Kind.CV_SPATIAL_TEMPORAL, k))

    edges: List[Edge] = []
    mvrc: List[Tuple[int, int, int]] = []
    group = 0
    n_mvrc_groups = 0
    for i in range(rig.n_cams):  # rows ordered by target, then group
        if config.temporal:
            edges += [Edge(i, i, tau, Kind.TEMPORAL, -1, group) for tau in config.taus]
            group += 1
        spatial_row: Dict[int, int] = {}
        for (ti, j, kind, k) in sorted((s for s in spatial if s[0] == i), key=lambda s: (s[2], s[3], s[1])):
            spatial_row[j] = len(edges)
            edges.append(Edge(i, j, 0, kind, k, group))
            group += 1
        for (ti, j, kind, k) in sorted((s for s in st if s[0] == i), key=lambda s: (s[2], s[3], s[1])):
            rows = []
            for tau in config.taus:
                rows.append(len(edges))
                edges.append(Edge(i, j, tau, kind, k, group))
            group += 1
            if config.mvrc and j in spatial_row:
                mvrc += [(spatial_row[j], r, n_mvrc_groups) for r in rows]
                n_mvrc_groups += 1
    return ContextGraph(rig, config, edges, mvrc, tuple(sorted(set(config.taus) | {0})))


def _index_tensors(graph: ContextGraph, device) -> Dict[str, Tensor]:
    key = str(device)
    if key in graph._index:
        return graph._index[key]
    e = graph.edges
    cam_body = graph.rig.cam_body().tolist()
    # Unique spatial (i, j) pairs; entry 0 of the spatial table is the identity (temporal rows).
    pairs: Dict[Tuple[int, int], int] = {}
    for x in e:
        if x.kind != Kind.TEMPORAL:
            pairs.setdefault((x.target, x.source), len(pairs) + 1)
    long = dict(dtype=torch.int64, device=device)
    out = {
        "target": torch.tensor([x.target for x in e], **long),
        "source": torch.tensor([x.source for x in e], **long),
        "slot": torch.tensor([graph.slot(x.tau) for x in e], **long),
        "tau": torch.tensor([x.tau for x in e], **long),
        "kind": torch.tensor([int(x.kind) for x in e], **long),
        "cv_type": torch.tensor([x.cv_type for x in e], **long),
        "group": torch.tensor([x.group for x in e], **long),
        "pair": torch.tensor([pairs.get((x.target, x.source), 0) if x.kind != Kind.TEMPORAL else 0 for x in e], **long),
        "pair_i": torch.tensor([p[0] for p in pairs], **long),
        "pair_j": torch.tensor([p[1] for p in pairs], **long),
        "pair_bi": torch.tensor([cam_body[p[0]] for p in pairs], **long),
        "pair_bj": torch.tensor([cam_body[p[1]] for p in pairs], **long),
        # Integer positions, not a bool mask: indexing with a device mask waits for the device (nonzero).
        "pair_cross": torch.tensor([k for k, p in enumerate(pairs) if cam_body[p[0]] != cam_body[p[1]]], **long),
        "mvrc_a": torch.tensor([m[0] for m in graph.mvrc], **long),
        "mvrc_b": torch.tensor([m[1] for m in graph.mvrc], **long),
        "mvrc_group": torch.tensor([m[2] for m in graph.mvrc], **long),
    }
    n_groups = max((x.group for x in e), default=-1) + 1
    first = {}
    for x in e:
        first.setdefault(x.group, x)
    out["group_kind"] = torch.tensor([int(first[g].kind) for g in range(n_groups)], **long)
    out["group_target"] = torch.tensor([first[g].target for g in range(n_groups)], **long)
    out["group_cv_type"] = torch.tensor([first[g].cv_type for g in range(n_groups)], **long)
    graph._index[key] = out
    return out


def _host_facts(graph: ContextGraph) -> Dict[str, int]:
    """What compose needs to know of the graph on the host (from its lists, not its device tensors:
    reading those would wait for the device)."""
    if not graph._host:   # once per graph: compose runs every step
        cam_body = graph.rig.cam_body().tolist()
        graph._host.update(
            has_cross=any(x.kind != Kind.TEMPORAL and cam_body[x.target] != cam_body[x.source] for x in graph.edges),
            n_mvrc_groups=max((m[2] for m in graph.mvrc), default=-1) + 1)
    return graph._host


def _float_ref(*ts):
    for t in ts:
        if t is not None:
            return t
    return None


def compose_contexts(graph: ContextGraph, body_motion: Optional[Tensor] = None, cam_motion: Optional[Tensor] = None,
                     ref_T_body: Optional[Tensor] = None, K: Optional[Tensor] = None) -> ContextRows:
    """See :meth:`ContextGraph.compose`."""
    rig, cfg = graph.rig, graph.config
    n_cams, n_tau = rig.n_cams, len(cfg.taus)
    needs_motion = any(x.kind in (Kind.TEMPORAL,) + SPATIAL_TEMPORAL_KINDS for x in graph.edges)
    needs_bodies = any(x.kind in (Kind.CV_SPATIAL, Kind.CV_SPATIAL_TEMPORAL) for x in graph.edges)
    if body_motion is not None and cam_motion is not None:
        raise ValueError("give either 'body_motion' or 'cam_motion', not both")
    ref = _float_ref(body_motion, cam_motion, ref_T_body, K)
    if ref is None:
        if needs_motion or needs_bodies:
            raise ValueError("compose: the enabled contexts need poses: 'body_motion' or 'cam_motion' for temporal "
                             "kinds, 'ref_T_body' for cross-vehicle kinds")
        raise ValueError("compose: pass at least one tensor (e.g. 'K') to fix the batch size, dtype and device")
    B, dtype, device = ref.shape[0], ref.dtype, ref.device

    if body_motion is not None:
        if body_motion.shape != (B, n_tau, rig.n_bodies, 4, 4):
            raise ValueError(f"argument 'body_motion' must have shape (B, n_taus={n_tau}, n_bodies={rig.n_bodies}, 4, 4), "
                             f"got {tuple(body_motion.shape)}")
        cam_motion = distribute_pose(body_motion, rig)
    if cam_motion is not None:
        if cam_motion.shape != (B, n_tau, n_cams, 4, 4):
            raise ValueError(f"argument 'cam_motion' must have shape (B, n_taus={n_tau}, n_cams={n_cams}, 4, 4), "
                             f"got {tuple(cam_motion.shape)}")
    elif needs_motion:
        raise ValueError("compose: temporal / spatial-temporal contexts are enabled: pass 'body_motion' "
                         f"(B, {n_tau}, {rig.n_bodies}, 4, 4) or 'cam_motion' (B, {n_tau}, {n_cams}, 4, 4)")
    if ref_T_body is not None:
        if ref_T_body.shape != (B, rig.n_bodies, 4, 4):
            raise ValueError(f"argument 'ref_T_body' must have shape (B, n_bodies={rig.n_bodies}, 4, 4), "
                             f"got {tuple(ref_T_body.shape)}")
    elif needs_bodies:
        raise ValueError("compose: cross-vehicle contexts are enabled: pass 'ref_T_body' (B, n_bodies, 4, 4) "
                         "(articu_ops.poses.body_poses from the articulation angle, or ICP)")
    if K is None:
        K = rig.K(dtype, device)
    if K.dim() == 3:
        K = K.expand(B, *K.shape)
    if K.shape != (B, n_cams, 3, 3):
        raise ValueError(f"argument 'K' must have shape (n_cams={n_cams}, 3, 3) or (B, {n_cams}, 3, 3), got {tuple(K.shape)}")
    for name, t in (("body_motion", body_motion), ("cam_motion", cam_motion), ("ref_T_body", ref_T_body), ("K", K)):
        if t is not None and (t.dtype != dtype or t.device != device):
            raise ValueError(f"argument '{name}' must have dtype {dtype} and device {device} like the other poses, "
                             f"got {t.dtype} on {t.device}")

    idx = _index_tensors(graph, device)
    R = idx["target"].shape[0]
    eye = torch.eye(4, dtype=dtype, device=device)

    # Motion table (B, n_slots, n_cams): slot of t holds the identity, so spatial rows need no special case.
    if cam_motion is not None:
        per_slot = []
        for s, tau in enumerate(graph.slots):
            per_slot.append(eye.expand(B, n_cams, 4, 4) if tau == 0 else cam_motion[:, cfg.taus.index(tau)])
        M = torch.stack(per_slot, 1)
    else:
        M = eye.expand(B, graph.n_slots, n_cams, 4, 4)
    # Spatial table (B, 1 + n_pairs): E_j^-1 [Lj_T_Li] E_i; WV entries stay constant (no articulation).
    E = rig.E(dtype, device)
    E_inv = rigid_inverse(E)
    n_pairs = idx["pair_i"].shape[0]
    if n_pairs:
        S = (E_inv[idx["pair_j"]] @ E[idx["pair_i"]]).expand(B, n_pairs, 4, 4)
        if _host_facts(graph)["has_cross"]:
            inv_ref = rigid_inverse(ref_T_body)
            cross = idx["pair_cross"]
            lij = inv_ref[:, idx["pair_bj"][cross]] @ ref_T_body[:, idx["pair_bi"][cross]]   # Lj_T_Li
            S_cross = E_inv[idx["pair_j"][cross]] @ lij @ E[idx["pair_i"][cross]]
            S = S.index_copy(1, cross, S_cross)
        S = torch.cat([eye.expand(B, 1, 4, 4), S], 1)
    else:
        S = eye.expand(B, 1, 4, 4)

    b = torch.arange(B, device=device)[:, None]
    src_T_tgt = M[b, idx["slot"][None], idx["source"][None]] @ S[b, idx["pair"][None]]     # (B, R, 4, 4)
    K_inv = torch.linalg.inv_ex(K).inverse   # no error check: the check would wait for the device
    K_src = K[b, idx["source"][None]]
    K_tgt_inv = K_inv[b, idx["target"][None]]

    G = idx["group_kind"].shape[0]
    n_mvrc_groups = _host_facts(graph)["n_mvrc_groups"]
    off = torch.arange(B, device=device)[:, None]
    return ContextRows(
        target=(off * n_cams + idx["target"]).reshape(-1),
        source=((off * graph.n_slots + idx["slot"]) * n_cams + idx["source"]).reshape(-1),
        src_T_tgt=src_T_tgt.reshape(B * R, 4, 4),
        K_src=K_src.reshape(B * R, 3, 3),
        K_tgt_inv=K_tgt_inv.reshape(B * R, 3, 3),
        group=(off * G + idx["group"]).reshape(-1),
        kind=idx["kind"].repeat(B),
        cv_type=idx["cv_type"].repeat(B),
        tau=idx["tau"].repeat(B),
        group_kind=idx["group_kind"].repeat(B),
        group_target=(off * n_cams + idx["group_target"]).reshape(-1),
        group_cv_type=idx["group_cv_type"].repeat(B),
        mvrc_a=(off * R + idx["mvrc_a"]).reshape(-1),
        mvrc_b=(off * R + idx["mvrc_b"]).reshape(-1),
        mvrc_group=(off * n_mvrc_groups + idx["mvrc_group"]).reshape(-1),
        n_targets=B * n_cams,
        n_sources=B * graph.n_slots * n_cams,
    )


# ------------------------------------------------------------------ plans: ready op arguments

MVRC_KIND = 5
"""``group_kind`` of MVRC groups in a :class:`ContextPlan` (after the five :class:`Kind` values)."""


@dataclass
class ContextPlan:
    """The arguments of one fused context-op call for a batch of ``B`` rigs, built once.

    The rows a call needs, their index rows ``contexts (C, 3)``, ``mvrc (R, 3)`` and
    ``groups (G, 3)``, and how each loss term reduces the returned ``(G, 1, H, W)`` maps
    depend only on the rig, the context switches and ``B``: :meth:`ContextGraph.plan`
    builds them once on the device (cached), and every step only gathers the step's poses
    (:meth:`select`) and reduces (:meth:`reduce`): no host synchronisation.

    Example:
        >>> import torch, articu_ops
        >>> from articu_ops.rig import load_rig
        >>> from articu_ops.contexts import ContextConfig, Kind, build_context_graph
        >>> rig = load_rig("articulated_10cam")
        >>> graph = build_context_graph(rig, ContextConfig(temporal=False, wv_spatial_temporal=False,
        ...                                                  cv_spatial_temporal=(), mvrc=False))
        >>> plan = graph.plan({"wv": (Kind.WV_SPATIAL,), "cv": (Kind.CV_SPATIAL,)}, batch_size=1,
        ...                   source_at_t=True)
        >>> from articu_ops.poses import body_poses
        >>> rows = graph.compose(ref_T_body=body_poses(rig, torch.tensor([[0.2]])), K=rig.intrinsics(48, 80).float()[None])
        >>> src_T_tgt, K_src, K_tgt_inv = plan.select(rows)
        >>> depth = torch.full((10, 1, 48, 80), 8.0)
        >>> loss, valid, _ = articu_ops.depth_consistency(depth, depth, plan.contexts, src_T_tgt, K_src, K_tgt_inv,
        ...                                               plan.groups, plan=plan.op_plan)
        >>> sorted(plan.reduce(loss, valid))
        ['cv', 'wv']
    """
    row_index: Tensor       # (C,) rows of the composed ContextRows this call uses
    contexts: Tensor        # (C, 3) (target, source, group)
    mvrc: Tensor            # (R, 3) (context_a, context_b, group)
    groups: Tensor          # (G, 3) (reduce 0=min 1=mean, automask, padding 0=zeros 1=border)
    group_kind: Tensor      # (G,) Kind, or MVRC_KIND
    group_target: Tensor    # (G,) target index (camera of a rig) of each group
    term_groups: Dict[str, Tuple[Tensor, Tensor]]   # term -> (group indices, their targets); terms with groups
    empty_terms: Tuple[str, ...]                    # terms asked for that have no group (their value is 0)
    n_targets: int
    n_sources: int
    n_rows: int             # rows of the composed ContextRows the plan indexes (B * rows of one rig)
    batch_size: int = 1     # B: reductions are per rig, then over rigs
    op_plan: Optional[Tensor] = None   # articu_ops.context_plan of the index rows: pass as ``plan=`` to the op

    def __post_init__(self):
        # Every term's groups in one index, and each one's term * n_targets + target: reduce() does all terms at once.
        if self.term_groups:
            self._term_slots = (torch.cat([g for g, _ in self.term_groups.values()]),
                                torch.cat([t * self.n_targets + cam for t, (_, cam) in enumerate(self.term_groups.values())]))

    @property
    def n_groups(self) -> int:
        return self.groups.shape[0]

    def select(self, rows: ContextRows) -> Tuple[Tensor, Tensor, Tensor]:
        """``(src_T_tgt, K_src, K_tgt_inv)`` of this call's rows from one step's composed rows."""
        if rows.n_rows != self.n_rows:
            raise ValueError(f"ContextPlan.select: the plan indexes {self.n_rows} composed rows, got {rows.n_rows}: "
                             "compose the graph the plan was built from, at the plan's batch size")
        i = self.row_index
        return rows.src_T_tgt.index_select(0, i), rows.K_src.index_select(0, i), rows.K_tgt_inv.index_select(0, i)

    def reduce(self, loss: Tensor, valid: Tensor, min_count: float = 0.0) -> Dict[str, Tensor]:
        """Each term's masked mean of its groups' maps: per target camera, then over cameras
        (``min_count``: :func:`articu_ops.masked_mean`'s support weighting)."""
        from articu_ops.losses import camera_mean, group_sums
        out = {}
        if self.term_groups:   # the maps read once, the terms reduced together
            num, den = group_sums(loss, valid)
            g, slot = self._term_slots
            values = camera_mean(num.index_select(0, g), den.index_select(0, g), slot, self.n_targets, min_count,
                                 self.batch_size, len(self.term_groups))
            out = dict(zip(self.term_groups, values.unbind()))
        for name in self.empty_terms:
            out[name] = loss.new_zeros(())
        return out


def _make_plan(graph: "ContextGraph", terms: Dict[str, Sequence[int]], batch_size: int, device, with_mvrc: bool,
               source_at_t: bool, reduce_min: bool, automask: bool, temporal_border: bool) -> ContextPlan:
    """Host-side construction of a :class:`ContextPlan` (plain Python lists; one upload)."""
    edges, n_cams, B = graph.edges, graph.rig.n_cams, batch_size
    R = len(edges)
    kinds = {int(k) for ks in terms.values() for k in ks if int(k) != MVRC_KIND}
    keep = [int(e.kind) in kinds for e in edges]
    use_mvrc = with_mvrc and bool(graph.mvrc)
    if use_mvrc:
        for a, b, _ in graph.mvrc:
            keep[a] = keep[b] = True
    local = [r for r in range(R) if keep[r]]
    new_local = {r: k for k, r in enumerate(local)}
    local_groups = sorted({edges[r].group for r in local})
    group_pos = {g: k for k, g in enumerate(local_groups)}
    first = {}
    for e in edges:
        first.setdefault(e.group, e)
    Gc, C1 = len(local_groups), len(local)
    n_mvrc_groups = max((m[2] for m in graph.mvrc), default=-1) + 1 if use_mvrc else 0
    n_slots = graph.n_slots

    def source_index(b: int, e: Edge) -> int:
        if source_at_t:
            return b * n_cams + e.source
        return (b * n_slots + graph.slot(e.tau)) * n_cams + e.source

    row_index, contexts = [], []
    for b in range(B):
        for r in local:
            e = edges[r]
            row_index.append(b * R + r)
            contexts.append((b * n_cams + e.target, source_index(b, e), b * Gc + group_pos[e.group]))
    group_kind = [int(first[g].kind) for b in range(B) for g in local_groups]
    group_target = [b * n_cams + first[g].target for b in range(B) for g in local_groups]
    mvrc_rows = []
    if use_mvrc:
        m_target = [0] * (B * n_mvrc_groups)
        for b in range(B):
            for a, bb, mg in graph.mvrc:
                mvrc_rows.append((b * C1 + new_local[a], b * C1 + new_local[bb], B * Gc + b * n_mvrc_groups + mg))
                m_target[b * n_mvrc_groups + mg] = b * n_cams + edges[a].target
        group_kind += [MVRC_KIND] * (B * n_mvrc_groups)
        group_target += m_target
    groups = []
    for k in group_kind:
        temporal = k == int(Kind.TEMPORAL)
        groups.append((0 if reduce_min else 1, int(automask and temporal), int(temporal_border and temporal)))

    long = dict(dtype=torch.int64, device=device)
    term_groups, empty = {}, []
    for name, ks in terms.items():
        want = {int(k) for k in ks}
        idx = [g for g, k in enumerate(group_kind) if k in want]
        if idx:
            term_groups[name] = (torch.tensor(idx, **long), torch.tensor([group_target[g] for g in idx], **long))
        else:
            empty.append(name)
    return ContextPlan(
        row_index=torch.tensor(row_index, **long),
        contexts=torch.tensor(contexts, **long).reshape(-1, 3),
        mvrc=torch.tensor(mvrc_rows, **long).reshape(-1, 3),
        groups=torch.tensor(groups, **long).reshape(-1, 3),
        group_kind=torch.tensor(group_kind, **long),
        group_target=torch.tensor(group_target, **long),
        term_groups=term_groups, empty_terms=tuple(empty),
        n_targets=B * n_cams, n_sources=B * (n_cams if source_at_t else n_slots * n_cams), n_rows=B * R, batch_size=B)
