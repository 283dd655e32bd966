"""Pointwise geometric terms (articu_ops.pointwise): references, gradients, exact scenes."""
import math

import pytest
import torch

import articu_ops
from articu_ops import pointwise as pw
from articu_ops import reference
from articu_ops.rig import load_rig
from geometry_cases import intrinsics, plane_depth, smooth_depth


def unit(n):
    return n / n.norm(dim=1, keepdim=True)


def random_normals(N, H, W, dtype=torch.float64, device="cpu", seed=0):
    g = torch.Generator().manual_seed(seed)
    return unit(torch.randn(N, 3, H, W, generator=g, dtype=torch.float64)).to(dtype=dtype, device=device)


def random_map(N, C, H, W, dtype=torch.float64, device="cpu", seed=0, low=0.1, high=1.0):
    g = torch.Generator().manual_seed(seed)
    return (low + (high - low) * torch.rand(N, C, H, W, generator=g, dtype=torch.float64)).to(dtype=dtype, device=device)


def geometry(N=2, H=6, W=7, dtype=torch.float64, device="cpu", seed=0):
    depth = smooth_depth(N, H, W, dtype, device, seed=seed)
    K_inv = torch.linalg.inv(intrinsics(N, H, W, seed=seed)).to(dtype=dtype, device=device)
    return depth, K_inv


def monodepth2_smooth_loss(disp, img):
    """monodepth2's get_smooth_loss, from its published formula (batch mean)."""
    d = disp / (disp.mean(2, True).mean(3, True) + 1e-7)
    gx = (d[:, :, :, :-1] - d[:, :, :, 1:]).abs() * torch.exp(-(img[:, :, :, :-1] - img[:, :, :, 1:]).abs().mean(1, True))
    gy = (d[:, :, :-1, :] - d[:, :, 1:, :]).abs() * torch.exp(-(img[:, :, :-1, :] - img[:, :, 1:, :]).abs().mean(1, True))
    return gx.mean() + gy.mean()


# ---------------------------------------------------------------- every term, one table

def term_inputs(name, dtype=torch.float64, device="cpu", N=2, H=6, W=7):
    """(function, reference, args, indices of differentiable args) of each term."""
    depth, K_inv = geometry(N, H, W, dtype, device)
    if name == "pseudo_depth":
        return pw.pseudo_depth_from_prior, reference.pseudo_depth_from_prior, (random_map(N, 1, H, W, dtype, device),), (0,)
    if name == "target_nc":
        args = (random_normals(N, H, W, dtype, device, 1), random_normals(N, H, W, dtype, device, 2),
                random_map(N, 1, H, W, dtype, device, 3) > 0.3)
        return pw.target_normal_consistency, reference.target_normal_consistency, args, (0, 1)
    if name == "smoothness":
        args = (random_map(N, 1, H, W, dtype, device, 1), random_map(N, 3, H, W, dtype, device, 2, 0, 1))
        return pw.edge_aware_smoothness, reference.edge_aware_smoothness, args, (0,)
    if name == "dsc":
        args = (random_map(N, 1, H, W, dtype, device, 1), random_map(N, 1, H, W, dtype, device, 2))
        return pw.disparity_smoothness_consistency, reference.disparity_smoothness_consistency, args, (0,)
    if name == "prior_disp":
        disp = random_map(N, 1, H, W, dtype, device, 1)
        prior = 2 * disp + 0.3 + 0.1 * random_map(N, 1, H, W, dtype, device, 2)
        args = (disp, prior, random_map(N, 1, H, W, dtype, device, 3) > 0.2, 4)
        return pw.affine_invariant_disparity_loss, reference.affine_invariant_disparity_loss, args, (0,)
    if name == "ground_mask":
        return pw.ground_mask, reference.ground_mask, (random_normals(N, H, W, dtype, device, 1), depth, K_inv, 60.0), ()
    if name == "camera_height":
        normals = random_normals(N, H, W, dtype, device, 1)
        ground = random_map(N, 1, H, W, dtype, device, 2) > 0.3
        h_gt = torch.tensor([1.6, 1.4] * N, dtype=dtype, device=device)[:N]
        return pw.camera_height_loss, reference.camera_height_loss, (depth, K_inv, normals, ground, h_gt), (0, 1, 2, 4)
    raise KeyError(name)


TERMS = ["pseudo_depth", "target_nc", "smoothness", "dsc", "prior_disp", "ground_mask", "camera_height"]
DIFFERENTIABLE = [t for t in TERMS if t != "ground_mask"]


def float_outputs(out):
    out = out if isinstance(out, tuple) else (out,)
    return [o for o in out if o.dtype.is_floating_point]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("name", TERMS)
def test_matches_reference(device, name, dtype):
    fn, ref, args, grad_idx = term_inputs(name, dtype, device, N=3, H=9, W=11)
    results = []
    for impl in (fn, ref):
        a = [t.clone().requires_grad_(i in grad_idx) if isinstance(t, torch.Tensor) else t for i, t in enumerate(args)]
        out = impl(*a)
        outs = out if isinstance(out, tuple) else (out,)
        grads = ()
        if grad_idx:
            w = [torch.randn(o.shape, generator=torch.Generator().manual_seed(5), dtype=torch.float64).to(o)
                 for o in float_outputs(out)]
            loss = sum((o * wi).sum() for o, wi in zip(float_outputs(out), w))
            grads = torch.autograd.grad(loss, [a[i] for i in grad_idx])
        results.append((outs, grads))
    tol = 1e-10 if dtype == torch.float64 else 2e-5
    for got, want in zip(results[0][0], results[1][0]):
        assert got.dtype == want.dtype and got.shape == want.shape
        if got.dtype == torch.bool:
            assert torch.equal(got, want)
        else:
            torch.testing.assert_close(got, want, atol=tol, rtol=tol)
    for got, want in zip(results[0][1], results[1][1]):
        torch.testing.assert_close(got, want, atol=tol, rtol=tol)
    if name == "ground_mask":
        assert 0 < results[0][0][0].sum() < results[0][0][0].numel()  # a mask that selects something


@pytest.mark.parametrize("name", DIFFERENTIABLE)
def test_gradcheck(device, name):
    fn, _, args, grad_idx = term_inputs(name, torch.float64, device, N=2, H=4, W=5)
    args = [t.clone().requires_grad_(i in grad_idx) if isinstance(t, torch.Tensor) else t for i, t in enumerate(args)]

    def f(*a):
        return tuple(float_outputs(fn(*a)))

    assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-7)


def test_gradcheck_camera_height_through_normals(device):
    # The training path: the normals are depth_to_normals of the same depth.
    depth, K_inv = geometry(2, 5, 6, device=device)
    ground = torch.ones_like(depth, dtype=torch.bool)
    h_gt = torch.tensor([1.6, 1.4], dtype=torch.float64, device=device)

    def f(d):
        return pw.camera_height_loss(d, K_inv, articu_ops.depth_to_normals(d, K_inv), ground, h_gt)[0]

    assert torch.autograd.gradcheck(f, (depth.requires_grad_(),), eps=1e-6, atol=1e-7)


@pytest.mark.parametrize("name", TERMS)
def test_compile_fullgraph(device, name):
    fn, _, args, grad_idx = term_inputs(name, torch.float32, device, N=2, H=8, W=10)
    compiled = torch.compile(fn, fullgraph=True)
    results = []
    for impl in (fn, compiled):
        a = [t.clone().requires_grad_(i in grad_idx) if isinstance(t, torch.Tensor) else t for i, t in enumerate(args)]
        out = impl(*a)
        outs = out if isinstance(out, tuple) else (out,)
        grads = torch.autograd.grad(sum(o.sum() for o in float_outputs(out)), [a[i] for i in grad_idx]) if grad_idx else ()
        results.append(list(outs) + list(grads))
    for e, c in zip(*results):
        if e.dtype == torch.bool:
            assert torch.equal(e, c)
        else:
            torch.testing.assert_close(c, e, atol=1e-5, rtol=1e-4)


# ---------------------------------------------------------------- exact scenes

def ground_and_wall_scene(rig_name="articulated_10cam", cam=0, H=48, W=80, wall_distance=12.0, device="cpu"):
    """Depth of flat ground at the rig camera's height plus a vertical wall ahead, ray-cast
    analytically; 'down' from the rig's extrinsic (level LiDAR). Returns depth, K_inv, h,
    the per-pixel label (1 ground, 2 wall) and the true normals (facing the camera)."""
    rig = load_rig(rig_name)
    K = rig.intrinsics(H, W)[cam:cam + 1]
    R = rig.E()[cam, :3, :3]                                   # camera -> LiDAR rotation
    down = R.T @ torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
    forward = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)  # the optical axis made level
    forward = forward - (forward @ down) * down
    forward = forward / forward.norm()
    h = rig.camera_heights()[cam]
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    rays = torch.einsum("ij,jhw->ihw", torch.linalg.inv(K[0]), torch.stack([u, v, torch.ones_like(u)]))
    t_ground = torch.where(torch.einsum("i,ihw->hw", down, rays) > 0, h / torch.einsum("i,ihw->hw", down, rays), math.inf)
    t_wall = torch.where(torch.einsum("i,ihw->hw", forward, rays) > 0,
                         wall_distance / torch.einsum("i,ihw->hw", forward, rays), math.inf)
    label = torch.where(t_ground < t_wall, 1, 2)
    depth = torch.minimum(t_ground, t_wall)                    # rays have z = 1: t is the z-depth
    assert torch.isfinite(depth).all()
    normals = torch.where(label == 1, -down[:, None, None], -forward[:, None, None])
    return (depth[None, None].to(device), torch.linalg.inv(K).to(device), h.item(), label[None, None].to(device),
            normals[None].to(device))


def stencil_all(label, value):
    """Pixels whose normal stencil (itself, right/left and lower/upper neighbour) all carry ``value``."""
    on = label == value
    right = torch.cat([on[..., 1:], on[..., -2:-1]], -1)
    below = torch.cat([on[..., 1:, :], on[..., -2:-1, :]], -2)
    return on & right & below


def test_ground_mask_is_the_ground_plane(device):
    depth, K_inv, h, label, true_normals = ground_and_wall_scene(device=device)
    assert (label == 1).sum() > 0.2 * label.numel() and (label == 2).sum() > 0.2 * label.numel()  # both in view
    # With the analytic normals the mask is exactly the ground's pixels, the wall excluded.
    assert torch.equal(pw.ground_mask(true_normals, depth, K_inv), label == 1)
    # The camera pitches 5 deg down: the ground normal is 5 deg off the y-axis, so a 4 deg
    # threshold finds no ground and a 6 deg one all of it.
    assert not pw.ground_mask(true_normals, depth, K_inv, s_thr_deg=4.0).any()
    assert torch.equal(pw.ground_mask(true_normals, depth, K_inv, s_thr_deg=6.0), label == 1)
    # With normals computed from the depth: every pixel whose stencil lies on the ground is
    # in, every one on the wall is out. Stencils straddling the contact line mix the two
    # surfaces (their normal's tilt depends on where the corner falls inside the pixel);
    # they follow the paper's angle test of that mixed normal.
    normals = articu_ops.depth_to_normals(depth, K_inv)
    mask = pw.ground_mask(normals, depth, K_inv)
    on_ground, on_wall = stencil_all(label, 1), stencil_all(label, 2)
    mixed = ~on_ground & ~on_wall
    assert mixed.sum() <= 2 * label.shape[-1]  # one contact line
    assert torch.equal(mask & ~mixed, on_ground)
    angle = torch.rad2deg(torch.acos(normals[:, 1:2].abs().clamp(max=1)))
    assert torch.equal(mask[mixed], (angle < pw.DEFAULT_GROUND_ANGLE_DEG)[mixed])


def test_ground_mask_needs_points_below_the_camera(device):
    # A ceiling (horizontal plane above the camera) has the ground's normal line but P_y < 0.
    B, H, W = 1, 8, 10
    K = intrinsics(B, H, W)
    depth = plane_depth(K, torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64), -2.0, H, W)  # y = -2
    depth = torch.where(depth > 0, depth, torch.zeros_like(depth)).to(device)
    K_inv = torch.linalg.inv(K).to(device)
    normals = articu_ops.depth_to_normals(depth, K_inv)
    assert (normals[:, 1] > 0.99).sum() > 10  # the ceiling's normals are well defined ...
    assert not pw.ground_mask(normals, depth, K_inv).any()  # ... but it is not ground


@pytest.mark.parametrize("rig_name, cam", [("articulated_10cam", 0), ("articulated_10cam", 7), ("car_6cam", 0)])
def test_camera_height_is_zero_at_the_true_height(device, rig_name, cam):
    depth, K_inv, h, label, true_normals = ground_and_wall_scene(rig_name, cam, device=device)
    h_gt = torch.tensor([h], dtype=torch.float64, device=device)
    normals = articu_ops.depth_to_normals(depth, K_inv)
    # Mask from exact prior normals: the ground's pixels, all at the true height.
    ground = pw.ground_mask(true_normals, depth, K_inv)
    assert ground.sum() > 0.2 * ground.numel()
    loss, valid = pw.camera_height_loss(depth, K_inv, normals, ground, h_gt)
    assert torch.equal(valid, ground) and loss.max() < 1e-9
    # Mask from the estimated normals (the paper's ablation): the same off the contact line,
    # where a stencil mixing ground and wall may pass the angle test with a wrong height.
    ground_est = pw.ground_mask(normals, depth, K_inv)
    loss, valid = pw.camera_height_loss(depth, K_inv, normals, ground_est, h_gt)
    pure = stencil_all(label, 1)
    assert torch.equal(valid, ground_est) and torch.equal(ground_est & pure, pure) and loss[pure].max() < 1e-9
    # A metric-scale error shows up as a height error of the same factor.
    scaled = 1.2 * depth
    loss, valid = pw.camera_height_loss(scaled, K_inv, articu_ops.depth_to_normals(scaled, K_inv), ground, h_gt)
    torch.testing.assert_close(articu_ops.masked_mean(loss, valid), torch.tensor(0.2 * h, dtype=torch.float64,
                               device=device), atol=1e-9, rtol=0)


def test_camera_height_with_rig_heights_per_camera(device):
    rig = load_rig("articulated_10cam")
    scenes = [ground_and_wall_scene("articulated_10cam", c, H=24, W=40, device=device) for c in range(rig.n_cams)]
    depth = torch.cat([s[0] for s in scenes])
    K_inv = torch.cat([s[1] for s in scenes])
    normals = articu_ops.depth_to_normals(depth, K_inv)
    ground = pw.ground_mask(torch.cat([s[4] for s in scenes]), depth, K_inv)  # exact prior normals
    h_gt = rig.camera_heights(device=device)
    loss, valid = pw.camera_height_loss(depth, K_inv, normals, ground, h_gt)
    assert valid.flatten(1).any(1).all() and loss.max() < 1e-9
    loss, valid = pw.camera_height_loss(depth, K_inv, normals, ground, h_gt.roll(1) + 0.3)
    assert articu_ops.masked_mean(loss, valid, torch.arange(rig.n_cams)) > 0.29


def test_planar_scene_has_zero_target_nc(device):
    B, H, W = 2, 6, 8
    K = intrinsics(B, H, W)
    n = unit(torch.tensor([[0.1, -0.9, -0.3], [0.5, 0.2, -0.8]], dtype=torch.float64))
    depth = plane_depth(K, n, offset=-5.0, H=H, W=W).to(device)
    K_inv = torch.linalg.inv(K).to(device)
    true = n[:, :, None, None].expand(B, 3, H, W).to(device)
    loss, valid = pw.target_normal_consistency(articu_ops.depth_to_normals(depth, K_inv), true)
    assert valid.all() and loss.abs().max() < 1e-12
    # The prior's route: an affine-free disparity of the same plane gives the same normals.
    prior = 3.7 / depth
    loss, valid = pw.target_normal_consistency(
        articu_ops.depth_to_normals(pw.pseudo_depth_from_prior(prior), K_inv), true)
    assert valid.all() and loss.abs().max() < 1e-12
    # Orientation does not matter; a perpendicular normal costs 1.
    loss, _ = pw.target_normal_consistency(-true, true)
    assert loss.abs().max() < 1e-12
    perp = unit(torch.linalg.cross(true, torch.randn_like(true), dim=1))
    loss, _ = pw.target_normal_consistency(perp, true)
    torch.testing.assert_close(loss, torch.ones_like(loss), atol=1e-12, rtol=0)


def test_prior_shift_keeps_planes_planar_and_tilts_them_as_documented(device):
    # plane n . P = c, prior = a / z + b = (n + (b c / a) e_z) . K^-1 p * a / c: a plane with
    # normal n + (b c / a) e_z. The pseudo normals must be that normal exactly.
    B, H, W = 1, 7, 9
    K = intrinsics(B, H, W)
    n = unit(torch.tensor([[0.2, -0.5, -0.8]], dtype=torch.float64))
    c, a, b = -3.0, 2.0, 0.05
    depth = plane_depth(K, n, offset=c, H=H, W=W)
    prior = (a / depth + b).to(device)
    normals = articu_ops.depth_to_normals(pw.pseudo_depth_from_prior(prior), torch.linalg.inv(K).to(device))
    tilted = unit(n + b * c / a * torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64))
    loss, valid = pw.target_normal_consistency(normals, tilted[:, :, None, None].expand(B, 3, H, W).to(device))
    assert valid.all() and loss.abs().max() < 1e-12
    untilted, _ = pw.target_normal_consistency(normals, n[:, :, None, None].expand(B, 3, H, W).to(device))
    assert untilted.min() > 1e-4  # the shift does change the orientation


def test_pseudo_depth_is_scale_free_and_drops_sky(device):
    prior = random_map(2, 1, 5, 6, device=device)
    prior[0, 0, 0, 0] = 0.0          # sky
    prior[0, 0, 1, 1] = float("nan")
    prior[1, 0, 2, 2] = 1e-5         # far below 1% of the mean
    depth = pw.pseudo_depth_from_prior(prior)
    assert depth[0, 0, 0, 0] == 0 and depth[0, 0, 1, 1] == 0 and depth[1, 0, 2, 2] == 0
    torch.testing.assert_close(pw.pseudo_depth_from_prior(7.0 * prior), depth, atol=1e-12, rtol=1e-12)
    ok = depth > 0
    assert ok.sum() == ok.numel() - 3
    # depth * prior is the image's mean prior (over positive pixels): constant per image.
    for i in range(2):
        pos = torch.isfinite(prior[i]) & (prior[i] > 0)
        torch.testing.assert_close(depth[i][ok[i]] * prior[i][ok[i]], prior[i][pos].mean().expand(int(ok[i].sum())))


def test_smoothness_zero_on_constant_disparity(device):
    image = random_map(2, 3, 6, 7, device=device, low=0, high=1)
    disp = torch.full((2, 1, 6, 7), 0.3, dtype=torch.float64, device=device, requires_grad=True)
    s = pw.edge_aware_smoothness(disp, image)
    c = pw.disparity_smoothness_consistency(disp, random_map(2, 1, 6, 7, device=device))
    assert (s == 0).all() and (c == 0).all()
    (s.sum() + c.sum()).backward()
    assert torch.isfinite(disp.grad).all()


def test_smoothness_is_monodepth2(device):
    disp = random_map(3, 1, 9, 11, device=device, seed=4)
    image = random_map(3, 3, 9, 11, device=device, seed=5, low=0, high=1)
    torch.testing.assert_close(pw.edge_aware_smoothness(disp, image).mean(), monodepth2_smooth_loss(disp, image),
                               atol=1e-14, rtol=0)
    # Per image: each value is monodepth2's loss of that image alone.
    for i in range(3):
        torch.testing.assert_close(pw.edge_aware_smoothness(disp, image)[i],
                                   monodepth2_smooth_loss(disp[i:i + 1], image[i:i + 1]), atol=1e-14, rtol=0)


def test_dsc_follows_prior_edges_not_texture(device):
    H, W = 8, 10
    disp = torch.full((1, 1, H, W), 0.2, dtype=torch.float64, device=device)
    disp[..., 5:] = 0.6                                     # a depth edge at column 5
    flat = torch.ones_like(disp)
    edge = torch.where(torch.arange(W, device=device) >= 5, 3.0, 1.0).to(disp).expand_as(disp).contiguous()
    textured = torch.rand(1, 3, H, W, dtype=torch.float64, device=device)
    on_edge = pw.disparity_smoothness_consistency(disp, edge)
    off_edge = pw.disparity_smoothness_consistency(disp, flat)
    assert on_edge < 0.3 * off_edge                         # the prior's edge releases the penalty
    # Affine changes of the prior (its unknown scale and shift) change nothing.
    torch.testing.assert_close(pw.disparity_smoothness_consistency(disp, 0.3 * edge + 4.0), on_edge, atol=1e-13, rtol=0)
    # The image's texture does not enter DSC; with a flat prior the edge costs its full gradient.
    d = disp / (disp.mean() + 1e-7)
    torch.testing.assert_close(off_edge[0], (d[..., 5] - d[..., 4]).abs().sum() / (H * (W - 1)), atol=1e-14, rtol=0)
    assert pw.edge_aware_smoothness(disp, textured) != pw.edge_aware_smoothness(disp, torch.zeros_like(textured))


# ---------------------------------------------------------------- degenerate input

def test_prior_disp_is_affine_invariant_and_rises_under_noise(device):
    depth, _ = geometry(2, 12, 16, device=device)
    g = torch.Generator().manual_seed(4)
    prior = 0.7 / depth + 0.2   # an exact prior: affine in the true disparity
    at_truth, ok = pw.affine_invariant_disparity_loss(1 / depth, prior)
    assert ok.all() and at_truth.max() < 1e-12
    for scale in (0.5, 3.0):   # scale-invariant by nature: any metric scale of the depth
        assert pw.affine_invariant_disparity_loss(1 / (scale * depth), prior)[0].max() < 1e-12
    last = at_truth
    for sd in (0.05, 0.1, 0.2):   # smooth multiplicative noise, stronger each time
        field = torch.nn.functional.interpolate(torch.randn(2, 1, 3, 4, generator=g, dtype=torch.float64),
                                                size=(12, 16), mode="bicubic").to(device)
        noisy = pw.affine_invariant_disparity_loss(1 / (depth * torch.exp(sd * field)), prior)[0]
        assert (noisy > last).all()
        last = noisy


def test_prior_disp_invalid_images_and_pixels(device):
    disp = torch.rand(3, 1, 5, 6, dtype=torch.float64, device=device) + 0.1
    prior = torch.rand_like(disp)
    prior[1] = 0.5                        # a constant prior: no structure to match
    disp[2, 0, 0, 0] = float("nan")       # one unusable pixel, left out
    mask = torch.ones_like(disp, dtype=torch.bool)
    mask[0] = False                       # nothing left of the first image
    disp.requires_grad_(True)
    loss, ok = pw.affine_invariant_disparity_loss(disp, prior, mask)
    assert ok.tolist() == [False, False, True] and loss[:2].eq(0).all() and torch.isfinite(loss).all()
    ref, ref_ok = reference.affine_invariant_disparity_loss(disp, prior, mask)
    assert ref_ok.tolist() == ok.tolist()
    torch.testing.assert_close(loss, ref)
    (grad,) = torch.autograd.grad(loss.sum(), disp)
    assert torch.isfinite(grad).all() and grad[:2].eq(0).all() and grad[2, 0, 0, 0] == 0
    assert (grad[2] != 0).sum() > 20
    with pytest.raises(ValueError, match=r"affine_invariant_disparity_loss: argument 'prior_disp' must have shape"):
        pw.affine_invariant_disparity_loss(disp, prior[:, :, 1:])
    with pytest.raises(ValueError, match=r"argument 'mask'"):
        pw.affine_invariant_disparity_loss(disp, prior, mask[:2])


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_degenerate_depth_and_normals(device, bad):
    depth, K_inv = geometry(2, 6, 7, device=device)
    depth[0, 0, 2, 3] = bad
    depth.requires_grad_(True)
    normals = articu_ops.depth_to_normals(depth, K_inv)
    prior_normals = random_normals(2, 6, 7, device=device)
    prior_normals[1, :, 4, 4] = 0.0 if bad == -1.0 else bad  # (-1, -1, -1) is a fine normal
    ground = torch.ones_like(depth, dtype=torch.bool)
    h_gt = torch.tensor([1.6, 1.4], dtype=torch.float64, device=device)
    nc, nc_valid = pw.target_normal_consistency(normals, prior_normals)
    ch, ch_valid = pw.camera_height_loss(depth, K_inv, normals, ground, h_gt)
    disp = (1 / depth.detach()).requires_grad_()  # inf, -1, nan, 0 at the bad pixel
    s = pw.edge_aware_smoothness(disp, random_map(2, 3, 6, 7, device=device))
    c = pw.disparity_smoothness_consistency(disp, pw.pseudo_depth_from_prior(depth.detach()))
    mask = pw.ground_mask(prior_normals, depth.detach(), K_inv, 80.0)
    for t in (nc, ch, s, c):
        assert torch.isfinite(t).all()
    assert not nc_valid[0, 0, 2, 3] and not ch_valid[0, 0, 2, 3] and not mask[1, 0, 4, 4] and not mask[0, 0, 2, 3]
    assert not nc_valid[1, 0, 4, 4]
    with torch.no_grad():  # the references agree on degenerate input too
        image = random_map(2, 3, 6, 7, device=device)
        for got, want in [((nc, nc_valid), reference.target_normal_consistency(normals, prior_normals)),
                          ((ch, ch_valid), reference.camera_height_loss(depth, K_inv, normals, ground, h_gt)),
                          ((s,), (reference.edge_aware_smoothness(disp, image),)),
                          ((c,), (reference.disparity_smoothness_consistency(
                              disp, reference.pseudo_depth_from_prior(depth.detach())),)),
                          ((mask,), (reference.ground_mask(prior_normals, depth, K_inv, 80.0),))]:
            for g, w in zip(got, want):
                torch.testing.assert_close(g, w, atol=1e-12, rtol=0)
    total = articu_ops.masked_mean(nc, nc_valid) + articu_ops.masked_mean(ch, ch_valid) + s.sum() + c.sum()
    grads = torch.autograd.grad(total, (depth, disp))
    assert torch.isfinite(grads[0]).all() and grads[0][0, 0, 2, 3] == 0
    assert torch.isfinite(grads[1]).all()
    if not torch.isfinite(disp[0, 0, 2, 3]):  # inf / nan disparity left out; -1 and 0 are ordinary values
        assert grads[1][0, 0, 2, 3] == 0
    assert (grads[1] != 0).sum() > 0.5 * grads[1].numel()


def test_empty_mask_and_all_invalid(device):
    depth, K_inv = geometry(2, 5, 6, device=device)
    depth.requires_grad_(True)
    normals = articu_ops.depth_to_normals(depth, K_inv)
    none = torch.zeros_like(depth, dtype=torch.bool)
    h_gt = torch.tensor([1.6, 1.4], dtype=torch.float64, device=device)
    ch, valid = pw.camera_height_loss(depth, K_inv, normals, none, h_gt)
    nc, nc_valid = pw.target_normal_consistency(normals, normals, mask=none)
    assert not valid.any() and (ch == 0).all() and not nc_valid.any() and (nc == 0).all()
    loss = articu_ops.masked_mean(ch, valid) + articu_ops.masked_mean(nc, nc_valid)
    assert loss == 0
    (grad,) = torch.autograd.grad(loss, depth)
    assert (grad == 0).all()
    # Every value unusable: zero losses, zero gradients.
    nan = torch.full((1, 1, 4, 5), float("nan"), dtype=torch.float64, device=device, requires_grad=True)
    zero = torch.zeros(1, 3, 4, 5, dtype=torch.float64, device=device)
    parts = [pw.edge_aware_smoothness(nan, zero), pw.disparity_smoothness_consistency(nan, nan.detach()),
             pw.target_normal_consistency(zero, zero)[0].sum(), pw.pseudo_depth_from_prior(nan).sum()]
    assert all(torch.isfinite(p).all() and (p == 0).all() for p in parts)
    (grad,) = torch.autograd.grad(sum(p.sum() for p in parts), nan)
    assert (grad == 0).all()
    assert not pw.ground_mask(zero, nan.detach(), K_inv[:1]).any()


def test_single_row_and_column_and_empty_batch(device):
    for shape in [(2, 1, 1, 5), (2, 1, 5, 1), (0, 1, 4, 5)]:
        disp = torch.rand(shape, dtype=torch.float64, device=device, requires_grad=True)
        image = torch.rand(shape[0], 3, *shape[2:], dtype=torch.float64, device=device)
        s = pw.edge_aware_smoothness(disp, image)
        c = pw.disparity_smoothness_consistency(disp, image[:, :1])
        assert s.shape == (shape[0],) and torch.isfinite(s).all() and torch.isfinite(c).all()
        torch.testing.assert_close(s, reference.edge_aware_smoothness(disp, image))


# ---------------------------------------------------------------- bad input

def _good():
    depth, K_inv = geometry(2, 5, 6)
    n = random_normals(2, 5, 6)
    return depth, K_inv, n


@pytest.mark.parametrize(
    "call, exc, match",
    [
        (lambda d, k, n: pw.target_normal_consistency(n[:, :2], n), ValueError,
         r"target_normal_consistency: argument 'normals_est' must have shape \(N, 3, H, W\), got \(2, 2, 5, 6\)"),
        (lambda d, k, n: pw.target_normal_consistency(n, n[:1]), ValueError,
         r"argument 'normals_prior' must have shape \(N=2, 3, H=5, W=6\)"),
        (lambda d, k, n: pw.target_normal_consistency(n, n.float()), TypeError, r"'normals_prior' must have dtype"),
        (lambda d, k, n: pw.target_normal_consistency(n, n, mask=d[:, :, :4]), ValueError, r"argument 'mask'"),
        (lambda d, k, n: pw.edge_aware_smoothness(d[:, 0], n), ValueError, r"argument 'disp' must have shape \(N, 1, H, W\)"),
        (lambda d, k, n: pw.edge_aware_smoothness(d.long(), n), TypeError, r"'disp' must be a floating-point tensor"),
        (lambda d, k, n: pw.edge_aware_smoothness(d, n[..., :3]), ValueError, r"argument 'image' must have shape"),
        (lambda d, k, n: pw.disparity_smoothness_consistency(d, d[:1]), ValueError, r"argument 'prior_disp'"),
        (lambda d, k, n: pw.pseudo_depth_from_prior(n), ValueError, r"argument 'prior' must have shape \(N, 1, H, W\)"),
        (lambda d, k, n: pw.pseudo_depth_from_prior([1.0]), TypeError, r"argument 'prior' must be a tensor"),
        (lambda d, k, n: pw.ground_mask(n, d, k[:, :2]), ValueError, r"argument 'K_inv' must have shape \(N=2, 3, 3\)"),
        (lambda d, k, n: pw.ground_mask(n, d.expand(2, 3, 5, 6), k), ValueError, r"argument 'depth' must have shape"),
        (lambda d, k, n: pw.ground_mask(n, d, k, s_thr_deg=0.0), ValueError, r"'s_thr_deg' must lie in \(0, 90\]"),
        (lambda d, k, n: pw.ground_mask(n, d, k, s_thr_deg=120.0), ValueError, r"'s_thr_deg'"),
        (lambda d, k, n: pw.camera_height_loss(d, k, n, d > 0, torch.ones(3, dtype=torch.float64)), ValueError,
         r"argument 'h_gt' must have shape \(N=2\), got \(3,\)"),
        (lambda d, k, n: pw.camera_height_loss(d, k, n, d > 0, torch.ones(2)), TypeError, r"'h_gt' must have dtype"),
        (lambda d, k, n: pw.camera_height_loss(d, k, n[:, :, 1:], d > 0, torch.ones(2, dtype=torch.float64)),
         ValueError, r"argument 'normals_est' must have shape \(N=2, 3, H=5, W=6\), got \(2, 3, 4, 6\)"),
        (lambda d, k, n: pw.camera_height_loss(d, k, n, (d > 0)[:, :, :, 1:], torch.ones(2, dtype=torch.float64)),
         ValueError, r"argument 'ground'"),
    ],
)
def test_bad_input_names_the_argument(call, exc, match):
    depth, K_inv, n = _good()
    with pytest.raises(exc, match=match):
        call(depth, K_inv, n)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_device_mismatch_names_the_argument():
    depth, K_inv, n = _good()
    with pytest.raises(ValueError, match="argument 'K_inv' must be on device cuda"):
        pw.camera_height_loss(depth.cuda(), K_inv, n.cuda(), depth.cuda() > 0, torch.ones(2, dtype=torch.float64).cuda())
