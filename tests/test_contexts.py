"""Context graph and context rows: the paper's table, layout, and transforms checked
against world-pose ground truth (never against the composition formulas)."""
import math

import pytest
import torch

import articu_ops
from articu_ops.contexts import ContextConfig, Kind, build_context_graph
from articu_ops.poses import body_poses
from articu_ops.rig import load_rig
from rig_cases import random_pose, random_rig, truth_from_world, world_trajectory

PAPER_TABLE = {  # ArticuSurDepth, Table I: camera pairs of the cross-vehicle spatial contexts
    0: {("C8", "C2"), ("C7", "C3")},
    1: {("C9", "C2"), ("C6", "C3"), ("C8", "C1"), ("C7", "C4")},
    2: {("C5", "C2"), ("C5", "C3"), ("C9", "C1"), ("C6", "C4"), ("C8", "C0"), ("C7", "C0")},
}


def _pairs(table):
    return frozenset(frozenset(p) for p in table)


@pytest.fixture(scope="module")
def articulated():
    return load_rig("articulated_10cam")


def test_default_rig_reproduces_the_paper_table(articulated):
    g = build_context_graph(articulated)
    for k, table in PAPER_TABLE.items():
        assert g.pairs(Kind.CV_SPATIAL, k) == _pairs(table), f"type {k}"
        assert g.pairs(Kind.CV_SPATIAL_TEMPORAL, k) == _pairs(table), f"type {k}"
    assert g.pairs(Kind.CV_SPATIAL) == _pairs(set().union(*PAPER_TABLE.values()))
    # Paper, Fig. 2 / 4: C5's within-vehicle neighbours are C9 (left) and C6 (right).
    wv = g.pairs(Kind.WV_SPATIAL)
    assert {p for p in wv if "C5" in p} == {frozenset(("C5", "C9")), frozenset(("C5", "C6"))}
    assert all(len({articulated.cameras[articulated.camera_index(n)].body for n in p}) == 1 for p in wv)


def test_each_pair_is_used_in_both_directions(articulated):
    g = build_context_graph(articulated)
    spatial = {(e.target, e.source) for e in g.edges if e.kind in (Kind.WV_SPATIAL, Kind.CV_SPATIAL)}
    assert spatial == {(j, i) for i, j in spatial}
    assert len(spatial) == 2 * (10 + 12)


def test_one_body_car_has_no_cross_vehicle_contexts():
    car = load_rig("car_6cam")
    g = build_context_graph(car)
    kinds = {e.kind for e in g.edges}
    assert Kind.CV_SPATIAL not in kinds and Kind.CV_SPATIAL_TEMPORAL not in kinds
    assert len(g.pairs(Kind.WV_SPATIAL)) == 6  # a closed ring of six
    rows = g.compose(cam_motion=random_pose(torch.Generator().manual_seed(0), 2 * 2 * 6).reshape(2, 2, 6, 4, 4))
    assert rows.n_rows == 2 * (6 * 2 + 12 + 12 * 2)


@pytest.mark.parametrize("field,kinds", [
    ("temporal", {Kind.TEMPORAL}), ("wv_spatial", {Kind.WV_SPATIAL}),
    ("wv_spatial_temporal", {Kind.WV_SPATIAL_TEMPORAL}),
    ("cv_spatial", {Kind.CV_SPATIAL}), ("cv_spatial_temporal", {Kind.CV_SPATIAL_TEMPORAL}),
])
def test_every_kind_switches_off_alone(articulated, field, kinds):
    full = build_context_graph(articulated)
    off = build_context_graph(articulated, ContextConfig(**{field: () if field.startswith("cv") else False}))
    key = lambda e: (e.target, e.source, e.tau, e.kind, e.cv_type)  # noqa: E731
    assert {key(e) for e in off.edges} == {key(e) for e in full.edges if e.kind not in kinds}


def test_cross_vehicle_types_select_pairs(articulated):
    g = build_context_graph(articulated, ContextConfig(cv_spatial=(1,), cv_spatial_temporal=(0, 2)))
    assert g.pairs(Kind.CV_SPATIAL) == _pairs(PAPER_TABLE[1])
    assert g.pairs(Kind.CV_SPATIAL_TEMPORAL) == _pairs(PAPER_TABLE[0] | PAPER_TABLE[2])
    none = build_context_graph(articulated, ContextConfig(mvrc=False))
    assert none.mvrc == []


def _compose_random(rig, B, taus=(-1, 1), seed=0, config=None):
    cfg = config or ContextConfig(taus=taus)
    g = build_context_graph(rig, cfg)
    W_T_body, _ = world_trajectory(rig, B, g.slots, seed=seed)
    motion, ref_T_body, W_T_cam = truth_from_world(rig, W_T_body, g.slots, cfg.taus)
    K = torch.stack([rig.K()] * B) * (1 + 0.01 * torch.arange(B, dtype=torch.float64))[:, None, None, None]
    K[:, :, 2, 2] = 1
    return g, g.compose(body_motion=motion, ref_T_body=ref_T_body, K=K), W_T_cam, K


@pytest.mark.parametrize("seed", range(6))
def test_rows_match_world_pose_ground_truth_on_random_rigs(seed):
    rig = random_rig(seed)
    B = 3
    taus = (-1, 1) if seed % 2 else (-2, -1, 1)
    g, rows, W_T_cam, K = _compose_random(rig, B, taus, seed)
    n, S = rig.n_cams, g.n_slots
    t_slot = g.slots.index(0)
    for r in range(rows.n_rows):
        b, cam_t = divmod(int(rows.target[r]), n)
        b2, rest = divmod(int(rows.source[r]), S * n)
        slot, cam_s = divmod(rest, n)
        assert b2 == b and g.slots[slot] == int(rows.tau[r])
        want = torch.linalg.inv(W_T_cam[b, slot, cam_s]) @ W_T_cam[b, t_slot, cam_t]
        torch.testing.assert_close(rows.src_T_tgt[r], want, atol=1e-10, rtol=1e-10)
        torch.testing.assert_close(rows.K_src[r], K[b, cam_s])
        torch.testing.assert_close(rows.K_tgt_inv[r] @ K[b, cam_t], torch.eye(3, dtype=torch.float64))
        # The kind follows from who is who: same camera / same body / other body, and time.
        same_body = rig.cameras[cam_t].body == rig.cameras[cam_s].body
        kind = Kind(int(rows.kind[r]))
        if cam_t == cam_s:
            assert kind == Kind.TEMPORAL and int(rows.tau[r]) != 0
        elif int(rows.tau[r]) == 0:
            assert kind == (Kind.WV_SPATIAL if same_body else Kind.CV_SPATIAL)
        else:
            assert kind == (Kind.WV_SPATIAL_TEMPORAL if same_body else Kind.CV_SPATIAL_TEMPORAL)


def test_groups_and_mvrc_rows_are_consistent(articulated):
    g, rows, _, _ = _compose_random(articulated, B=2)
    for grp in range(rows.n_groups):
        members = (rows.group == grp).nonzero()[:, 0]
        assert len(members) >= 1
        assert (rows.target[members] == rows.group_target[grp]).all()
        assert (rows.kind[members] == rows.group_kind[grp]).all()
        assert (rows.cv_type[members] == rows.group_cv_type[grp]).all()
        kind = Kind(int(rows.group_kind[grp]))
        if kind in (Kind.WV_SPATIAL, Kind.CV_SPATIAL):
            assert len(members) == 1
        else:  # min over tau: one row per source time, same source camera
            assert sorted(rows.tau[members].tolist()) == [-1, 1]
            assert len({int(s) % articulated.n_cams for s in rows.source[members]}) == 1
    a, b = rows.mvrc_a, rows.mvrc_b
    assert len(a) == 2 * 2 * (20 + 24)
    assert (rows.tau[a] == 0).all() and (rows.tau[b] != 0).all()
    assert set(rows.kind[a].tolist()) == {int(Kind.WV_SPATIAL), int(Kind.CV_SPATIAL)}
    assert set(rows.kind[b].tolist()) == {int(Kind.WV_SPATIAL_TEMPORAL), int(Kind.CV_SPATIAL_TEMPORAL)}
    n = articulated.n_cams
    assert (rows.target[a] == rows.target[b]).all() and (rows.source[a] % n == rows.source[b] % n).all()
    for grp in rows.mvrc_group.unique():
        m = rows.mvrc_group == grp
        assert len(set(rows.mvrc_a[m].tolist())) == 1 and sorted(rows.tau[rows.mvrc_b[m]].tolist()) == [-1, 1]


def test_pool_layout_matches_the_documented_reshape(articulated):
    g, rows, _, _ = _compose_random(articulated, B=3)
    B, S, n = 3, g.n_slots, articulated.n_cams
    # Images stacked (B, slots, cams) carry their own (rig, slot, cam) in their pixels.
    tag = torch.arange(B * S * n, dtype=torch.float64).reshape(B, S, n)
    pool = tag[..., None, None, None].expand(B, S, n, 1, 2, 2).reshape(B * S * n, 1, 2, 2)
    targets = tag[:, g.slots.index(0)][..., None, None, None].expand(B, n, 1, 2, 2).reshape(B * n, 1, 2, 2)
    for r in range(rows.n_rows):
        b, cam = divmod(int(rows.target[r]), n)
        assert targets[rows.target[r], 0, 0, 0] == tag[b, g.slots.index(0), cam]
        want_slot = g.slots.index(int(rows.tau[r]))
        src = pool[rows.source[r], 0, 0, 0]
        assert int(src) // (S * n) == b and (int(src) % (S * n)) // n == want_slot
    assert rows.n_targets == B * n and rows.n_sources == B * S * n
    assert rows.target.dtype == rows.source.dtype == rows.group.dtype == torch.int64


def _cast(K, pix_dirs, W_T_cam, box_lo, box_hi):
    """Ray-cast the scene (ground z = 0 plus one box, world frame): z-depth per pixel, 0 on a miss."""
    R, o = W_T_cam[:3, :3], W_T_cam[:3, 3]
    d = torch.einsum("ij,jhw->ihw", R, torch.einsum("ij,jhw->ihw", torch.linalg.inv(K), pix_dirs))
    t_ground = torch.where(d[2] < -1e-9, -o[2] / d[2].clamp(max=-1e-9), torch.full_like(d[2], math.inf))
    inv = 1 / torch.where(d.abs() > 1e-12, d, torch.full_like(d, 1e-12))
    t0 = (box_lo[:, None, None] - o[:, None, None]) * inv
    t1 = (box_hi[:, None, None] - o[:, None, None]) * inv
    t_near = torch.minimum(t0, t1).amax(0)
    t_far = torch.maximum(t0, t1).amin(0)
    t_box = torch.where((t_near <= t_far) & (t_near > 0), t_near, torch.full_like(t_near, math.inf))
    t = torch.minimum(t_ground, t_box)
    return torch.where(torch.isfinite(t), t, torch.zeros_like(t))  # ray length per unit z == t (z of K^-1 p is 1)


@pytest.mark.parametrize("seed", [0, 1])
def test_true_depth_maps_to_the_same_world_point_through_every_context(articulated, seed):
    """Depth of a real scene seen by the target camera, warped with the rows by articu_ops.reproject,
    lifted in the source camera and taken to the world: the same point every time."""
    rig = articulated
    H, W = 18, 32
    g = build_context_graph(rig)
    B = 2
    # A driving-like trajectory: ~1 m forward per frame, articulation angle changing over time.
    yaw = torch.tensor([[0.0, 0.15, 0.3], [-0.2, -0.1, 0.05]], dtype=torch.float64)[:, :, None] * (1 + seed)
    ref_T_body = torch.stack([body_poses(rig, yaw[:, s]) for s in range(3)], 1)      # (B, 3, 2, 4, 4)
    W_T_ref = torch.eye(4, dtype=torch.float64).repeat(B, 3, 1, 1)
    for s in range(3):
        W_T_ref[:, s, 0, 3] = 1.0 * (s - 1)
        W_T_ref[:, s, 2, 3] = 2.0  # LiDAR height over the ground
    W_T_body = W_T_ref[:, :, None] @ ref_T_body
    motion, ref_t, W_T_cam = truth_from_world(rig, W_T_body, g.slots, (-1, 1))
    K = rig.intrinsics(H, W)
    rows = g.compose(body_motion=motion, ref_T_body=ref_t, K=K)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)])
    box_lo, box_hi = torch.tensor([4.0, -8.0, 0.0]), torch.tensor([9.0, -5.0, 3.0])
    n = rig.n_cams
    t_slot = g.slots.index(0)
    depth = torch.stack([_cast(K[c], pix, W_T_cam[b, t_slot, c], box_lo.double(), box_hi.double())
                         for b in range(B) for c in range(n)])[:, None]
    D = depth[rows.target]
    coords, z_src, valid = articu_ops.reproject(D, rows.K_tgt_inv, rows.src_T_tgt, rows.K_src, 1e-3)
    assert valid.sum() > 1000  # plenty of pixels land in their source images
    hom = torch.cat([coords, torch.ones_like(coords[..., :1])], -1)                       # (R, H, W, 3)
    X_src = z_src[:, 0, ..., None] * torch.einsum("rij,rhwj->rhwi", torch.linalg.inv(rows.K_src), hom)
    X_tgt = D[:, 0, ..., None] * torch.einsum("rij,jhw->rhwi", rows.K_tgt_inv, pix)
    b = rows.target // n
    slot = (rows.source // n) % g.n_slots
    W_src = W_T_cam[b, slot, rows.source % n]
    W_tgt = W_T_cam[b, t_slot, rows.target % n]
    world_src = torch.einsum("rij,rhwj->rhwi", W_src[:, :3, :3], X_src) + W_src[:, None, None, :3, 3]
    world_tgt = torch.einsum("rij,rhwj->rhwi", W_tgt[:, :3, :3], X_tgt) + W_tgt[:, None, None, :3, 3]
    m = valid[:, 0]
    torch.testing.assert_close(world_src[m], world_tgt[m], atol=1e-8, rtol=0)
    for kind in Kind:  # every context kind took part
        assert m[rows.kind == int(kind)].any(), kind


def test_compose_is_differentiable_in_the_poses(articulated):
    rig = random_rig(3, n_bodies=2, cams_per_body=2)
    g = build_context_graph(rig, ContextConfig(cv_spatial=(0, 1, 2), cv_spatial_temporal=(0, 1, 2)))
    W_T_body, _ = world_trajectory(rig, 1, g.slots, seed=1)
    motion, ref_t, _ = truth_from_world(rig, W_T_body, g.slots, (-1, 1))
    motion.requires_grad_(True)
    ref_t.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda m, r: g.compose(body_motion=m, ref_T_body=r).src_T_tgt,
                                    (motion, ref_t), eps=1e-6, atol=1e-6)


def test_compose_errors_name_the_argument(articulated):
    g = build_context_graph(articulated)
    eye = torch.eye(4, dtype=torch.float64)
    with pytest.raises(ValueError, match="'body_motion' must have shape \\(B, n_taus=2, n_bodies=2, 4, 4\\)"):
        g.compose(body_motion=eye.repeat(1, 2, 1, 1), ref_T_body=eye.repeat(1, 2, 1, 1))
    with pytest.raises(ValueError, match="cross-vehicle contexts are enabled: pass 'ref_T_body'"):
        g.compose(body_motion=eye.repeat(1, 2, 2, 1, 1))
    with pytest.raises(ValueError, match="pass 'body_motion'"):
        g.compose(ref_T_body=eye.repeat(1, 2, 1, 1))
    with pytest.raises(ValueError, match="'K' must have shape"):
        g.compose(body_motion=eye.repeat(1, 2, 2, 1, 1), ref_T_body=eye.repeat(1, 2, 1, 1), K=torch.eye(3).repeat(4, 3, 3))
    with pytest.raises(ValueError, match="taus must be distinct non-zero"):
        ContextConfig(taus=(0, 1))
    # Spatial-only graphs need no motion at all.
    sp = build_context_graph(articulated, ContextConfig(temporal=False, wv_spatial_temporal=False, cv_spatial_temporal=()))
    rows = sp.compose(ref_T_body=eye.repeat(1, 2, 1, 1))
    assert set(rows.kind.tolist()) == {int(Kind.WV_SPATIAL), int(Kind.CV_SPATIAL)}


def _cylinder_depth(E, K, H, W, radius):
    """z-depth (H, W) of camera E = body_T_cam on a vertical cylinder of `radius` around the body's z axis."""
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    d = torch.stack([u, v, torch.ones_like(u)], -1) @ torch.linalg.inv(K).T @ E[:3, :3].T   # rays, z_cam = 1
    o = E[:3, 3]
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = 2 * (o[0] * d[..., 0] + o[1] * d[..., 1])
    c = o[0] ** 2 + o[1] ** 2 - radius ** 2                                                  # < 0: inside
    return (-b + torch.sqrt(b * b - 4 * a * c)) / (2 * a)


@pytest.mark.parametrize("name", ["articulated_10cam", "car_6cam"])
def test_ring_neighbours_share_a_view_and_other_pairs_do_not(name):
    """Within-vehicle contexts only make sense between cameras that see the same scene: on a
    10 m cylinder around each body, every ring pair of the default rigs has valid pixels
    both ways (measured: 12-27% of 180x320, 100 deg cameras 72 deg apart), same-body pairs
    off the ring none (144 deg apart: their views cannot meet)."""
    rig = load_rig(name)
    H, W = 90, 160
    E, K = rig.E(), rig.intrinsics(H, W)
    ring = build_context_graph(rig).pairs(Kind.WV_SPATIAL)
    body = rig.cam_body().tolist()
    for i in range(rig.n_cams):
        depth = _cylinder_depth(E[i], K[i], H, W, 10.0)[None, None]
        for j in range(rig.n_cams):
            if j == i or body[j] != body[i]:
                continue
            src_T_tgt = torch.linalg.inv(E[j]) @ E[i]
            _, _, valid = articu_ops.reproject(depth, torch.linalg.inv(K[i])[None], src_T_tgt[None], K[j][None])
            frac = float(valid.double().mean())
            pair = frozenset((rig.cameras[i].name, rig.cameras[j].name))
            if pair in ring:
                assert frac > 0.05, (pair, frac)
            elif name == "articulated_10cam":
                assert frac == 0.0, (pair, frac)
