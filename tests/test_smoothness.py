"""articu::smoothness: the fused edge-aware smoothness and DSC, against the independent
references in articu_ops.reference (torch.diff based), on CPU and CUDA."""
import pytest
import torch

import articu_ops
from articu_ops import pointwise, reference

op = torch.ops.articu.smoothness


def random_map(N, C, H, W, dtype=torch.float64, device="cpu", seed=0, low=0.1, high=1.0):
    g = torch.Generator().manual_seed(seed)
    return (low + (high - low) * torch.rand(N, C, H, W, generator=g, dtype=torch.float64)).to(dtype=dtype, device=device)


def inputs(N=2, C=3, H=6, W=7, dtype=torch.float64, device="cpu", seed=0):
    """Disparity, image and an affine-shifted prior (so its standardisation matters)."""
    disp = random_map(N, 1, H, W, dtype, device, seed, 0.05, 0.5)
    image = random_map(N, C, H, W, dtype, device, seed + 1)
    prior = 3.0 * random_map(N, 1, H, W, dtype, device, seed + 2, 0.1, 2.0) + 0.4
    return disp, image, prior


def spoil(t, seed, fraction=0.15):
    """Puts NaN, +inf and -inf at random pixels (the masking paths)."""
    g = torch.Generator().manual_seed(seed)
    r = torch.rand(t.shape, generator=g).to(t.device)
    t = t.clone()
    t[r < fraction / 3] = float("nan")
    t[(r >= fraction / 3) & (r < 2 * fraction / 3)] = float("inf")
    t[(r >= 2 * fraction / 3) & (r < fraction)] = -float("inf")
    return t


TERMS = ["smoothness", "dsc", "both"]


def call(term, disp, image, prior, edge_scale=1.0):
    """The op's losses of `term`, concatenated."""
    s, d = articu_ops.smoothness(disp, image if term != "dsc" else None, prior if term != "smoothness" else None,
                                 edge_scale)
    return torch.cat([s, d])


def call_reference(term, disp, image, prior, edge_scale=1.0):
    out = []
    if term != "dsc":
        out.append(reference.edge_aware_smoothness(disp, image))
    if term != "smoothness":
        out.append(reference.disparity_smoothness_consistency(disp, prior, edge_scale))
    return torch.cat(out)


def check_against_reference(term, disp, image, prior, edge_scale, atol):
    leaf = disp.clone().requires_grad_()
    got = call(term, leaf, image, prior, edge_scale)
    ref_leaf = disp.clone().requires_grad_()
    want = call_reference(term, ref_leaf, image, prior, edge_scale)
    torch.testing.assert_close(got, want, atol=atol, rtol=atol)
    w = torch.linspace(0.5, 1.5, got.numel(), dtype=got.dtype, device=got.device)
    (g,) = torch.autograd.grad((got * w).sum(), leaf)
    (g_ref,) = torch.autograd.grad((want * w).sum(), ref_leaf)
    torch.testing.assert_close(g, g_ref, atol=atol, rtol=atol)
    assert torch.isfinite(got).all() and torch.isfinite(g).all()


@pytest.mark.parametrize("term", TERMS)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("C", [1, 3])
def test_matches_reference(device, term, dtype, C):
    disp, image, prior = inputs(N=3, C=C, H=9, W=11, dtype=dtype, device=device)
    check_against_reference(term, disp, image, prior, 0.7, 1e-12 if dtype == torch.float64 else 2e-5)


@pytest.mark.parametrize("term", TERMS)
def test_matches_reference_with_non_finite_pixels(device, term):
    disp, image, prior = inputs(N=3, H=10, W=12, device=device)
    check_against_reference(term, spoil(disp, 1), spoil(image, 2), spoil(prior, 3), 1.3, 1e-12)


def test_matches_reference_at_training_size(device):
    disp, image, prior = inputs(N=2, H=96, W=160, dtype=torch.float32, device=device, seed=4)
    check_against_reference("both", disp, image, prior, 1.0, 2e-5)


def test_both_terms_in_one_call_equal_separate_calls(device):
    disp, image, prior = inputs(device=device)
    s, d = articu_ops.smoothness(disp, image, prior)
    assert torch.equal(s, articu_ops.smoothness(disp, image)[0])
    assert torch.equal(d, articu_ops.smoothness(disp, prior_disp=prior)[1])


def test_pointwise_terms_run_the_op(device):
    disp, image, prior = inputs(device=device)
    s, d = articu_ops.smoothness(disp, image, prior, 0.5)
    assert torch.equal(pointwise.edge_aware_smoothness(disp, image), s)
    assert torch.equal(pointwise.disparity_smoothness_consistency(disp, prior, 0.5), d)


@pytest.mark.parametrize("term", TERMS)
def test_gradcheck(device, term):
    disp, image, prior = inputs(N=2, H=5, W=6, device=device, seed=7)
    disp.requires_grad_()
    assert torch.autograd.gradcheck(lambda x: call(term, x, image, prior, 0.8), (disp,), eps=1e-6, atol=1e-8)


def test_gradcheck_with_non_finite_pixels(device):
    disp, image, prior = inputs(N=2, H=5, W=6, device=device, seed=8)
    disp = spoil(disp, 5, 0.2).requires_grad_()
    assert torch.autograd.gradcheck(lambda x: call("both", x, spoil(image, 6), spoil(prior, 7)), (disp,), eps=1e-6,
                                    atol=1e-8)


def test_mean_normalisation_makes_the_loss_scale_free(device):
    """L(c disp) = L(disp) (up to the 1e-7 guard), so by Euler sum(grad * disp) = 0: the
    per-image term of the backward, checked without any reference."""
    disp, image, prior = inputs(N=2, H=8, W=9, device=device, seed=9)
    disp = disp.requires_grad_()
    loss = call("both", disp, image, prior)
    torch.testing.assert_close(call("both", 3.7 * disp.detach(), image, prior), loss.detach(), atol=1e-6, rtol=1e-6)
    (g,) = torch.autograd.grad(loss.sum(), disp)
    assert g.abs().sum() > 1e-2
    assert (g * disp.detach()).sum((1, 2, 3)).abs().max() < 1e-6


def test_opcheck(device):
    disp, image, prior = inputs(N=2, H=4, W=5, dtype=torch.float32, device=device)
    for requires_grad in (False, True):
        torch.library.opcheck(op, (disp.clone().requires_grad_(requires_grad), image, prior, 0.5))
    torch.library.opcheck(op, (disp, None, prior, 1.0))
    torch.library.opcheck(op, (disp, image, None, 1.0))
    _, _, stats = op(disp, image, prior, 0.5)
    grads = (torch.randn(2, device=device), torch.randn(2, device=device))
    torch.library.opcheck(torch.ops.articu._smoothness_backward, (*grads, disp, image, prior, stats, 0.5))


def test_compile_fullgraph(device):
    disp, image, prior = inputs(N=2, H=8, W=10, device=device, seed=3)

    def total(x):
        s, d = articu_ops.smoothness(x, image, prior, 0.9)
        return s.sum() + 2 * d.sum()

    compiled = torch.compile(total, fullgraph=True, backend="aot_eager")
    x1, x2 = disp.clone().requires_grad_(), disp.clone().requires_grad_()
    got, want = compiled(x1), total(x2)
    torch.testing.assert_close(got, want, atol=1e-13, rtol=0)
    got.backward()
    want.backward()
    torch.testing.assert_close(x1.grad, x2.grad, atol=1e-13, rtol=0)


def test_compile_fullgraph_inductor_pointwise(device):
    disp, image, prior = inputs(N=2, H=8, W=10, dtype=torch.float32, device=device, seed=3)

    def total(x):
        return pointwise.edge_aware_smoothness(x, image).sum() + pointwise.disparity_smoothness_consistency(x, prior).sum()

    x1, x2 = disp.clone().requires_grad_(), disp.clone().requires_grad_()
    got = torch.compile(total, fullgraph=True)(x1)
    want = total(x2)
    torch.testing.assert_close(got, want)
    got.backward()
    want.backward()
    torch.testing.assert_close(x1.grad, x2.grad)


def _bad_cases():
    d, im, p = inputs()
    return [
        ("disp", lambda: (d[:, 0], im, p, 1.0), r"'disp' must have shape \(N, 1, H, W\)"),
        ("disp", lambda: ((d * 10).long(), None, p.long(), 1.0), r"'disp' must be float32 or float64"),
        ("image", lambda: (d, im[:1], p, 1.0), r"'image' must have shape \(N, C, H, W\)"),
        ("image", lambda: (d, im[..., :-1], p, 1.0), r"'image' must have shape"),
        ("image", lambda: (d, im.float(), p, 1.0), r"'image' must have dtype"),
        ("prior_disp", lambda: (d, im, p.expand(-1, 2, -1, -1), 1.0), r"'prior_disp' must have shape \(N, 1, H, W\)"),
        ("prior_disp", lambda: (d, im, p.float(), 1.0), r"'prior_disp' must have dtype"),
        ("neither", lambda: (d, None, None, 1.0), r"give 'image'.*'prior_disp'"),
        ("edge_scale", lambda: (d, None, p, -1.0), r"'edge_scale' must be finite and >= 0"),
        ("edge_scale", lambda: (d, None, p, float("nan")), r"'edge_scale' must be finite"),
        ("image grad", lambda: (d, im.clone().requires_grad_(), None, 1.0), r"'image' requires grad"),
    ]


@pytest.mark.parametrize("index", range(len(_bad_cases())))
def test_bad_input_names_the_argument(index):
    _, make, match = _bad_cases()[index]
    with pytest.raises(RuntimeError, match=match):
        op(*make())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_device_mismatch_names_the_argument():
    d, im, p = inputs()
    with pytest.raises(RuntimeError, match=r"'prior_disp' must be on device"):
        op(d, im, p.cuda(), 1.0)


@pytest.mark.parametrize("bad", ["nan", "inf", "zero", "all_nan", "constant"])
def test_degenerate_disparity_gives_finite_outputs_and_grads(device, bad):
    disp, image, prior = inputs(N=2, H=6, W=7, device=device)
    disp = {
        "nan": spoil(disp, 0, 0.5),
        "inf": torch.where(disp > 0.3, float("inf"), disp),
        "zero": torch.zeros_like(disp),
        "all_nan": torch.full_like(disp, float("nan")),
        "constant": torch.full_like(disp, 0.25),
    }[bad].requires_grad_()
    s, d = articu_ops.smoothness(disp, image, prior)
    (g,) = torch.autograd.grad(s.sum() + d.sum(), disp)
    assert torch.isfinite(s).all() and torch.isfinite(d).all() and torch.isfinite(g).all()
    torch.testing.assert_close(torch.cat([s, d]), call_reference("both", disp.detach(), image, prior), atol=1e-12,
                               rtol=0)
    if bad in ("zero", "all_nan", "constant"):
        assert (s == 0).all() and (d == 0).all() and (g == 0).all()


@pytest.mark.parametrize("bad", ["nan_prior", "constant_prior", "nan_image"])
def test_degenerate_edges_give_finite_outputs_and_grads(device, bad):
    disp, image, prior = inputs(N=2, H=6, W=7, device=device)
    if bad == "nan_prior":
        prior = torch.full_like(prior, float("nan"))
    elif bad == "constant_prior":
        prior = torch.full_like(prior, 2.0)  # zero spread: clamped, weights 1
    else:
        image = torch.full_like(image, float("nan"))  # every pair an edge: weight 0
    disp = disp.requires_grad_()
    s, d = articu_ops.smoothness(disp, image, prior)
    (g,) = torch.autograd.grad(s.sum() + d.sum(), disp)
    assert torch.isfinite(s).all() and torch.isfinite(d).all() and torch.isfinite(g).all()
    torch.testing.assert_close(torch.cat([s, d]), call_reference("both", disp.detach(), image, prior), atol=1e-12,
                               rtol=0)


@pytest.mark.parametrize("shape", [(0, 6, 7), (2, 1, 7), (2, 6, 1), (2, 1, 1), (2, 0, 5)])
def test_thin_and_empty_inputs(device, shape):
    N, H, W = shape
    disp, image, prior = inputs(N=N, H=H, W=W, device=device)
    disp = disp.requires_grad_()
    s, d = articu_ops.smoothness(disp, image, prior)
    assert s.shape == (N,) and d.shape == (N,)
    (g,) = torch.autograd.grad(s.sum() + d.sum(), disp, allow_unused=True)
    g = torch.zeros_like(disp) if g is None else g
    assert g.shape == disp.shape and torch.isfinite(g).all()
    if N and H and W:
        torch.testing.assert_close(torch.cat([s, d]), call_reference("both", disp.detach(), image, prior), atol=1e-12,
                                   rtol=0)
    else:
        assert (s == 0).all() and (d == 0).all()


def test_reduced_precision_runs_in_float32(device):
    disp, image, prior = inputs(N=2, H=8, W=9, dtype=torch.float32, device=device)
    half = disp.bfloat16().requires_grad_()
    s, d = articu_ops.smoothness(half, image.bfloat16(), prior.bfloat16())
    assert s.dtype == torch.bfloat16 and d.dtype == torch.bfloat16
    s32, d32 = articu_ops.smoothness(half.detach().float(), image.bfloat16().float(), prior.bfloat16().float())
    torch.testing.assert_close(s, s32.bfloat16())
    torch.testing.assert_close(d, d32.bfloat16())
    (g,) = torch.autograd.grad(s.float().sum() + d.float().sum(), half)
    assert g.dtype == torch.bfloat16 and torch.isfinite(g.float()).all()


def _forward_backward(disp, image, prior):
    leaf = disp.clone().requires_grad_()
    s, d = articu_ops.smoothness(leaf, image, prior)
    (g,) = torch.autograd.grad(s.sum() + 0.5 * d.sum(), leaf)
    return s, d, g


def test_deterministic(device):
    disp, image, prior = inputs(N=3, H=96, W=160, dtype=torch.float32, device=device, seed=11)
    first = _forward_backward(disp, image, prior)
    threads = torch.get_num_threads()
    try:
        for n in (1, 2, 3):
            if device == "cpu":
                torch.set_num_threads(n)
            again = _forward_backward(disp, image, prior)
            for a, b in zip(first, again):
                assert torch.equal(a, b)
    finally:
        torch.set_num_threads(threads)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cuda_matches_cpu(dtype):
    disp, image, prior = inputs(N=3, H=37, W=2100, dtype=dtype, seed=12)  # several blocks per image
    disp, image, prior = spoil(disp, 1, 0.05), spoil(image, 2, 0.05), spoil(prior, 3, 0.05)
    results = [_forward_backward(disp.to(dev), image.to(dev), prior.to(dev)) for dev in ("cpu", "cuda")]
    tol = 1e-10 if dtype == torch.float64 else 1e-4
    for cpu_t, cuda_t in zip(*results):
        torch.testing.assert_close(cuda_t.cpu(), cpu_t, atol=tol, rtol=tol)


@pytest.mark.parametrize("used", ["smoothness", "dsc", "both"])
def test_upstream_gradients_expanded_or_absent(device, used):
    # The gradient of a sum arrives expanded (stride 0) and a term that is on but unused
    # has none: the backward reads the first in place and takes the second as zero.
    disp, image, prior = inputs(N=3, device=device)
    leaf, ref_leaf = disp.clone().requires_grad_(), disp.clone().requires_grad_()
    s, d = articu_ops.smoothness(leaf, image, prior)
    rs, rd = reference.edge_aware_smoothness(ref_leaf, image), reference.disparity_smoothness_consistency(ref_leaf, prior)
    pick = {"smoothness": lambda a, b: a.sum(), "dsc": lambda a, b: 3 * b.sum(), "both": lambda a, b: a.sum() + b.mean()}
    got = torch.autograd.grad(pick[used](s, d), leaf)[0]
    want = torch.autograd.grad(pick[used](rs, rd), ref_leaf)[0]
    torch.testing.assert_close(got, want, atol=1e-12, rtol=1e-12)
