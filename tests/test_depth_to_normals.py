import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import articu_ops
from articu_ops import reference
from geometry_cases import intrinsics, plane_depth, smooth_depth

op = torch.ops.articu.depth_to_normals


def inputs(B=2, H=5, W=7, dtype=torch.float64, device="cpu", seed=0):
    K = intrinsics(B, H, W, seed=seed)
    return smooth_depth(B, H, W, dtype, device, seed=seed), torch.linalg.inv(K).to(dtype=dtype, device=device)


TOL = {torch.float64: 1e-10, torch.float32: 2e-4, torch.float16: 2e-2, torch.bfloat16: 5e-2}


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32, torch.float16, torch.bfloat16])
def test_matches_reference(device, dtype):
    depth, K_inv = inputs(B=3, H=9, W=11, dtype=dtype, device=device)
    got = articu_ops.depth_to_normals(depth, K_inv)
    want = reference.depth_to_normals(depth.double(), K_inv.double())
    assert got.dtype == dtype and got.shape == (3, 3, 9, 11)
    torch.testing.assert_close(got.double(), want, atol=TOL[dtype], rtol=0)


def test_plane_gives_its_normal(device):
    # Every 3x1 stencil of a plane lies in the plane, so the normal is exact.
    B, H, W = 2, 6, 8
    K = intrinsics(B, H, W)
    n = torch.tensor([[0.1, -0.9, -0.3], [0.5, 0.2, -0.8]], dtype=torch.float64)
    n = n / n.norm(dim=1, keepdim=True)
    depth = plane_depth(K, n, offset=-5.0, H=H, W=W)  # n . X = -5: camera on the side n points to
    assert (depth > 0).all()
    got = op(depth.to(device), torch.linalg.inv(K).to(device)).cpu()
    torch.testing.assert_close(got, n[:, :, None, None].expand(B, 3, H, W), atol=1e-9, rtol=0)


def test_oriented_towards_camera_and_unit(device):
    depth, K_inv = inputs(B=2, H=8, W=9, device=device)
    n = op(depth, K_inv)
    points = reference.backproject(depth, K_inv)
    assert ((n * points).sum(1) <= 0).all()
    torch.testing.assert_close(n.norm(dim=1), torch.ones_like(n[:, 0]), atol=1e-12, rtol=0)


@pytest.mark.parametrize("need_K", [False, True])
def test_gradcheck(device, need_K):
    depth, K_inv = inputs(B=2, H=4, W=5, device=device)
    depth.requires_grad_(True)
    K_inv.requires_grad_(need_K)
    assert torch.autograd.gradcheck(op, (depth, K_inv), eps=1e-6, atol=1e-7)


def test_gradients_match_reference(device):
    depth, K_inv = inputs(B=2, H=6, W=7, device=device)
    w = torch.randn(2, 3, 6, 7, dtype=torch.float64, device=device)
    grads = []
    for fn in (op, reference.depth_to_normals):
        d, k = depth.clone().requires_grad_(), K_inv.clone().requires_grad_()
        grads.append(torch.autograd.grad((fn(d, k) * w).sum(), (d, k)))
    for got, want in zip(*grads):
        torch.testing.assert_close(got, want, atol=1e-9, rtol=1e-9)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), -float("inf")])
def test_degenerate_depth_is_masked(device, bad):
    depth, K_inv = inputs(B=1, H=6, W=6, device=device)
    depth[0, 0, 2, 3] = bad
    depth.requires_grad_(True)
    n = op(depth, K_inv)
    assert torch.isfinite(n).all()
    # The pixel itself and the pixels that use it as a neighbour have no normal.
    for v, u in [(2, 3), (2, 2), (1, 3)]:
        assert (n[0, :, v, u] == 0).all()
    assert (n[0, :, 4, 4].norm() - 1).abs() < 1e-12
    (n * torch.randn_like(n)).sum().backward()
    assert torch.isfinite(depth.grad).all()
    assert depth.grad[0, 0, 2, 3] == 0
    torch.testing.assert_close(n, reference.depth_to_normals(depth.detach(), K_inv), atol=1e-10, rtol=0)


def test_all_invalid_and_single_row_column(device):
    K_inv = torch.linalg.inv(intrinsics(1, 1, 5)).to(device)
    for shape in [(1, 1, 1, 5), (1, 1, 5, 1), (1, 1, 1, 1)]:
        depth = torch.full(shape, 3.0, dtype=torch.float64, device=device, requires_grad=True)
        n = op(depth, K_inv)
        assert n.shape == (1, 3) + shape[2:] and (n == 0).all()
        n.sum().backward()
        assert (depth.grad == 0).all()
    depth = torch.zeros(1, 1, 4, 4, dtype=torch.float64, device=device)
    assert (op(depth, torch.linalg.inv(intrinsics(1, 4, 4)).to(device)) == 0).all()


def test_empty_batch(device):
    depth = torch.zeros(0, 1, 4, 5, dtype=torch.float32, device=device, requires_grad=True)
    n = op(depth, torch.zeros(0, 3, 3, device=device))
    assert n.shape == (0, 3, 4, 5)
    n.sum().backward()
    assert depth.grad.shape == depth.shape


def test_non_contiguous_inputs(device):
    depth, K_inv = inputs(B=2, H=6, W=8, device=device)
    depth_t = depth.transpose(2, 3).contiguous().transpose(2, 3)  # same values, other strides
    K_t = K_inv.transpose(1, 2).contiguous().transpose(1, 2)
    assert not depth_t.is_contiguous() and not K_t.is_contiguous()
    torch.testing.assert_close(op(depth_t, K_t), op(depth, K_inv), atol=0, rtol=0)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda d, k: (d[:, 0], k), "'depth' must have shape \\(B, 1, H, W\\)"),
        (lambda d, k: (d.expand(2, 2, 5, 7), k), "'depth' must have shape \\(B, 1, H, W\\)"),
        (lambda d, k: (d.long(), k), "'depth' must be float32, float64"),
        (lambda d, k: (d, k[:1]), "'K_inv' must have shape \\(B, 3, 3\\)"),
        (lambda d, k: (d, k[:, :2]), "'K_inv' must have shape \\(B, 3, 3\\)"),
        (lambda d, k: (d, k.float()), "'K_inv' must have dtype"),
    ],
)
def test_bad_input_names_the_argument(device, make, match):
    depth, K_inv = inputs(device=device)
    with pytest.raises(RuntimeError, match=match):
        op(*make(depth, K_inv))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_device_mismatch_names_the_argument():
    depth, K_inv = inputs(device="cuda")
    with pytest.raises(RuntimeError, match="'K_inv' must be on device cuda"):
        op(depth, K_inv.cpu())


@settings(max_examples=30, deadline=None)
@given(B=st.integers(0, 2), H=st.integers(1, 6), W=st.integers(1, 6), seed=st.integers(0, 10_000))
def test_hypothesis_shapes(B, H, W, seed):
    depth, K_inv = inputs(B, H, W, seed=seed)
    w = torch.randn(B, 3, H, W, dtype=torch.float64)
    d1, d2 = depth.clone().requires_grad_(), depth.clone().requires_grad_()
    got, want = op(d1, K_inv), reference.depth_to_normals(d2, K_inv)
    torch.testing.assert_close(got, want, atol=1e-10, rtol=0)
    if B * H * W:
        (got * w).sum().backward()
        (want * w).sum().backward()
        torch.testing.assert_close(d1.grad, d2.grad, atol=1e-8, rtol=1e-8)


@pytest.mark.parametrize("requires_grad", [False, True])
def test_opcheck(device, requires_grad):
    depth, K_inv = inputs(B=2, H=4, W=5, dtype=torch.float32, device=device)
    depth.requires_grad_(requires_grad)
    torch.library.opcheck(op, (depth, K_inv))
    grad = torch.randn(2, 3, 4, 5, device=device)
    torch.library.opcheck(torch.ops.articu._depth_to_normals_backward, (grad, depth.detach(), K_inv, True))


def test_backward_is_deterministic(device):
    depth, K_inv = inputs(B=2, H=32, W=40, dtype=torch.float32, device=device)
    grad = torch.randn(2, 3, 32, 40, device=device)
    first = torch.ops.articu._depth_to_normals_backward(grad, depth, K_inv, True)
    for _ in range(3):
        again = torch.ops.articu._depth_to_normals_backward(grad, depth, K_inv, True)
        for a, b in zip(first, again):
            assert torch.equal(a, b)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cuda_matches_cpu(dtype):
    depth, K_inv = inputs(B=3, H=37, W=53, dtype=dtype)
    w = torch.randn(3, 3, 37, 53, dtype=dtype)
    results = []
    for dev in ("cpu", "cuda"):
        d, k = depth.to(dev).requires_grad_(), K_inv.to(dev).requires_grad_()
        n = op(d, k)
        g = torch.autograd.grad((n * w.to(dev)).sum(), (d, k))
        results.append([n.cpu(), g[0].cpu(), g[1].cpu()])
    tol = 1e-10 if dtype == torch.float64 else 1e-3
    for cpu_t, cuda_t in zip(*results):
        torch.testing.assert_close(cuda_t, cpu_t, atol=tol, rtol=tol)
