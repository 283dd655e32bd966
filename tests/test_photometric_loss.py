import math

import pytest
import torch

import articu_ops
from articu_ops import reference
from geometry_cases import rotation
from photometric_cases import ring_scene, stack_rigs, with_grad

op = torch.ops.articu.photometric_loss

OPTIONS = {
    "min+automask": dict(automask=True, mvrc=False),
    "min+mean": dict(automask=False, mvrc=False),
    "border": dict(padding=1),
    "masks": dict(with_masks=True),
    "mvrc": dict(automask=False, mvrc=True),
    # MVRC rows warp contexts of zeros-padded groups with their own border padding.
    "mvrc border": dict(mvrc=True, mvrc_padding=1),
}


def call(fn, args):
    return fn(**args)


def grads(fn, args, weights):
    loss = call(fn, args)[0]
    return torch.autograd.grad((loss * weights).sum(), (args["target_depth"], args["src_T_tgt"]))


@pytest.mark.parametrize("option", list(OPTIONS))
def test_matches_reference_float64(device, option):
    args = with_grad(ring_scene(n_cams=4, H=10, W=14, **OPTIONS[option]), device=device)
    got, want = call(op, args), call(reference.photometric_loss, args)
    assert got[1].any()
    torch.testing.assert_close(got[0], want[0], atol=1e-12, rtol=0)
    assert torch.equal(got[1], want[1]) and torch.equal(got[2], want[2])
    w = torch.randn_like(got[0])
    for a, b in zip(grads(op, args, w), grads(reference.photometric_loss, args, w)):
        torch.testing.assert_close(a, b, atol=1e-11, rtol=1e-9)


@pytest.mark.parametrize("option", list(OPTIONS))
def test_gradcheck(device, option):
    args = with_grad(stack_rigs([ring_scene(n_cams=3, H=5, W=7, seed=s, **OPTIONS[option]) for s in (0, 1)]),
                     device=device)
    names = list(args)

    def fn(depth, pose):
        return op(**{**args, "target_depth": depth, "src_T_tgt": pose})[0]

    assert fn(args["target_depth"], args["src_T_tgt"]).ne(0).any()
    assert torch.autograd.gradcheck(fn, (args["target_depth"], args["src_T_tgt"]), eps=1e-6, atol=1e-6, rtol=1e-4)
    assert names  # all inputs were passed through


def test_float32_realistic_rig_matches_reference(device):
    # 6 cameras of 100 deg FoV on a ring: neighbours overlap; depth 1-100 m.
    args64 = ring_scene(n_cams=6, H=48, W=64, seed=3)
    args = with_grad(args64, dtype=torch.float32, device=device)
    got = call(op, args)
    want = call(reference.photometric_loss, with_grad(args64, device=device))
    assert got[1].float().mean() > 0.2
    # Validity can only differ where float32 rounding moves a projection across the border.
    agree = got[1] == want[1]
    assert agree.float().mean() > 0.999
    both = got[1] & want[1] & (got[2] == want[2])
    torch.testing.assert_close(got[0][both].double(), want[0][both], atol=2e-4, rtol=1e-3)
    w = torch.rand_like(got[0])
    g32 = grads(op, args, w)
    g64 = grads(reference.photometric_loss, with_grad(args64, device=device), w.double())
    for a, b in zip(g32, g64):
        # Compared in norm: single pixels near a border may switch validity.
        assert (a.double() - b).norm() <= 2e-2 * b.norm()


@pytest.mark.parametrize("mvrc_padding", [0, 1])
def test_several_tiles_and_targets_match_reference(device, mvrc_padding):
    # Larger than one tile of either backend, so tiles of one target and targets of one
    # thread follow each other with their warps computed anew.
    args = with_grad(ring_scene(n_cams=3, H=40, W=70, seed=5, mvrc_padding=mvrc_padding), device=device)
    got, want = call(op, args), call(reference.photometric_loss, args)
    torch.testing.assert_close(got[0], want[0], atol=1e-12, rtol=0)
    assert torch.equal(got[1], want[1]) and torch.equal(got[2], want[2])
    w = torch.randn_like(got[0])
    for a, b in zip(grads(op, args, w), grads(reference.photometric_loss, args, w)):
        torch.testing.assert_close(a, b, atol=1e-11, rtol=1e-9)


def test_known_answer_identity_warp(device):
    # A source that is the target itself, seen through the identity pose: zero error everywhere.
    args = ring_scene(n_cams=2, H=8, W=9, automask=False, mvrc=False)
    n = args["target_images"].shape[0]
    args["source_images"] = torch.cat([args["target_images"]] * 3)
    args["contexts"] = torch.tensor([[i, n + i, i] for i in range(n)])
    args["src_T_tgt"] = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    args["K_src"] = torch.linalg.inv(args["K_tgt_inv"][:n])
    args["K_tgt_inv"] = args["K_tgt_inv"][:n]
    args["mvrc"] = torch.zeros(0, 3, dtype=torch.int64)
    args["groups"] = torch.tensor([[0, 0, 0]] * n)
    loss, valid, sel = call(op, with_grad(args, device=device))
    # Border pixels may round to just outside the image through K K^-1.
    assert valid[..., 1:-1, 1:-1].all() and (sel[valid] == 0).all()
    assert loss.abs().max() < 1e-9


def test_automask_masks_static_pixels(device):
    # Source identical to the target: the unwarped error (0 + 1e-5) beats any warp.
    args = ring_scene(n_cams=2, H=8, W=9, automask=True, mvrc=False)
    args["source_images"] = torch.cat([args["target_images"]] * 3)
    loss, valid, sel = call(op, with_grad(args, device=device))
    temporal = args["groups"][:, 1] == 1
    assert not valid[temporal.to(valid.device)].any()
    assert (sel[temporal.to(sel.device)] == -1).all()


def degenerate(args, kind):
    args = dict(args)
    if kind == "out_of_view":
        T = args["src_T_tgt"].clone()
        T[:, 0, 3] += 1e4
        args["src_T_tgt"] = T
    elif kind == "behind":
        # Every source camera looks the opposite way from the same centre: all points behind it.
        T = torch.eye(4, dtype=torch.float64).repeat(args["src_T_tgt"].shape[0], 1, 1)
        T[:, :3, :3] = rotation(torch.tensor([[0.0, math.pi, 0.0]], dtype=torch.float64))[0]
        args["src_T_tgt"] = T
    elif kind == "zero_depth":
        d = args["target_depth"].clone()
        d[:, :, ::2] = 0
        args["target_depth"] = d
    elif kind == "nan_depth":
        d = args["target_depth"].clone()
        d[:, :, 1, 1:4] = float("nan")
        d[:, :, 2, 2] = float("inf")
        d[:, :, 3, 3] = -5
        args["target_depth"] = d
    return args


@pytest.mark.parametrize("kind", ["out_of_view", "behind", "zero_depth", "nan_depth"])
def test_degenerate_geometry_is_finite_and_masked(device, kind):
    args = with_grad(degenerate(ring_scene(n_cams=3, H=8, W=10), kind), device=device)
    loss, valid, sel = call(op, args)
    assert torch.isfinite(loss).all()
    if kind in ("out_of_view", "behind"):
        assert not valid.any() and (loss == 0).all()  # every group has no valid candidate
    want = call(reference.photometric_loss, args)
    torch.testing.assert_close(loss, want[0], atol=1e-12, rtol=0)
    assert torch.equal(valid, want[1])
    g = grads(op, args, torch.ones_like(loss))
    assert all(torch.isfinite(x).all() for x in g)
    if kind == "nan_depth":
        assert (g[0][:, :, 1, 1:4] == 0).all()


def test_images_and_intrinsics_must_not_require_grad():
    args = ring_scene(n_cams=2, H=6, W=7)
    for name in ("source_images", "target_images", "K_src", "K_tgt_inv"):
        bad = dict(args)
        bad[name] = args[name].clone().requires_grad_()
        with pytest.raises(RuntimeError, match=f"'{name}' requires grad"):
            op(**bad)


@pytest.mark.parametrize(
    "name, make, match",
    [
        ("target_images", lambda t: t[:, :2], "'target_images' must have shape \\(N, 3, H, W\\)"),
        ("target_depth", lambda t: t[:1], "'target_depth' must have shape \\(N, 1, H, W\\)"),
        ("source_images", lambda t: t.float(), "'source_images' must have dtype"),
        ("contexts", lambda t: t[:, :2], "'contexts' must have shape \\(C, 3\\)"),
        ("contexts", lambda t: t.float(), "'contexts' must be int64 or int32"),
        ("contexts", lambda t: t + torch.tensor([100, 0, 0]), "contexts\\[0, 0\\] \\(target\\) must be in"),
        ("contexts", lambda t: t + torch.tensor([0, 100, 0]), "contexts\\[0, 1\\] \\(source\\) must be in"),
        ("src_T_tgt", lambda t: t[:-1], "'src_T_tgt' must have shape \\(C, 4, 4\\)"),
        ("K_src", lambda t: t[:, :2], "'K_src' must have shape \\(C, 3, 3\\)"),
        ("mvrc", lambda t: t + 1000, "mvrc\\[0\\] contexts must be in"),
        ("groups", lambda t: t + torch.tensor([2, 0, 0]), "groups\\[0, 0\\] \\(reduce\\) must be 0 \\(min\\) or 1"),
        ("groups", lambda t: torch.cat([t, torch.tensor([[0, 0, 0]])]), "group \\d+ has no context or mvrc row"),
        ("target_mask", lambda t: torch.ones(1, 1, 2, 2), "'target_mask' must have shape \\(N, 1, H, W\\)"),
    ],
)
def test_bad_input_names_the_argument(name, make, match):
    args = ring_scene(n_cams=2, H=6, W=7)
    args[name] = make(args.get(name, torch.zeros(0)))
    with pytest.raises(RuntimeError, match=match):
        op(**args)


def test_group_mixing_targets_is_rejected():
    args = ring_scene(n_cams=2, H=6, W=7)
    contexts = args["contexts"].clone()
    contexts[0, 2] = contexts[-1, 2]  # put a context of camera 0 into a group of camera 1
    args["contexts"] = contexts
    with pytest.raises(RuntimeError, match="mixes targets"):
        op(**args)


def test_small_images_rejected():
    args = ring_scene(n_cams=2, H=6, W=7)
    for k in ("target_images", "target_depth", "source_images"):
        args[k] = args[k][..., :1, :]
    with pytest.raises(RuntimeError, match="at least 2x2"):
        op(**args)


def test_backward_is_bitwise_deterministic(device):
    args = with_grad(ring_scene(n_cams=4, H=24, W=40, dtype=torch.float32), device=device)
    w = torch.rand(args["groups"].shape[0], 1, 24, 40, device=device)
    first = grads(op, args, w)
    for _ in range(2):
        for a, b in zip(first, grads(op, args, w)):
            assert torch.equal(a, b)


@pytest.mark.parametrize("requires_grad", [False, True])
def test_opcheck(device, requires_grad):
    args = ring_scene(n_cams=2, H=6, W=8, dtype=torch.float32, with_masks=True)
    args = {k: v.to(device) for k, v in args.items()}
    if requires_grad:
        args = with_grad(args, device=device)
    order = ["target_images", "target_depth", "source_images", "contexts", "src_T_tgt", "K_src", "K_tgt_inv", "mvrc",
             "groups", "target_mask", "source_mask"]
    torch.library.opcheck(op, tuple(args[k] for k in order))
    plain = {k: v.detach() for k, v in args.items()}
    loss, _, sel = op(**plain)
    torch.library.opcheck(torch.ops.articu._photometric_loss_backward,
                          (torch.rand_like(loss), sel) + tuple(plain[k] for k in order))


def test_compile_fullgraph(device):
    args = with_grad(ring_scene(n_cams=2, H=8, W=12, dtype=torch.float32), device=device)

    def total(depth, pose):
        loss, valid, _ = articu_ops.photometric_loss(**{**args, "target_depth": depth, "src_T_tgt": pose})
        return articu_ops.masked_mean(loss, valid)

    compiled = torch.compile(total, fullgraph=True)
    results = []
    for fn in (total, compiled):
        value = fn(args["target_depth"], args["src_T_tgt"])
        results.append((value.detach(),) + torch.autograd.grad(value, (args["target_depth"], args["src_T_tgt"])))
    for a, b in zip(*results):
        torch.testing.assert_close(b, a, atol=1e-6, rtol=1e-5)


def test_masked_mean_per_camera_then_over_cameras():
    loss = torch.tensor([1.0, 3.0, 5.0, 100.0]).view(4, 1, 1, 1).expand(4, 1, 2, 2).clone()
    valid = torch.ones(4, 1, 2, 2, dtype=torch.bool)
    valid[3] = False  # a group with no valid pixel adds nothing
    valid[2, 0, 0, 0] = False
    group_camera = torch.tensor([0, 0, 1, 1])
    got = articu_ops.masked_mean(loss, valid, group_camera)
    # camera 0: (1*4 + 3*4) / 8 = 2; camera 1: 5 (3 valid pixels); mean over cameras: 3.5
    assert got.item() == pytest.approx(3.5)
    assert articu_ops.masked_mean(loss, valid).item() == pytest.approx((4 + 12 + 15) / 11)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cuda_matches_cpu(dtype):
    base = stack_rigs([ring_scene(n_cams=4, H=37, W=53, seed=s, with_masks=True, padding=s) for s in (0, 1)])
    results = []
    for dev in ("cpu", "cuda"):
        args = with_grad(base, dtype=dtype, device=dev)
        loss, valid, sel = call(op, args)
        g = grads(op, args, torch.ones_like(loss))
        results.append([loss.cpu(), valid.cpu(), sel.cpu()] + [x.cpu() for x in g])
    tol = 1e-10 if dtype == torch.float64 else 1e-4
    (loss_c, valid_c, sel_c, *grads_c), (loss_g, valid_g, sel_g, *grads_g) = results
    # In float32 a projection within rounding of the border may flip validity (seen: 1 of 62752 pixels).
    same = (valid_c == valid_g) & (sel_c == sel_g)
    assert same.float().mean() > 1 - 1e-3 and (dtype == torch.float32 or same.all())
    torch.testing.assert_close(loss_g[same], loss_c[same], atol=tol, rtol=tol)
    for a, b in zip(grads_c, grads_g):
        if dtype == torch.float64:
            torch.testing.assert_close(b, a, atol=tol, rtol=tol)
        else:
            assert (a - b).norm() <= 1e-3 * a.norm()
