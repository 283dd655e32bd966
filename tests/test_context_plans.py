"""ContextGraph.plan: the op arguments of one fused call, against a selection made directly from the
composed rows (boolean masks and torch.unique over ContextRows), for batch sizes 1-3."""
import doctest

import pytest
import torch

import articu_ops
from articu_ops import contexts as C
from articu_ops.contexts import MVRC_KIND, ContextConfig, Kind, build_context_graph
from articu_ops.poses import body_poses, make_pose, rotation_from_ypr
from articu_ops.rig import load_rig


def _rows(graph, B, seed=0):
    g = torch.Generator().manual_seed(seed)
    rig = graph.rig
    n_tau = len(graph.config.taus)
    R = rotation_from_ypr(0.05 * torch.randn(B, n_tau, rig.n_bodies, 3, generator=g, dtype=torch.float64))
    motion = make_pose(R, torch.randn(B, n_tau, rig.n_bodies, 3, generator=g, dtype=torch.float64))
    ref = body_poses(rig, 0.3 * torch.randn(B, 1, generator=g, dtype=torch.float64))
    return graph.compose(body_motion=motion, ref_T_body=ref, K=rig.intrinsics(24, 40).double())


def _direct(rows, kinds, with_mvrc, source_at_t, n_slots, n_cams):
    """The selection written from the rows' own fields."""
    kinds_t = torch.tensor([k for k in kinds if k != MVRC_KIND], dtype=torch.int64)
    keep = torch.isin(rows.kind, kinds_t)
    mv = with_mvrc and rows.mvrc_a.numel() > 0
    if mv:
        keep[rows.mvrc_a] = True
        keep[rows.mvrc_b] = True
    idx = keep.nonzero().flatten()
    renum = torch.cumsum(keep.long(), 0) - 1
    groups, ginv = torch.unique(rows.group[idx], return_inverse=True)
    kind, target = rows.group_kind[groups], rows.group_target[groups]
    source = rows.source[idx]
    if source_at_t:
        source = (source // (n_slots * n_cams)) * n_cams + source % n_cams
    ctx = torch.stack([rows.target[idx], source, ginv], 1)
    mvrc = torch.zeros(0, 3, dtype=torch.int64)
    if mv:
        mg, minv = torch.unique(rows.mvrc_group, return_inverse=True)
        mvrc = torch.stack([renum[rows.mvrc_a], renum[rows.mvrc_b], minv + groups.numel()], 1)
        kind = torch.cat([kind, torch.full((mg.numel(),), MVRC_KIND)])
        target = torch.cat([target, torch.zeros(mg.numel(), dtype=torch.int64).scatter_(0, minv, rows.target[rows.mvrc_a])])
    return idx, ctx, mvrc, kind, target


CASES = [
    ({"t": (Kind.TEMPORAL,), "s": (Kind.WV_SPATIAL, Kind.CV_SPATIAL), "m": (MVRC_KIND,)}, True, False),
    ({"wv": (Kind.WV_SPATIAL,), "cvst": (Kind.CV_SPATIAL_TEMPORAL,)}, False, False),
    ({"spatial": (Kind.WV_SPATIAL, Kind.CV_SPATIAL)}, False, True),
    ({"pnc_mvrc": (MVRC_KIND,)}, True, False),
]


@pytest.mark.parametrize("B", [1, 3])
@pytest.mark.parametrize("terms,with_mvrc,source_at_t", CASES)
def test_plan_matches_direct_selection(B, terms, with_mvrc, source_at_t):
    rig = load_rig("articulated_10cam")
    graph = build_context_graph(rig, ContextConfig())
    rows = _rows(graph, B)
    plan = graph.plan(terms, B, with_mvrc=with_mvrc, source_at_t=source_at_t, automask=True, temporal_border=True)
    kinds = sorted({int(k) for v in terms.values() for k in v})
    idx, ctx, mvrc, kind, target = _direct(rows, kinds, with_mvrc, source_at_t, graph.n_slots, rig.n_cams)
    assert torch.equal(plan.row_index, idx)
    assert torch.equal(plan.contexts, ctx)
    assert torch.equal(plan.mvrc, mvrc)
    assert torch.equal(plan.group_kind, kind)
    assert torch.equal(plan.group_target, target)
    temporal = (kind == int(Kind.TEMPORAL)).long()
    assert torch.equal(plan.groups, torch.stack([torch.zeros_like(kind), temporal, temporal], 1))
    src_T_tgt, K_src, K_tgt_inv = plan.select(rows)
    assert torch.equal(src_T_tgt, rows.src_T_tgt[idx]) and torch.equal(K_src, rows.K_src[idx])
    assert torch.equal(K_tgt_inv, rows.K_tgt_inv[idx])
    assert plan.n_targets == B * rig.n_cams
    assert plan.n_sources == B * rig.n_cams * (1 if source_at_t else graph.n_slots)
    # Each term reduces exactly the groups of its kinds.
    for name, ks in terms.items():
        sel = torch.isin(kind, torch.tensor([int(k) for k in ks]))
        if name in plan.term_groups:
            g, cam = plan.term_groups[name]
            assert torch.equal(g, sel.nonzero().flatten()) and torch.equal(cam, target[sel])
        else:
            assert name in plan.empty_terms and not bool(sel.any())


def test_plan_reduce_is_masked_mean_per_term_and_cached():
    rig = load_rig("articulated_10cam")
    graph = build_context_graph(rig, ContextConfig())
    terms = {"t": (Kind.TEMPORAL,), "cv": (Kind.CV_SPATIAL,), "none": (Kind.WV_SPATIAL_TEMPORAL, 99)}
    plan = graph.plan(terms, 2)
    assert graph.plan(terms, 2) is plan and graph.plan(terms, 1) is not plan
    g = torch.Generator().manual_seed(1)
    loss = torch.rand(plan.n_groups, 1, 4, 5, generator=g)
    valid = torch.rand(plan.n_groups, 1, 4, 5, generator=g) > 0.3
    out = plan.reduce(loss, valid)
    for name, ks in terms.items():
        sel = torch.isin(plan.group_kind, torch.tensor(ks))
        want = articu_ops.masked_mean(loss[sel], valid[sel], plan.group_target[sel], plan.n_targets)
        torch.testing.assert_close(out[name], want)


def test_plan_bad_input():
    rig = load_rig("articulated_10cam")
    graph = build_context_graph(rig, ContextConfig())
    with pytest.raises(ValueError, match="'batch_size' must be an int >= 1"):
        graph.plan({"t": (Kind.TEMPORAL,)}, 0)
    plan = graph.plan({"t": (Kind.TEMPORAL,)}, 2)
    with pytest.raises(ValueError, match="plan's batch size"):
        plan.select(_rows(graph, 3))


def test_docstring_example_runs():
    finder = doctest.DocTestFinder()
    runner = doctest.DocTestRunner()
    for t in finder.find(C.ContextPlan, "ContextPlan", globs={}):
        runner.run(t)
    assert runner.failures == 0 and runner.tries > 0
