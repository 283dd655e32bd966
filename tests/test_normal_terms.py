"""articu::normal_terms: target-view normal consistency and camera height loss in one pass,
against the independent references in articu_ops.reference, on CPU and CUDA."""
import pytest
import torch

import articu_ops
from articu_ops import pointwise, reference
from geometry_cases import intrinsics, smooth_depth

op = torch.ops.articu.normal_terms


def inputs(N=2, H=6, W=7, dtype=torch.float64, device="cpu", seed=0):
    """Non-unit normals (the op normalises), depth, K^-1, masks and heights."""
    g = torch.Generator().manual_seed(seed)
    est = torch.randn(N, 3, H, W, generator=g, dtype=torch.float64) * 2
    prior = torch.randn(N, 3, H, W, generator=g, dtype=torch.float64) * 0.5
    mask = torch.rand(N, 1, H, W, generator=g) > 0.2
    ground = torch.rand(N, 1, H, W, generator=g) > 0.3
    depth = smooth_depth(N, H, W, seed=seed)
    K_inv = torch.linalg.inv(intrinsics(N, H, W, seed=seed))
    h_gt = 1.2 + torch.rand(N, generator=g, dtype=torch.float64)
    cast = lambda t: t.to(device=device, dtype=dtype if t.dtype.is_floating_point else t.dtype)  # noqa: E731
    return [cast(t) for t in (est, prior, mask, depth, K_inv, ground, h_gt)]


def spoil(t, seed, fraction=0.2):
    g = torch.Generator().manual_seed(seed)
    r = torch.rand(t.shape, generator=g).to(t.device)
    t = t.clone()
    t[r < fraction / 4] = float("nan")
    t[(r >= fraction / 4) & (r < fraction / 2)] = float("inf")
    t[(r >= fraction / 2) & (r < fraction)] = 0.0
    return t


def both(est, prior, mask, depth, K_inv, ground, h_gt):
    return articu_ops.normal_terms(est, prior, mask, depth, K_inv, ground, h_gt)


def both_reference(est, prior, mask, depth, K_inv, ground, h_gt):
    return (*reference.target_normal_consistency(est, prior, mask),
            *reference.camera_height_loss(depth, K_inv, est, ground, h_gt))


DIFFERENTIABLE = (0, 1, 3, 4, 6)  # est, prior, depth, K_inv, h_gt


def check_against_reference(args, atol):
    leaves = [a.clone().requires_grad_(i in DIFFERENTIABLE) for i, a in enumerate(args)]
    ref_leaves = [a.clone().requires_grad_(i in DIFFERENTIABLE) for i, a in enumerate(args)]
    got, want = both(*leaves), both_reference(*ref_leaves)
    for g, w in zip(got, want):
        if g.dtype == torch.bool:
            assert torch.equal(g, w)
        else:
            torch.testing.assert_close(g, w, atol=atol, rtol=atol)
            assert torch.isfinite(g).all()
    weights = [torch.rand(got[k].shape, generator=torch.Generator().manual_seed(k), dtype=torch.float64)
               .to(got[k]) for k in (0, 2)]
    grads = torch.autograd.grad((got[0] * weights[0]).sum() + (got[2] * weights[1]).sum(),
                                [leaves[i] for i in DIFFERENTIABLE])
    ref_grads = torch.autograd.grad((want[0] * weights[0]).sum() + (want[2] * weights[1]).sum(),
                                    [ref_leaves[i] for i in DIFFERENTIABLE])
    for g, w in zip(grads, ref_grads):
        assert torch.isfinite(g).all()
        torch.testing.assert_close(g, w, atol=atol * 10, rtol=atol * 10)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_matches_reference(device, dtype):
    check_against_reference(inputs(N=3, H=9, W=11, dtype=dtype, device=device),
                            1e-12 if dtype == torch.float64 else 1e-5)


def test_matches_reference_with_degenerate_pixels(device):
    est, prior, mask, depth, K_inv, ground, h_gt = inputs(N=2, H=10, W=12, device=device)
    # Zero, NaN and inf normals and depths; the references mask the same pixels.
    args = [spoil(est, 1), spoil(prior, 2), mask, spoil(depth, 3), K_inv, ground, h_gt]
    args[3][0, 0, :2] = -1.5  # negative depth
    check_against_reference(args, 1e-12)


def test_single_terms_equal_the_fused_call(device):
    est, prior, mask, depth, K_inv, ground, h_gt = inputs(device=device)
    nc, nc_valid, ch, ch_valid = both(est, prior, mask, depth, K_inv, ground, h_gt)
    only_nc = articu_ops.normal_terms(est, prior, mask)
    only_ch = articu_ops.normal_terms(est, depth=depth, K_inv=K_inv, ground=ground, h_gt=h_gt)
    assert torch.equal(only_nc[0], nc) and torch.equal(only_nc[1], nc_valid)
    assert only_nc[2].numel() == 0 and only_ch[0].numel() == 0
    assert torch.equal(only_ch[2], ch) and torch.equal(only_ch[3], ch_valid)
    assert torch.equal(pointwise.target_normal_consistency(est, prior, mask)[0], nc)
    assert torch.equal(pointwise.camera_height_loss(depth, K_inv, est, ground, h_gt)[0], ch)


def test_masks_of_any_dtype(device):
    est, prior, mask, depth, K_inv, ground, h_gt = inputs(device=device)
    want = both(est, prior, mask, depth, K_inv, ground, h_gt)
    got = both(est, prior, mask.to(est.dtype) * 0.5, depth, K_inv, ground.to(torch.uint8) * 3, h_gt)
    for g, w in zip(got, want):
        assert torch.equal(g, w)


@pytest.mark.parametrize("terms", ["nc", "ch", "both"])
def test_gradcheck(device, terms):
    est, prior, mask, depth, K_inv, ground, h_gt = inputs(N=2, H=4, W=5, device=device, seed=3)

    def fn(est, prior, depth, K_inv, h_gt):
        nc_args = (prior, mask) if terms != "ch" else (None, None)
        ch_args = (depth, K_inv, ground, h_gt) if terms != "nc" else (None,) * 4
        nc, _, ch, _ = articu_ops.normal_terms(est, *nc_args, *ch_args)
        return nc, ch

    args = [t.requires_grad_() for t in (est, prior, depth, K_inv, h_gt)]
    assert torch.autograd.gradcheck(fn, args, eps=1e-6, atol=1e-7)


def test_opcheck(device):
    est, prior, mask, depth, K_inv, ground, h_gt = inputs(N=2, H=4, W=5, dtype=torch.float32, device=device)
    for rg in (False, True):
        args = [t.clone().requires_grad_(rg) if t.dtype.is_floating_point else t
                for t in (est, prior, mask, depth, K_inv, ground, h_gt)]
        torch.library.opcheck(op, tuple(args))
    torch.library.opcheck(op, (est, prior, None, None, None, None, None))
    torch.library.opcheck(op, (est, None, None, depth, K_inv, ground, h_gt))
    grads = (torch.randn(2, 1, 4, 5, device=device), torch.randn(2, 1, 4, 5, device=device))
    for need in (False, True):
        torch.library.opcheck(torch.ops.articu._normal_terms_backward,
                              (*grads, est, prior, mask, depth, K_inv, ground, h_gt, need, need))


def test_compile_fullgraph(device):
    est, prior, mask, depth, K_inv, ground, h_gt = inputs(N=2, H=8, W=10, dtype=torch.float32, device=device, seed=5)

    def total(est, depth):
        nc, _ = pointwise.target_normal_consistency(est, prior, mask)
        ch, _ = pointwise.camera_height_loss(depth, K_inv, est, ground, h_gt)
        return nc.sum() + ch.sum()

    a = [est.clone().requires_grad_(), depth.clone().requires_grad_()]
    b = [est.clone().requires_grad_(), depth.clone().requires_grad_()]
    got, want = torch.compile(total, fullgraph=True)(*a), total(*b)
    torch.testing.assert_close(got, want)
    got.backward()
    want.backward()
    for x, y in zip(a, b):
        torch.testing.assert_close(x.grad, y.grad)


def _bad_cases():
    est, prior, mask, depth, K_inv, ground, h_gt = inputs()
    return [
        (lambda: (est[:, :2], prior, None, None, None, None, None), r"'normals_est' must have shape \(N, 3, H, W\)"),
        (lambda: (est.long(), None, None, None, None, None, None), r"'normals_est' must be float32 or float64"),
        (lambda: (est, prior[:1], None, None, None, None, None), r"'normals_prior' must have shape"),
        (lambda: (est, prior.float(), None, None, None, None, None), r"'normals_prior' must have dtype"),
        (lambda: (est, prior, mask[..., :-1], None, None, None, None), r"'nc_mask' must have shape"),
        (lambda: (est, None, mask, depth, K_inv, ground, h_gt), r"'nc_mask' needs 'normals_prior'"),
        (lambda: (est, None, None, None, None, None, None), r"give 'normals_prior'"),
        (lambda: (est, None, None, depth, K_inv, None, h_gt), r"needs all of 'depth', 'K_inv', 'ground' and 'h_gt'"),
        (lambda: (est, None, None, depth[:, :, :-1], K_inv, ground, h_gt), r"'depth' must have shape \(N, 1, H, W\)"),
        (lambda: (est, None, None, depth, K_inv[:, :2], ground, h_gt), r"'K_inv' must have shape \(N, 3, 3\)"),
        (lambda: (est, None, None, depth, K_inv, ground, h_gt[:1]), r"'h_gt' must have shape \(N,\)"),
        (lambda: (est, None, None, depth, K_inv, ground[:, :, :1], h_gt), r"'ground' must have shape"),
    ]


@pytest.mark.parametrize("index", range(len(_bad_cases())))
def test_bad_input_names_the_argument(index):
    make, match = _bad_cases()[index]
    with pytest.raises(RuntimeError, match=match):
        op(*make())


@pytest.mark.parametrize("shape", [(0, 4, 5), (2, 0, 5), (2, 1, 1)])
def test_empty_and_tiny_inputs(device, shape):
    N, H, W = shape
    args = inputs(N=N, H=H, W=W, device=device)
    leaves = [a.requires_grad_() if i in DIFFERENTIABLE else a for i, a in enumerate(args)]
    nc, nc_valid, ch, ch_valid = both(*leaves)
    assert nc.shape == ch.shape == nc_valid.shape == (N, 1, H, W)
    grads = torch.autograd.grad(nc.sum() + ch.sum(), [leaves[i] for i in DIFFERENTIABLE], allow_unused=True)
    for g, i in zip(grads, DIFFERENTIABLE):
        assert g is None or (g.shape == args[i].shape and torch.isfinite(g).all())


def _forward_backward(args):
    leaves = [a.clone().requires_grad_() if i in DIFFERENTIABLE else a for i, a in enumerate(args)]
    out = both(*leaves)
    grads = torch.autograd.grad(out[0].sum() + 0.3 * out[2].sum(), [leaves[i] for i in DIFFERENTIABLE])
    return (*out, *grads)


def test_deterministic(device):
    args = inputs(N=3, H=48, W=64, dtype=torch.float32, device=device, seed=9)
    first = _forward_backward(args)
    threads = torch.get_num_threads()
    try:
        for n in (1, 2, 3):
            if device == "cpu":
                torch.set_num_threads(n)
            for a, b in zip(first, _forward_backward(args)):
                assert torch.equal(a, b)
    finally:
        torch.set_num_threads(threads)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cuda_matches_cpu(dtype):
    est, prior, mask, depth, K_inv, ground, h_gt = inputs(N=3, H=37, W=300, dtype=dtype, seed=12)
    args = [spoil(est, 1, 0.05), spoil(prior, 2, 0.05), mask, spoil(depth, 3, 0.05), K_inv, ground, h_gt]
    results = [_forward_backward([a.to(dev) for a in args]) for dev in ("cpu", "cuda")]
    tol = 1e-10 if dtype == torch.float64 else 1e-4
    for cpu_t, cuda_t in zip(*results):
        if cpu_t.dtype == torch.bool:
            assert torch.equal(cuda_t.cpu(), cpu_t)
        else:
            torch.testing.assert_close(cuda_t.cpu(), cpu_t, atol=tol, rtol=tol)


def test_backward_skips_gradients_nobody_needs(device):
    est, prior, mask, depth, K_inv, ground, h_gt = inputs(device=device)
    grads = (torch.randn(2, 1, 6, 7, dtype=est.dtype, device=device),) * 2
    g_est, g_prior, g_depth, g_K, g_h = torch.ops.articu._normal_terms_backward(
        *grads, est, prior, mask, depth, K_inv, ground, h_gt, False, False)
    assert g_prior.numel() == 0 and g_est.shape == est.shape and g_depth.shape == depth.shape
    assert (g_K == 0).all() and (g_h == 0).all()
    full = torch.ops.articu._normal_terms_backward(*grads, est, prior, mask, depth, K_inv, ground, h_gt, True, True)
    assert torch.equal(full[0], g_est) and full[1].shape == prior.shape and full[3].abs().sum() > 0


@pytest.mark.parametrize("layout", ["expanded", "transposed"])
def test_upstream_gradients_of_any_layout(device, layout):
    # The backward reads the upstream gradient by its strides: the gradient of a sum is an
    # expanded scalar, that of a transposed product a transposed view.
    args = inputs(N=2, H=5, W=8, device=device)
    w = torch.rand(2, 1, 8, 5, generator=torch.Generator().manual_seed(4), dtype=torch.float64).to(device)

    def loss(nc, ch):
        if layout == "expanded":
            return nc.sum() + 2 * ch.sum()
        return (nc.transpose(2, 3) * w).sum() + (ch.transpose(2, 3) * w).sum()

    grads = []
    for fn in (both, both_reference):
        leaves = [a.clone().requires_grad_(i in DIFFERENTIABLE) for i, a in enumerate(args)]
        out = fn(*leaves)
        grads.append(torch.autograd.grad(loss(out[0], out[2]), [leaves[i] for i in DIFFERENTIABLE]))
    for g, r in zip(*grads):
        torch.testing.assert_close(g, r, atol=1e-11, rtol=1e-11)
