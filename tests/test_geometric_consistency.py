"""articu::depth_consistency (SDC) and articu::normal_consistency (SNC / PNC) against the
whole-image grid_sample reference, exact planar scenes, gradcheck, degenerate and bad input,
determinism."""
import math

import pytest
import torch

import articu_ops
from articu_ops import reference
from geometry_cases import rotation
from photometric_cases import ring_scene, smooth_field

OPTIONS = {
    "min+mean": dict(mvrc=False),
    "mvrc": dict(mvrc=True),
    "masks": dict(mvrc=True, with_masks=True),
    "visibility": dict(mvrc=True, with_masks=True, visibility=True),   # depth only
}
# The source-visibility options are the depth kind's.
CASES = [(k, o) for k in ("depth", "normal") for o in OPTIONS if not (k == "normal" and "visibility" in o)]
VISIBILITY = dict(occluded_rel=0.05, seen_through_rel=0.3)


def consistency_scene(kind, n_cams=4, H=10, W=14, seed=0, dtype=torch.float64, device="cpu", grad=True,
                      visibility=False, **opts):
    """The photometric ring scene with depth and normal maps for every pool image: the
    targets' depth at t, smooth random depths for the other slots; ``visibility`` (depth): a
    random taps mask and the occluded / seen-through bounds of VISIBILITY."""
    args = ring_scene(n_cams=n_cams, H=H, W=W, seed=seed, automask=False, **opts)
    g = torch.Generator().manual_seed(seed + 100)
    M = args["source_images"].shape[0]
    pool_depth = smooth_field(M, 1, H, W, g, 2.0, 60.0)
    pool_depth[n_cams:2 * n_cams] = args["target_depth"]
    K_inv = args["K_tgt_inv"][:1].expand(M, 3, 3)  # one camera model on the ring
    out = dict(contexts=args["contexts"], src_T_tgt=args["src_T_tgt"], K_src=args["K_src"],
               K_tgt_inv=args["K_tgt_inv"], groups=args["groups"], target_depth=args["target_depth"])
    if "target_mask" in args:
        out["target_mask"], out["source_mask"] = args["target_mask"], args["source_mask"]
    if kind == "depth":
        out["source_depth"] = pool_depth
        out["mvrc"] = args["mvrc"]
        if visibility:
            out["taps_mask"] = torch.rand(M, 1, H, W, generator=g) > 0.1
    else:
        out["source_normals"] = reference.depth_to_normals(pool_depth, K_inv)
        out["target_normals"] = reference.depth_to_normals(args["target_depth"], K_inv[:n_cams])
        out["mvrc"] = args["mvrc"]
    for k, v in out.items():
        v = v.to(device)
        if v.is_floating_point():
            v = v.to(dtype)
        if grad and k in ("target_depth", "src_T_tgt", "source_depth", "source_normals", "target_normals"):
            v = v.clone().requires_grad_()
        out[k] = v
    return {**out, **(VISIBILITY if visibility and kind == "depth" else {})}


def run(kind, fn_module, args):
    fn = getattr(fn_module, f"{kind}_consistency")
    return fn(**args)


DIFF = {"depth": ("target_depth", "source_depth", "src_T_tgt"),
        "normal": ("target_depth", "target_normals", "source_normals", "src_T_tgt")}


def grads(kind, fn_module, args, weights):
    loss = run(kind, fn_module, args)[0]
    return torch.autograd.grad((loss * weights).sum(), [args[k] for k in DIFF[kind]])


@pytest.mark.parametrize("kind,option", CASES)
def test_matches_reference_float64(device, kind, option):
    args = consistency_scene(kind, device=device, **OPTIONS[option])
    got, want = run(kind, articu_ops, args), run(kind, reference, args)
    assert got[1].any() and (got[0] > 0).any()
    torch.testing.assert_close(got[0], want[0], atol=1e-11, rtol=1e-12)
    assert torch.equal(got[1], want[1]) and torch.equal(got[2], want[2])
    w = torch.randn_like(got[0])
    for name, a, b in zip(DIFF[kind], grads(kind, articu_ops, args, w), grads(kind, reference, args, w)):
        assert b.abs().sum() > 0, name
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-8, msg=lambda m: f"{name}: {m}")


@pytest.mark.parametrize("kind,option", CASES)
def test_gradcheck(device, kind, option):
    scenes = [consistency_scene(kind, n_cams=3, H=5, W=7, seed=s, device=device, grad=False, **OPTIONS[option])
              for s in (0, 1)]
    # Several rigs in one call: offset the second scene's rows.
    a, b = scenes
    n, m, c, g = (a["target_depth"].shape[0], a["source_depth" if kind == "depth" else "source_normals"].shape[0],
                  a["contexts"].shape[0], a["groups"].shape[0])
    args = {}
    for k in a:
        if not torch.is_tensor(a[k]):
            args[k] = a[k]
        elif k == "contexts":
            args[k] = torch.cat([a[k], b[k] + torch.tensor([n, m, g], device=device)])
        elif k == "mvrc":
            args[k] = torch.cat([a[k], b[k] + torch.tensor([c, c, g], device=device)])
        else:
            args[k] = torch.cat([a[k], b[k]])
    names = DIFF[kind]

    def fn(*xs):
        return run(kind, articu_ops, {**args, **dict(zip(names, xs))})[0]

    inputs = tuple(args[k].clone().requires_grad_() for k in names)
    assert fn(*inputs).ne(0).any()
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)


def test_float32_matches_reference(device):
    for kind in ("depth", "normal"):
        args = consistency_scene(kind, n_cams=6, H=40, W=56, seed=3, dtype=torch.float32, device=device)
        got, want = run(kind, articu_ops, args), run(kind, reference, args)
        both = got[1] & want[1]
        assert both.float().mean() > 0.2 and (got[1] ^ want[1]).float().mean() < 1e-3
        torch.testing.assert_close(got[0][both], want[0][both], atol=2e-4 if kind == "depth" else 2e-5, rtol=1e-4)


# ---- exact planar scenes ----------------------------------------------------------

def plane_cameras(H=24, W=32, dtype=torch.float64):
    """Two 100 deg cameras 0.6 m apart, the second yawed 20 deg and pitched 5 deg."""
    f = (W / 2) / math.tan(math.radians(50))
    K = torch.tensor([[f, 0, (W - 1) / 2 + 0.3], [0, f, (H - 1) / 2 + 0.2], [0, 0, 1]], dtype=dtype)
    src_T_tgt = torch.eye(4, dtype=dtype)
    src_T_tgt[:3, :3] = rotation(torch.tensor([[0.09, math.radians(20), 0.02]], dtype=dtype))[0]
    src_T_tgt[:3, 3] = torch.tensor([-0.6, 0.05, 0.1], dtype=dtype)
    return K, src_T_tgt


def plane_depth(K, cam_T_world, normal, offset, H, W):
    """z-depth of the plane {X: normal . X = offset} (world frame) seen by a camera."""
    rays = torch.einsum("ij,jhw->ihw", torch.linalg.inv(K), reference.pixel_grid(H, W, K.dtype, K.device))
    world_T_cam = torch.linalg.inv(cam_T_world)
    R, c = world_T_cam[:3, :3], world_T_cam[:3, 3]
    dirs = torch.einsum("ij,jhw->ihw", R, rays)                        # ray directions (z = 1 in the camera)
    s = (offset - normal @ c) / torch.einsum("i,ihw->hw", normal, dirs)
    return s[None, None]                                               # z-depth = s (rays have z = 1)


def two_view_plane(normal, offset, H=24, W=32):
    K, src_T_tgt = plane_cameras(H, W)
    world_T_tgt = torch.eye(4, dtype=torch.float64)
    d_tgt = plane_depth(K, torch.eye(4, dtype=torch.float64), normal, offset, H, W)
    d_src = plane_depth(K, src_T_tgt @ torch.linalg.inv(world_T_tgt), normal, offset, H, W)
    rows = dict(contexts=torch.tensor([[0, 0, 0]]), src_T_tgt=src_T_tgt[None], K_src=K[None],
                K_tgt_inv=torch.linalg.inv(K)[None], groups=torch.tensor([[0, 0, 0]]))
    return K, d_tgt, d_src, rows


def test_visibility_options_mask_what_they_say(device):
    """Each option alone only removes candidates: a group pixel it changes loses validity or
    moves to a larger loss (another candidate wins the min); the bounds leave the MVRC groups."""
    args = consistency_scene("depth", device=device, grad=False, mvrc=True, with_masks=True, visibility=True)
    plain = {k: v for k, v in args.items() if k not in ("taps_mask", "occluded_rel", "seen_through_rel")}
    base = articu_ops.depth_consistency(**plain)
    mvrc_groups = args["mvrc"][:, 2].unique()
    for extra in (dict(occluded_rel=0.05), dict(seen_through_rel=0.3), dict(taps_mask=args["taps_mask"])):
        got = articu_ops.depth_consistency(**plain, **extra)
        dropped = base[1] & ~got[1]
        assert dropped.any(), extra.keys()
        assert not (got[1] & ~base[1]).any()
        both = got[1] & base[1]
        assert (got[0][both] >= base[0][both]).all()
        if "taps_mask" not in extra:   # the bounds are against the target; a taps mask holds for every sample
            assert torch.equal(got[1][mvrc_groups], base[1][mvrc_groups])
            torch.testing.assert_close(got[0][mvrc_groups], base[0][mvrc_groups], atol=0, rtol=0)
    with pytest.raises(RuntimeError, match="argument 'occluded_rel' must be a finite number >= 0"):
        articu_ops.depth_consistency(**plain, occluded_rel=-0.1)
    with pytest.raises(RuntimeError, match="argument 'seen_through_rel' must be a finite number >= 0"):
        articu_ops.depth_consistency(**plain, seen_through_rel=float("inf"))
    with pytest.raises(RuntimeError, match="'taps_mask'"):
        articu_ops.depth_consistency(**plain, taps_mask=args["taps_mask"][1:])


def test_visibility_equals_source_occlusion_masking(device):
    """The op's own visibility tests give what the separate pass of
    pointwise.source_occlusion (a second warp) removes, row by row: one group per row."""
    from articu_ops import pointwise
    args = consistency_scene("depth", H=30, W=42, device=device, grad=False, mvrc=False)
    C = args["contexts"].shape[0]
    one_row = dict(args, contexts=torch.cat([args["contexts"][:, :2], torch.arange(C, device=device)[:, None]], 1),
                   groups=torch.zeros(C, 3, dtype=torch.int64, device=device))
    loss, valid, _ = articu_ops.depth_consistency(**one_row)
    occ = pointwise.source_occlusion(args["target_depth"], args["source_depth"], args["contexts"], args["src_T_tgt"],
                                     args["K_src"], args["K_tgt_inv"], rel=0.05, far_rel=0.3, edge=0.3)
    edges = pointwise.source_depth_edges(args["source_depth"], 0.3)
    got, got_valid, _ = articu_ops.depth_consistency(**one_row, taps_mask=~edges, occluded_rel=0.05,
                                                     seen_through_rel=0.3)
    want_valid = valid & ~occ
    assert (valid & occ).any() and want_valid.any()
    assert torch.equal(got_valid, want_valid)
    torch.testing.assert_close(got[got_valid], loss[got_valid], atol=0, rtol=0)


def test_sdc_zero_on_true_plane_and_positive_when_perturbed():
    # A plane fronto-parallel to the target at 7 m: its target-frame z is 7 everywhere,
    # so the bilinear sample of the lifted source depth is exact.
    K, d_tgt, d_src, rows = two_view_plane(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), 7.0)
    loss, valid, _ = articu_ops.depth_consistency(d_tgt, d_src, **rows)
    assert valid.float().mean() > 0.3
    assert loss[valid].abs().max() < 1e-9
    wrong_depth = articu_ops.depth_consistency(d_tgt * 1.05, d_src, **rows)
    assert wrong_depth[0][wrong_depth[1]].mean() > 0.2
    bad_pose = rows["src_T_tgt"].clone()
    bad_pose[0, 0, 3] += 0.3
    wrong_pose = articu_ops.depth_consistency(d_tgt, d_src, **{**rows, "src_T_tgt": bad_pose})
    assert wrong_pose[0][wrong_pose[1]].mean() > 0.05


def test_snc_zero_on_true_plane_and_positive_when_perturbed():
    # An oblique plane: normals are constant in each camera, so sampling is exact and the
    # rotation compensation must map one onto the other.
    normal = torch.tensor([0.3, -0.8, 0.5], dtype=torch.float64)
    K, d_tgt, d_src, rows = two_view_plane(normal / normal.norm(), 4.0)
    K_inv = torch.linalg.inv(K)[None]
    n_tgt, n_src = articu_ops.depth_to_normals(d_tgt, K_inv), articu_ops.depth_to_normals(d_src, K_inv)
    empty = torch.zeros(0, 3, dtype=torch.int64)
    loss, valid, _ = articu_ops.normal_consistency(n_tgt, d_tgt, n_src, mvrc=empty, **rows)
    assert valid.float().mean() > 0.3
    assert loss[valid].abs().max() < 1e-9
    bad_pose = rows["src_T_tgt"].clone()
    bad_pose[0, :3, :3] = rotation(torch.tensor([[0.0, math.radians(5), 0.0]], dtype=torch.float64))[0] @ bad_pose[0, :3, :3]
    wrong = articu_ops.normal_consistency(n_tgt, d_tgt, n_src, mvrc=empty, **{**rows, "src_T_tgt": bad_pose})
    assert wrong[0][wrong[1]].mean() > 1e-3   # 1 - cos(5 deg) = 3.8e-3
    H, W = d_tgt.shape[-2:]
    bumpy = d_tgt * (1 + 0.05 * torch.sin(torch.arange(W, dtype=torch.float64) / 2))
    n_bumpy = articu_ops.depth_to_normals(bumpy, K_inv)
    wrong = articu_ops.normal_consistency(n_bumpy, bumpy, n_src, mvrc=empty, **rows)
    assert wrong[0][wrong[1]].mean() > 1e-3


# ---- degenerate and bad input ------------------------------------------------------

@pytest.mark.parametrize("kind", ["depth", "normal"])
def test_degenerate_inputs_give_finite_values_and_gradients(device, kind):
    args = consistency_scene(kind, device=device, grad=False)
    field = "source_depth" if kind == "depth" else "source_normals"
    d = args["target_depth"].clone()
    d[0, 0, :3] = 0.0
    d[0, 0, 3:5] = float("nan")
    d[1, 0, :2] = float("inf")
    d[2] = -d[2]                                    # behind every camera
    src = args[field].clone()
    src[:, :, :2] = float("nan")
    far = args["src_T_tgt"].clone()
    far[::2, 0, 3] += 1e4                           # half the rows see nothing
    variants = [dict(target_depth=d), {field: src}, dict(src_T_tgt=far),
                dict(target_depth=torch.full_like(d, float("nan")))]
    if kind == "normal":
        tn = args["target_normals"].clone()
        tn[0] = 0.0
        tn[1, :, :2] = float("nan")
        variants.append(dict(target_normals=tn))
    for v in variants:
        a = {**args, **v}
        leaves = {k: a[k].clone().requires_grad_() for k in DIFF[kind]}
        a = {**a, **leaves}
        loss, valid, _ = run(kind, articu_ops, a)
        assert torch.isfinite(loss).all()
        grads_ = torch.autograd.grad(loss.sum(), list(leaves.values()), allow_unused=True)
        for gr in grads_:
            assert gr is None or torch.isfinite(gr).all()


@pytest.mark.parametrize("kind", ["depth", "normal"])
def test_bad_input_errors(kind):
    args = consistency_scene(kind, grad=False)
    field = "source_depth" if kind == "depth" else "source_normals"
    with pytest.raises(RuntimeError, match="groups\\[0, 1\\] \\(automask\\) must be 0"):
        run(kind, articu_ops, {**args, "groups": args["groups"].clone().index_fill_(1, torch.tensor([1]), 1)})
    with pytest.raises(RuntimeError, match=f"argument '{field}' must have shape"):
        run(kind, articu_ops, {**args, field: args[field][:, :1].expand(-1, 2, -1, -1).contiguous()})
    with pytest.raises(RuntimeError, match="argument 'src_T_tgt' must have shape \\(C, 4, 4\\)"):
        run(kind, articu_ops, {**args, "src_T_tgt": args["src_T_tgt"][1:]})
    with pytest.raises(RuntimeError, match="contexts\\[0, 1\\] \\(source\\) must be in"):
        bad = args["contexts"].clone()
        bad[0, 1] = 10**6
        run(kind, articu_ops, {**args, "contexts": bad})
    with pytest.raises(RuntimeError, match="argument 'target_depth' must be float32 or float64"):
        run(kind, articu_ops, {**args, "target_depth": args["target_depth"].half()})
    with pytest.raises(RuntimeError, match="intrinsics are data"):
        run(kind, articu_ops, {**args, "K_src": args["K_src"].clone().requires_grad_()})
    if kind == "normal":
        with pytest.raises(RuntimeError, match="argument 'target_normals' must have shape \\(N, 3, H, W\\)"):
            run(kind, articu_ops, {**args, "target_normals": args["target_normals"][:2]})


# ---- determinism, opcheck, compile ---------------------------------------------------

@pytest.mark.parametrize("kind", ["depth", "normal"])
def test_gradients_bitwise_reproducible(device, kind):
    args = consistency_scene(kind, n_cams=6, H=32, W=40, seed=5, dtype=torch.float32, device=device, mvrc=True)
    args["deterministic"] = True
    w = torch.randn(args["groups"].shape[0], 1, 32, 40, device=device)
    first = grads(kind, articu_ops, args, w)
    for _ in range(2):
        for a, b in zip(first, grads(kind, articu_ops, args, w)):
            assert torch.equal(a, b)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("kind", ["depth", "normal"])
def test_cuda_float_atomics_path_agrees(kind):
    args = consistency_scene(kind, n_cams=6, H=32, W=40, seed=5, device="cuda", mvrc=True)
    w = torch.randn(args["groups"].shape[0], 1, 32, 40, device="cuda", dtype=torch.float64)
    det = grads(kind, articu_ops, {**args, "deterministic": True}, w)
    fast = grads(kind, articu_ops, args, w)
    was = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)   # takes the fixed-point path by itself (not a context manager)
    try:
        forced = grads(kind, articu_ops, args, w)
    finally:
        torch.use_deterministic_algorithms(was)
    for a, b in zip(det, forced):
        assert torch.equal(a, b)
    for a, b in zip(det, fast):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-9)


@pytest.mark.parametrize("kind", ["depth", "normal"])
def test_opcheck(device, kind):
    args = consistency_scene(kind, n_cams=3, H=6, W=8, device=device, mvrc=True)
    field = "source_depth" if kind == "depth" else "source_normals"
    rows = (args["contexts"], args["src_T_tgt"], args["K_src"], args["K_tgt_inv"], args["mvrc"], args["groups"])
    if kind == "depth":
        torch.library.opcheck(torch.ops.articu.depth_consistency.default, (args["target_depth"], args[field], *rows))
        visible = consistency_scene(kind, n_cams=3, H=6, W=8, device=device, mvrc=True, visibility=True)
        torch.library.opcheck(torch.ops.articu.depth_consistency.default, (args["target_depth"], args[field], *rows),
                              dict(taps_mask=visible["taps_mask"], **VISIBILITY))
    else:
        torch.library.opcheck(torch.ops.articu.normal_consistency.default,
                              (args["target_normals"], args["target_depth"], args[field], *rows))


def test_compile_fullgraph():
    args = consistency_scene("normal", n_cams=3, H=6, W=8, grad=False, mvrc=True)

    def objective(a):
        loss, valid, _ = articu_ops.normal_consistency(**a)
        return articu_ops.masked_mean(loss, valid)

    compiled = torch.compile(objective, fullgraph=True, backend="aot_eager")
    torch.testing.assert_close(compiled(args), objective(args))


def test_depth_interpolation_normal_reprojection_zero_on_plane_positive_when_bumpy():
    from articu_ops import pointwise
    K, d_tgt, d_src, rows = two_view_plane(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), 7.0)
    args = dict(contexts=rows["contexts"], src_T_tgt=rows["src_T_tgt"], K_src=rows["K_src"], K_tgt_inv=rows["K_tgt_inv"])
    z, valid = pointwise.reprojected_depth(d_tgt, d_src, **args)
    assert valid.float().mean() > 0.3 and (z[valid] - 7.0).abs().max() < 1e-9
    # The prior: the same plane at an unknown scale (pseudo depth): removed by the median scale.
    loss, valid = pointwise.depth_interpolation_normal_consistency(d_tgt, d_src, 0.3 * d_tgt, 0.3 * d_src, **args)
    assert valid.float().mean() > 0.3 and loss[valid].abs().max() < 1e-9
    W = d_src.shape[-1]
    bumpy = (d_src * (1 + 0.05 * torch.sin(torch.arange(W, dtype=torch.float64) / 2))).requires_grad_()
    loss, valid = pointwise.depth_interpolation_normal_consistency(d_tgt, bumpy, 0.3 * d_tgt, 0.3 * d_src, **args)
    assert loss[valid].mean() > 1e-3
    (g,) = torch.autograd.grad(loss.sum(), bumpy)
    assert torch.isfinite(g).all() and g.abs().sum() > 0


def test_normal_consistency_of_non_unit_target_normals_stays_in_range():
    """Target normals of other lengths give the loss of their directions (in [0, 1]), not 1 - |a.b| < 0."""
    args = consistency_scene("normal")
    unit = articu_ops.normal_consistency(**args)
    longer = dict(args, target_normals=3.0 * args["target_normals"])
    got = articu_ops.normal_consistency(**longer)
    torch.testing.assert_close(got[0], unit[0], rtol=1e-5, atol=1e-6)
    assert torch.equal(got[1], unit[1])
    assert float(got[0].min()) >= 0 and float(got[0].max()) <= 1
    ref = reference.normal_consistency(**{k: v for k, v in longer.items() if k not in ("deterministic", "plan")})
    torch.testing.assert_close(got[0], ref[0], rtol=1e-5, atol=1e-6)


# ---- SDC and SNC in one pass (articu::spatial_consistency) ---------------------------

PAIR_DIFF = ("target_depth", "source_depth", "target_normals", "source_normals", "src_T_tgt")


def pair_scene(seed=0, visibility=False, grad=True, device="cpu", dtype=torch.float64, **opts):
    """The depth scene with the normal scene's maps of the same rows (one target depth)."""
    depth = consistency_scene("depth", seed=seed, visibility=visibility, grad=False, device=device, dtype=dtype, **opts)
    normal = consistency_scene("normal", seed=seed, grad=False, device=device, dtype=dtype, **opts)
    args = {**depth, "target_normals": normal["target_normals"], "source_normals": normal["source_normals"]}
    if grad:
        args.update({k: args[k].clone().requires_grad_() for k in PAIR_DIFF})
    return args


def _apart(fn_module, a):
    """Both fields by their own ops (or references), the pair op's argument names."""
    common = {k: a[k] for k in ("contexts", "src_T_tgt", "K_src", "K_tgt_inv", "groups", "mvrc") if k in a}
    masks = {k: a[k] for k in ("target_mask", "source_mask") if k in a}
    visibility = {k: a[k] for k in ("taps_mask", "occluded_rel", "seen_through_rel") if k in a}
    extra = {k: a[k] for k in ("deterministic",) if k in a and fn_module is articu_ops}
    depth = fn_module.depth_consistency(a["target_depth"], a["source_depth"], **common, **masks, **visibility, **extra)
    normal = fn_module.normal_consistency(a["target_normals"], a["target_depth"], a["source_normals"], **common,
                                          **masks, **extra)
    return (*depth, *normal)


def _pair_grads(outputs, a, w_depth, w_normal):
    loss = (outputs[0] * w_depth).sum() + (outputs[3] * w_normal).sum()
    return torch.autograd.grad(loss, [a[k] for k in PAIR_DIFF])


@pytest.mark.parametrize("option", list(OPTIONS))
def test_spatial_consistency_equals_both_ops_and_references(device, option):
    args = pair_scene(device=device, **OPTIONS[option])
    fused = articu_ops.spatial_consistency(**args)
    apart, want = _apart(articu_ops, args), _apart(reference, args)
    assert fused.depth_valid.any() and fused.normal_valid.any() and (fused.normal_loss > 0).any()
    for got, own, ref in zip(fused, apart, want):
        assert torch.equal(got, own)            # the same arithmetic per field
        if got.is_floating_point():
            torch.testing.assert_close(got, ref, atol=1e-11, rtol=1e-12)
        else:
            assert torch.equal(got, ref)
    w_d, w_n = torch.randn_like(fused.depth_loss), torch.randn_like(fused.normal_loss)
    for name, a, b, c in zip(PAIR_DIFF, _pair_grads(fused, args, w_d, w_n), _pair_grads(apart, args, w_d, w_n),
                             _pair_grads(want, args, w_d, w_n)):
        assert c.abs().sum() > 0, name
        torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-11, msg=lambda m: f"{name} vs the two ops: {m}")
        torch.testing.assert_close(a, c, atol=1e-10, rtol=1e-8, msg=lambda m: f"{name} vs the references: {m}")


def test_spatial_consistency_float32_and_one_used_loss(device):
    args = pair_scene(device=device, dtype=torch.float32, mvrc=True, with_masks=True, visibility=True, seed=2)
    fused = articu_ops.spatial_consistency(**args)
    apart = _apart(articu_ops, args)
    for got, own in zip(fused, apart):
        assert torch.equal(got, own)
    # Only the depth loss used: the gradients are depth_consistency's, none reach the normals.
    w = torch.randn(fused.depth_loss.shape, generator=torch.Generator().manual_seed(0)).to(device)
    leaves = [args[k] for k in ("target_depth", "source_depth", "src_T_tgt")]
    got = torch.autograd.grad((fused.depth_loss * w).sum(), leaves + [args["target_normals"]], allow_unused=True)
    want = torch.autograd.grad((apart[0] * w).sum(), leaves)
    for a, b in zip(got, want):   # float32 sums of the pose gradient in another order
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
    assert got[3] is None or not got[3].any()


def test_spatial_consistency_gradcheck(device):
    scene = consistency_scene("depth", n_cams=3, H=5, W=7, seed=4, device=device, grad=False, mvrc=True,
                              with_masks=True, visibility=True)
    normal = consistency_scene("normal", n_cams=3, H=5, W=7, seed=4, device=device, grad=False, mvrc=True,
                               with_masks=True)
    args = {**scene, "target_normals": normal["target_normals"], "source_normals": normal["source_normals"]}
    out = articu_ops.spatial_consistency(**args)
    w_d, w_n = torch.randn_like(out.depth_loss), torch.randn_like(out.normal_loss)

    def fn(*xs):
        o = articu_ops.spatial_consistency(**{**args, **dict(zip(PAIR_DIFF, xs))})
        return (o.depth_loss * w_d).sum() + (o.normal_loss * w_n).sum()

    inputs = tuple(args[k].clone().requires_grad_() for k in PAIR_DIFF)
    assert fn(*inputs).ne(0)
    # On CUDA the backward adds with atomics (the MVRC pass onto the first pass's sums): the order, and so the last
    # bits, differ between two backward calls; gradcheck's reentrancy check needs that tolerance.
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-4, nondet_tol=1e-12)


def test_spatial_consistency_deterministic_and_degenerate(device):
    args = {**pair_scene(device=device, dtype=torch.float32, mvrc=True, seed=5), "deterministic": True}
    out = articu_ops.spatial_consistency(**args)
    w_d, w_n = torch.randn_like(out.depth_loss), torch.randn_like(out.normal_loss)
    first = _pair_grads(articu_ops.spatial_consistency(**args), args, w_d, w_n)
    for a, b in zip(first, _pair_grads(articu_ops.spatial_consistency(**args), args, w_d, w_n)):
        assert torch.equal(a, b)
    d = args["target_depth"].detach().clone()
    d[0, 0, :3] = 0.0
    d[0, 0, 3:5] = float("nan")
    d[2] = -d[2]                                    # behind every camera
    n = args["source_normals"].detach().clone()
    n[:, :, :2] = float("nan")
    bad = {**args, "target_depth": d.requires_grad_(), "source_normals": n.requires_grad_()}
    out = articu_ops.spatial_consistency(**bad)
    assert torch.isfinite(out.depth_loss).all() and torch.isfinite(out.normal_loss).all()
    for g in _pair_grads(out, bad, w_d, w_n):
        assert torch.isfinite(g).all()


def test_spatial_consistency_bad_input_names_the_argument():
    args = pair_scene(grad=False)
    with pytest.raises(RuntimeError, match="articu::spatial_consistency: argument 'target_normals' must have shape"):
        articu_ops.spatial_consistency(**{**args, "target_normals": args["target_normals"][:2]})
    with pytest.raises(RuntimeError, match="articu::spatial_consistency: argument 'source_normals' must have shape"):
        articu_ops.spatial_consistency(**{**args, "source_normals": args["source_normals"][:, :1]})
    with pytest.raises(RuntimeError, match="articu::spatial_consistency: argument 'occluded_rel' must be"):
        articu_ops.spatial_consistency(**{**args, "occluded_rel": -1.0})
    with pytest.raises(RuntimeError, match="intrinsics are data"):
        articu_ops.spatial_consistency(**{**args, "K_src": args["K_src"].clone().requires_grad_()})


def test_spatial_consistency_opcheck(device):
    args = pair_scene(device=device, mvrc=True, with_masks=True, visibility=True)
    rows = [args[k] for k in ("contexts", "src_T_tgt", "K_src", "K_tgt_inv", "mvrc", "groups")]
    torch.library.opcheck(
        torch.ops.articu.spatial_consistency.default,
        (args["target_depth"], args["source_depth"], args["target_normals"], args["source_normals"], *rows),
        dict(target_mask=args["target_mask"], source_mask=args["source_mask"], taps_mask=args["taps_mask"],
             **VISIBILITY))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_spatial_consistency_cuda_matches_cpu_and_atomics_agree():
    cpu = pair_scene(mvrc=True, with_masks=True, visibility=True, seed=6)
    gpu = {k: (v.detach().cuda().requires_grad_(v.requires_grad) if torch.is_tensor(v) else v) for k, v in cpu.items()}
    a, b = articu_ops.spatial_consistency(**cpu), articu_ops.spatial_consistency(**gpu)
    for x, y in zip(a, b):
        torch.testing.assert_close(y.cpu(), x, atol=1e-12, rtol=1e-12)
    w_d, w_n = torch.randn_like(a.depth_loss), torch.randn_like(a.normal_loss)
    want = _pair_grads(a, cpu, w_d, w_n)
    fast = _pair_grads(b, gpu, w_d.cuda(), w_n.cuda())
    det_args = {**gpu, "deterministic": True}
    det = _pair_grads(articu_ops.spatial_consistency(**det_args), det_args, w_d.cuda(), w_n.cuda())
    for name, x, y, z in zip(PAIR_DIFF, want, fast, det):
        torch.testing.assert_close(y.cpu(), x, atol=1e-10, rtol=1e-9, msg=lambda m: f"{name} atomics: {m}")
        torch.testing.assert_close(z.cpu(), x, atol=1e-10, rtol=1e-9, msg=lambda m: f"{name} fixed point: {m}")
