import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import articu_ops
from articu_ops import reference
from geometry_cases import intrinsics, rotation, small_motion, smooth_depth

op = torch.ops.articu.reproject


def inputs(B=2, H=5, W=7, dtype=torch.float64, device="cpu", seed=0, angle=0.02, shift=0.1):
    K_tgt = intrinsics(B, H, W, seed=seed)
    K_src = intrinsics(B, H, W, seed=seed + 1)
    return [
        smooth_depth(B, H, W, dtype, device, seed=seed),
        torch.linalg.inv(K_tgt).to(dtype=dtype, device=device),
        small_motion(B, dtype, device, seed=seed, angle=angle, shift=shift),
        K_src.to(dtype=dtype, device=device),
    ]


def assert_valid_close(got, want, coords, atol):
    """Validity may differ only where rounding can flip it: on the image border."""
    H, W = coords.shape[1:3]
    u, v = coords[..., 0][:, None], coords[..., 1][:, None]
    border = torch.zeros_like(got)
    for x, edge in ((u, 0), (u, W - 1), (v, 0), (v, H - 1)):
        border |= (x - edge).abs() <= atol * max(H, W)
    assert got.dtype == torch.bool
    assert not ((got != want) & ~border).any()


def assert_outputs_close(got, want, atol):
    torch.testing.assert_close(got[0], want[0], atol=atol, rtol=atol)
    torch.testing.assert_close(got[1], want[1], atol=atol, rtol=atol)
    assert_valid_close(got[2], want[2], want[0], atol)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_matches_reference(device, dtype):
    args = inputs(B=3, H=12, W=16, dtype=dtype, device=device, angle=0.2, shift=1.0)
    got = articu_ops.reproject(*args)
    want = reference.reproject(*[a.double() for a in args])
    assert [t.shape for t in got] == [(3, 12, 16, 2), (3, 1, 12, 16), (3, 1, 12, 16)]
    assert got[0].dtype == dtype and got[1].dtype == dtype
    assert_outputs_close([got[0].double(), got[1].double(), got[2]], want, 1e-10 if dtype == torch.float64 else 1e-4)
    assert got[2].any() and not got[2].all()  # a real mix of in- and out-of-view pixels


def test_translation_known_answer(device):
    # Fronto-parallel plane at depth Z, source camera shifted by tx: u' = u - fx tx / Z.
    B, H, W, Z, tx = 1, 6, 9, 4.0, 0.5
    K = intrinsics(B, H, W)
    depth = torch.full((B, 1, H, W), Z, dtype=torch.float64)
    src_T_tgt = torch.eye(4, dtype=torch.float64)[None].clone()
    src_T_tgt[0, 0, 3] = -tx  # source camera at +tx: target points move by -tx in its frame
    coords, z, valid = op(depth.to(device), torch.linalg.inv(K).to(device), src_T_tgt.to(device), K.to(device))
    u = torch.arange(W, dtype=torch.float64).expand(H, W)
    v = torch.arange(H, dtype=torch.float64)[:, None].expand(H, W)
    torch.testing.assert_close(coords[0, ..., 0].cpu(), u - K[0, 0, 0] * tx / Z, atol=1e-9, rtol=0)
    torch.testing.assert_close(coords[0, ..., 1].cpu(), v, atol=1e-9, rtol=0)
    torch.testing.assert_close(z.cpu(), depth, atol=1e-12, rtol=0)
    shift = float(K[0, 0, 0] * tx / Z)
    assert torch.equal(valid[0, 0].cpu(), (u - shift >= 0) & (u - shift <= W - 1))


@pytest.mark.parametrize("need_params", [False, True])
def test_gradcheck(device, need_params):
    depth, K_tgt_inv, src_T_tgt, K_src = inputs(B=2, H=4, W=5, device=device)
    depth.requires_grad_(True)
    for t in (K_tgt_inv, src_T_tgt, K_src):
        t.requires_grad_(need_params)
    # valid is boolean: check the differentiable outputs.
    fn = lambda *a: op(*a)[:2]  # noqa: E731
    assert torch.autograd.gradcheck(fn, (depth, K_tgt_inv, src_T_tgt, K_src), eps=1e-6, atol=1e-6, rtol=1e-5)


def test_gradients_match_reference(device):
    args = inputs(B=2, H=6, W=7, device=device)
    w_c = torch.randn(2, 6, 7, 2, dtype=torch.float64, device=device)
    w_z = torch.randn(2, 1, 6, 7, dtype=torch.float64, device=device)
    grads = []
    for fn in (op, reference.reproject):
        leaves = [a.clone().requires_grad_() for a in args]
        coords, z, _ = fn(*leaves)
        grads.append(torch.autograd.grad((coords * w_c).sum() + (z * w_z).sum(), leaves))
    for got, want in zip(*grads):
        torch.testing.assert_close(got, want, atol=1e-8, rtol=1e-8)
    assert (grads[0][2][:, 3] == 0).all()  # the last row of the pose is not used


@pytest.mark.parametrize("bad", [0.0, -2.0, float("nan"), float("inf")])
def test_degenerate_depth_is_masked(device, bad):
    args = inputs(B=1, H=6, W=6, device=device)
    args[0][0, 0, 1, 2] = bad
    leaves = [a.clone().requires_grad_() for a in args]
    coords, z, valid = op(*leaves)
    assert torch.isfinite(coords).all() and torch.isfinite(z).all()
    assert not valid[0, 0, 1, 2]
    assert (coords[0, 1, 2] == -1).all() and z[0, 0, 1, 2] == 0
    (coords.sum() + z.sum()).backward()
    for leaf in leaves:
        assert torch.isfinite(leaf.grad).all()
    assert leaves[0].grad[0, 0, 1, 2] == 0
    assert_outputs_close([coords, z, valid], reference.reproject(*args), 1e-10)


def test_points_behind_camera(device):
    args = inputs(B=2, H=5, W=6, device=device)
    behind = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    behind[:, :3, :3] = rotation(torch.tensor([[0.0, math.pi, 0.0]] * 2, dtype=torch.float64))
    args[2] = behind.to(device)
    leaves = [a.clone().requires_grad_() for a in args]
    coords, z, valid = op(*leaves)
    assert not valid.any()
    assert (coords == -1).all() and (z < 0).all() and torch.isfinite(z).all()
    (coords.sum() + z.sum()).backward()
    for leaf in leaves:
        assert torch.isfinite(leaf.grad).all()
    assert (leaves[1].grad != 0).any()  # z_src keeps its gradient


def test_all_out_of_view(device):
    args = inputs(B=1, H=5, W=6, device=device)
    args[2] = args[2].clone()
    args[2][:, 0, 3] = 100.0  # far sideways: in front of the camera but outside the image
    coords, z, valid = op(*args)
    assert not valid.any() and (z > 0).all() and torch.isfinite(coords).all()
    assert (coords[..., 0] > 5).all()  # to the right of the 6-pixel-wide image


def test_empty_batch(device):
    args = [t[:0] for t in inputs(device=device)]
    args[0].requires_grad_(True)
    coords, z, valid = op(*args)
    assert coords.shape == (0, 5, 7, 2) and z.shape == (0, 1, 5, 7) and valid.shape == (0, 1, 5, 7)
    (coords.sum() + z.sum()).backward()
    assert args[0].grad.shape == args[0].shape


@pytest.mark.parametrize(
    "index, make, match",
    [
        (0, lambda t: t[:, 0], "'depth' must have shape \\(B, 1, H, W\\)"),
        (0, lambda t: t.float(), "'K_tgt_inv' must have dtype"),
        (0, lambda t: t.half(), "'depth' must be float32 or float64"),
        (1, lambda t: t[:, :, :2], "'K_tgt_inv' must have shape \\(B, 3, 3\\)"),
        (2, lambda t: t[:, :3], "'src_T_tgt' must have shape \\(B, 4, 4\\)"),
        (2, lambda t: t[:1], "'src_T_tgt' must have shape \\(B, 4, 4\\) with B of 'depth'"),
        (3, lambda t: t.unsqueeze(0), "'K_src' must have shape \\(B, 3, 3\\)"),
        (3, lambda t: t.int(), "'K_src' must have dtype"),
    ],
)
def test_bad_input_names_the_argument(device, index, make, match):
    args = inputs(device=device)
    args[index] = make(args[index])
    with pytest.raises(RuntimeError, match=match):
        op(*args)


def test_negative_eps_rejected():
    with pytest.raises(RuntimeError, match="'eps' must be >= 0"):
        op(*inputs(), -1.0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_device_mismatch_names_the_argument():
    args = inputs(device="cuda")
    args[2] = args[2].cpu()
    with pytest.raises(RuntimeError, match="'src_T_tgt' must be on device cuda"):
        op(*args)


@settings(max_examples=30, deadline=None)
@given(B=st.integers(0, 2), H=st.integers(1, 6), W=st.integers(1, 6), seed=st.integers(0, 10_000))
def test_hypothesis_shapes(B, H, W, seed):
    args = inputs(B, H, W, seed=seed)
    got, want = op(*args), reference.reproject(*args)
    assert_outputs_close(got, want, 1e-9)
    if B * H * W:
        w = torch.randn(B, H, W, 2, dtype=torch.float64)
        grads = []
        for fn in (op, reference.reproject):
            leaves = [a.clone().requires_grad_() for a in args]
            coords, z, _ = fn(*leaves)
            grads.append(torch.autograd.grad((coords * w).sum() + z.sum(), leaves))
        for g1, g2 in zip(*grads):
            torch.testing.assert_close(g1, g2, atol=1e-7, rtol=1e-7)


@pytest.mark.parametrize("requires_grad", [False, True])
def test_opcheck(device, requires_grad):
    args = inputs(B=2, H=4, W=5, dtype=torch.float32, device=device)
    for t in args:
        t.requires_grad_(requires_grad)
    torch.library.opcheck(op, tuple(args))
    plain = [t.detach() for t in args]
    grads = (torch.randn(2, 4, 5, 2, device=device), torch.randn(2, 1, 4, 5, device=device))
    torch.library.opcheck(torch.ops.articu._reproject_backward, (*grads, *plain, 1e-3, True))


def test_backward_is_deterministic(device):
    args = inputs(B=2, H=48, W=64, dtype=torch.float32, device=device)
    grads = (torch.randn(2, 48, 64, 2, device=device), torch.randn(2, 1, 48, 64, device=device))
    first = torch.ops.articu._reproject_backward(*grads, *args, 1e-3, True)
    for _ in range(3):
        again = torch.ops.articu._reproject_backward(*grads, *args, 1e-3, True)
        for a, b in zip(first, again):
            assert torch.equal(a, b)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cuda_matches_cpu(dtype):
    args = inputs(B=3, H=37, W=53, dtype=dtype)
    w = torch.randn(3, 37, 53, 2, dtype=dtype)
    results = []
    for dev in ("cpu", "cuda"):
        leaves = [a.to(dev).requires_grad_() for a in args]
        coords, z, valid = op(*leaves)
        g = torch.autograd.grad((coords * w.to(dev)).sum() + z.sum(), leaves)
        results.append([coords.cpu(), z.cpu(), valid.cpu()] + [x.cpu() for x in g])
    tol = 1e-10 if dtype == torch.float64 else 1e-3
    for i, (cpu_t, cuda_t) in enumerate(zip(*results)):
        if i == 2:
            assert_valid_close(cuda_t, cpu_t, results[0][0], tol)
        else:
            torch.testing.assert_close(cuda_t, cpu_t, atol=tol, rtol=tol)
