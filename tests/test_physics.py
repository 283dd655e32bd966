"""Physics of the objective: with the generated samples' exact depth and body motion, every
scale-sensitive term is minimal at the true scale (within the 3% steps of the sweep) and every
depth-dependent term rises under smooth depth noise; plus the pieces that make it so (the
prior's affine fit, ground support weights, the robust SDC reduction, the depth resize)."""
import dataclasses
import os

import pytest
import torch

from articu_ops import losses, pointwise, reference
from train import physics
from train.data.loader import resize_depth

torch.set_num_threads(1)

H, W = 48, 80            # generated and training resolution of the tests
RESIZED = (40, 66)       # the same samples loaded at a non-integer ratio (the loader resizes)
TOL = (0.97, 1.03)

SCALES = (0.5, 0.8, 0.94, 0.97, 1.0, 1.03, 1.06, 1.25, 2.0)
NOISE = ((0.1, 0), (0.1, 1), (0.2, 0), (0.2, 1))   # (amplitude, seed) of the smooth depth noise

# Objectives swept: every term at the defaults, and the other CH variants offered (CH only).
CONFIGS = {
    "default": lambda: physics.all_terms_config(),
    "ch_prior_normals": lambda: physics.only_config(("ch",), ch_normals="prior"),
    "ch_estimated_mask_prior_normals": lambda: physics.only_config(("ch",), ch_mask="estimated", ch_normals="prior"),
    "ch_estimated_mask": lambda: physics.only_config(("ch",), ch_mask="estimated"),
}
CH_ONLY = {"ch": lambda: physics.only_config(("ch",))}


@pytest.fixture(scope="module")
def cases():
    return physics.cached_cases(H, W)


@pytest.fixture(scope="module")
def resized_cases():
    return physics.cached_cases(*RESIZED, stored=(H, W))


_OBJ = {}
# ARTICU_PHYSICS_SET="prior_affine=zero_shift ch_min_support=0" runs the checks on other forms
# of the terms (e.g. the paper's, to see them fail).
_SET = [f"objective.{kv}" for kv in os.environ.get("ARTICU_PHYSICS_SET", "").split()]


def objective(rig, name, **extra):
    key = (name, tuple(sorted(extra.items())))
    if key not in _OBJ:
        cfg = dataclasses.replace({**CONFIGS, **CH_ONLY}[name](), **extra)
        if _SET:
            from train.config import Config, apply_overrides
            full = Config()
            full.objective = cfg
            cfg = apply_overrides(full, _SET).objective
        _OBJ[key] = physics.make_objective(rig, cfg)
    return _OBJ[key]


_SWEEPS = {}


def sweep(config, case, variant):
    key = (config, case.name, case.root, variant)
    if key not in _SWEEPS:
        _SWEEPS[key] = physics.sweep(objective(case.rig, config), case.batch, variant, SCALES)
    return _SWEEPS[key]


def test_cases_are_straight_and_turning(cases):
    angles = {c.name: c.angle_deg for c in cases}
    assert abs(angles["straight"]) < 3, angles
    assert abs(angles["turning"] - physics.TURN_DEG) < 3, angles


@pytest.mark.parametrize("config", CONFIGS)
@pytest.mark.parametrize("variant", ["kept", "scaled"])
def test_scale_sensitive_terms_minimal_at_true_scale(cases, config, variant):
    if config != "default" and variant == "kept":
        pytest.skip("CH reads no motion: the 'scaled' sweep of this CH-only objective covers it")
    bad = []
    for case in cases:
        sw = sweep(config, case, variant)
        for term, variants in physics.SCALE_SENSITIVE.items():
            if variant not in variants or term not in sw:
                continue
            s = physics.argmin_scale(sw[term], SCALES)
            if not TOL[0] <= s <= TOL[1]:
                bad.append(f"{case.name}/{term}: minimal at s={s} "
                           f"({' '.join(f'{v:.4g}' for v in sw[term])})")
    assert not bad, "\n".join(bad)


def test_mvrc_minimum_is_near_the_true_scale_with_metric_motion(cases):
    """MVRC is a temporal consistency of the source camera, not a scale term (physics.WEAK):
    with the metric motion kept its shallow minimum still lies within 6% of the truth."""
    for case in cases:
        sw = sweep("default", case, "kept")["photo_mvrc"]
        assert 0.94 <= physics.argmin_scale(sw, SCALES) <= 1.06, (case.name, sw)


@pytest.mark.parametrize("config", CONFIGS)
def test_depth_dependent_terms_rise_under_smooth_noise(cases, config):
    bad = []
    for case in cases:
        obj = objective(case.rig, config)
        b = case.batch
        D = physics.gt_depth(b)
        T = b["gt_body_motion"].float()
        at_gt = physics.evaluate(obj, b, D, T)
        for amp, seed in NOISE:
            noisy = physics.evaluate(obj, b, physics.smooth_noise(D, amp, seed), T)
            for term, v in noisy.items():
                if term in physics.NOISE_EXEMPT:
                    continue
                if not v > at_gt[term]:
                    bad.append(f"{case.name}/{term} noise {amp} seed {seed}: {v:.5g} <= {at_gt[term]:.5g}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("config", ["default", "ch_estimated_mask"])
def test_metric_terms_at_ground_truth_are_centimetres(cases, config):
    """CH through the estimated normals and SDC are at the centimetre level at the truth. (CH
    through the prior's normals is unbiased but reads the prior's few-degree normal error as
    ~0.15 m of height noise at 10-20 m: checked for its minimum, not its value.)"""
    for case in cases:
        obj = objective(case.rig, config)
        t = physics.evaluate(obj, case.batch, physics.gt_depth(case.batch), case.batch["gt_body_motion"].float())
        assert t["ch"] < 0.03, (case.name, t["ch"])
        if "sdc" in t:
            assert t["sdc"] < 0.01, (case.name, t["sdc"])


def test_paper_forms_are_biased(cases):
    """The paper's zero-shift prior normals and CVCDepth's plain SDC fail the checks above:
    the options exist for comparison, not as defaults."""
    case = cases[1]
    cfg = physics.only_config(("ch", "sdc"), ch_normals="prior", prior_affine="zero_shift", ch_min_support=0.0,
                              sdc_occlusion=None, sdc_prior_far=None, sdc_min_support=0.0, sdc_keep=1.0)
    sw = physics.sweep(physics.make_objective(case.rig, cfg), case.batch, "kept", SCALES)
    assert physics.argmin_scale(sw["ch"], SCALES) <= 0.94, sw["ch"]
    assert sw["sdc"][SCALES.index(1.0)] > 0.3, sw["sdc"]


def test_resized_ground_truth_keeps_the_physics(cases, resized_cases):
    """Ground truth resized by the loader (generated at 48x80, loaded at 40x66) keeps CH at the
    truth at the value of the ground truth at its rendered size, minimal at s = 1; the same
    depth resized by nearest neighbour does not (why resize_depth exists)."""
    for native, resized in zip(cases, resized_cases):
        for config in ("ch", "ch_prior_normals"):
            T = resized.batch["gt_body_motion"].float()
            ch = physics.evaluate(objective(resized.rig, config), resized.batch, physics.gt_depth(resized.batch), T)["ch"]
            ch_native = physics.evaluate(objective(native.rig, config), native.batch, physics.gt_depth(native.batch),
                                         native.batch["gt_body_motion"].float())["ch"]
            assert ch < 1.5 * ch_native + 0.01, (resized.name, config, ch, ch_native)
            sw = sweep(config, resized, "scaled")
            assert TOL[0] <= physics.argmin_scale(sw["ch"], SCALES) <= TOL[1], (resized.name, config, sw["ch"])
    b = dict(resized_cases[0].batch)
    b["depth_gt"] = torch.nn.functional.interpolate(physics.stored_depth(resized_cases[0]), size=RESIZED,
                                                    mode="nearest-exact")[None]
    obj = objective(resized_cases[0].rig, "ch")
    ch_nearest = physics.evaluate(obj, b, physics.gt_depth(b), b["gt_body_motion"].float())["ch"]
    ch_resized = physics.evaluate(obj, resized_cases[0].batch, physics.gt_depth(resized_cases[0].batch),
                                  b["gt_body_motion"].float())["ch"]
    assert ch_nearest > 3 * ch_resized, (ch_nearest, ch_resized)


# ---------------------------------------------------------------- the pieces

def test_fit_prior_affine_recovers_the_map_and_matches_reference():
    g = torch.Generator().manual_seed(0)
    x = 0.02 + torch.rand(3, 1, 20, 30, generator=g, dtype=torch.float64)
    a = torch.tensor([0.7, 1.3, 2.0], dtype=torch.float64)
    b = torch.tensor([0.0, 0.1, 0.25], dtype=torch.float64)
    y = a.view(-1, 1, 1, 1) * x + b.view(-1, 1, 1, 1)
    y[:, :, :3, :5] += 3.0                                    # an outlier patch (a mispredicted object)
    scale, shift = pointwise.fit_prior_affine(y, x)
    torch.testing.assert_close(scale, a, atol=2e-3, rtol=0)
    torch.testing.assert_close(shift, b, atol=2e-3, rtol=0)
    ref_scale, ref_shift = reference.fit_prior_affine(y, x)
    torch.testing.assert_close(scale, ref_scale, atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(shift, ref_shift, atol=1e-9, rtol=1e-9)
    # Independent of the metric scale of the reference disparity.
    _, shift2 = pointwise.fit_prior_affine(y, x / 1.7)
    torch.testing.assert_close(shift2, shift, atol=1e-9, rtol=0)
    with pytest.raises(ValueError, match="'prior' and 'disp'"):
        pointwise.fit_prior_affine(y, x[:, :, :5])


def test_fit_prior_affine_of_grouped_rows_matches_reference():
    """Rows fitted into their images (several rows per image, any order) give the fit of each
    image's samples taken together."""
    g = torch.Generator().manual_seed(3)
    rows, P = 6, 150
    group = torch.tensor([2, 0, 1, 0, 2, 1])
    x = 0.05 + torch.rand(rows, P, generator=g, dtype=torch.float64)
    true = torch.tensor([[0.8, 0.05], [1.4, -0.1], [2.2, 0.3]], dtype=torch.float64)[group]
    y = true[:, :1] * x + true[:, 1:] + 0.01 * torch.randn(rows, P, generator=g, dtype=torch.float64)
    y[:, :12] += 2.0
    valid = torch.rand(rows, P, generator=g) > 0.1
    scale, shift = pointwise.fit_prior_affine(y, x, valid, group, 4)
    per_image = [torch.nonzero(group == i).flatten() for i in range(3)]
    ref_scale, ref_shift = reference.fit_prior_affine(torch.stack([y[r].flatten() for r in per_image]),
                                                      torch.stack([x[r].flatten() for r in per_image]),
                                                      torch.stack([valid[r].flatten() for r in per_image]))
    torch.testing.assert_close(scale[:3], ref_scale, atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(shift[:3], ref_shift, atol=1e-9, rtol=1e-9)
    # An image without rows keeps the zero-shift convention.
    assert float(scale[3]) == 1.0 and float(shift[3]) == 0.0


def test_pool_prior_affine_of_generated_priors(cases):
    """The shift fitted against the true depth (targets directly, temporal sources through the
    warp) is the generator's hidden one, up to the prior's structured noise."""
    from articu_ops.contexts import Kind
    case = cases[1]
    b = case.batch
    obj = objective(case.rig, "default")
    K = b["K"].float()
    rows = obj.graph.compose(body_motion=b["gt_body_motion"].float(), ref_T_body=b["ref_T_body"][:, 1].float(), K=K)
    plan = obj.graph.plan({"t": (Kind.TEMPORAL,)}, b["images"].shape[0])
    src_T_tgt, K_src, K_tgt_inv = plan.select(rows)
    n = case.rig.n_cams
    prior = b["prior"].flatten(0, 2).float()
    true = physics.hidden_prior_shifts(case)                         # (3 slots * n,)
    for stride in (1, 2, 4):   # a subsampled fit finds the same shifts
        _, shift = pointwise.pool_prior_affine(prior, physics.gt_depth(b), torch.arange(n) + n, plan.contexts,
                                               src_T_tgt, K_src, K_tgt_inv, stride=stride)
        err = (shift - true).abs()
        # The prior's 8% low-frequency error leaves ~0.01 (a few per cent of the shift range).
        assert float(err.mean()) < 0.02 and float(err.max()) < 0.07, (stride, shift, true)
        assert float(err.mean()) < 0.15 * float(true.abs().mean())
    with pytest.raises(ValueError, match="'stride' must be an int >= 1"):
        pointwise.pool_prior_affine(prior, physics.gt_depth(b), torch.arange(n) + n, stride=0)
    # Zero shift is what the paper's pseudo depth assumes; the generator's shifts reach 0.3.
    assert float(true.abs().max()) > 0.1


def test_pseudo_depth_shift_against_reference():
    g = torch.Generator().manual_seed(1)
    prior = torch.rand(2, 1, 6, 7, generator=g, dtype=torch.float64) + 0.05
    shift = torch.tensor([0.02, 0.04], dtype=torch.float64)
    torch.testing.assert_close(pointwise.pseudo_depth_from_prior(prior, shift=shift),
                               reference.pseudo_depth_from_prior(prior, shift=shift))
    with pytest.raises(ValueError, match="'shift'"):
        pointwise.pseudo_depth_from_prior(prior, shift=shift[:1])


def test_ground_support_weights_against_reference():
    """One stray valid pixel of a large loss in two cameras moves the support-weighted mean
    by ~1/min_count of it; the plain per-camera mean is dominated by it."""
    loss = torch.full((4, 1, 10, 10), 0.01, dtype=torch.float64)
    valid = torch.zeros(4, 1, 10, 10, dtype=torch.bool)
    valid[:2] = True
    valid[2:, :, 0, 0] = True
    loss[2:, :, 0, 0] = 5.0
    cam = torch.arange(4)
    plain = losses.masked_mean(loss, valid, cam, 4)
    weighted = losses.masked_mean(loss, valid, cam, 4, min_count=50)
    assert float(plain) > 2.0
    assert float(weighted) < 0.12
    torch.testing.assert_close(weighted, reference.masked_mean(loss, valid, cam, 4, min_count=50))
    torch.testing.assert_close(plain, reference.masked_mean(loss, valid, cam, 4))


def test_trimmed_valid_against_reference():
    g = torch.Generator().manual_seed(2)
    loss = torch.rand(3, 1, 9, 11, generator=g, dtype=torch.float64)
    valid = torch.rand(3, 1, 9, 11, generator=g) > 0.3
    valid[2] = False
    for keep in (0.5, 0.9, 1.0):
        out = losses.trimmed_valid(loss, valid, keep)
        assert torch.equal(out, reference.trimmed_valid(loss, valid, keep))
        assert bool((out <= valid).all())
    # ties, empty and full groups, every shape up to 8 x 8: the threshold is the reference's order statistic
    for trial in range(60):
        G, H, W = (int(torch.randint(1, hi, (1,), generator=g)) for hi in (5, 9, 9))
        loss = torch.randint(0, 5, (G, 1, H, W), generator=g).double()
        valid = torch.rand(G, 1, H, W, generator=g) < float(torch.rand(1, generator=g))
        for keep in (0.05, 0.7, 0.9, 0.99):
            assert torch.equal(losses.trimmed_valid(loss, valid, keep), reference.trimmed_valid(loss, valid, keep))
    with pytest.raises(ValueError, match="'keep'"):
        losses.trimmed_valid(loss, valid, 0.0)


def test_resize_depth_is_exact_on_planes_and_keeps_edges():
    h, w, H2, W2 = 60, 100, 26, 45
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    # A plane's disparity is affine in the pixel coordinates.
    plane = lambda uu, vv: 0.3 + 0.002 * uu + 0.004 * vv  # noqa: E731
    out = resize_depth((1 / plane(u, v))[None, None], H2, W2)
    v2, u2 = torch.meshgrid(torch.arange(H2, dtype=torch.float64), torch.arange(W2, dtype=torch.float64), indexing="ij")
    uo, vo = ((u2 + 0.5) * w / W2 - 0.5).clamp(0, w - 1), ((v2 + 0.5) * h / H2 - 0.5).clamp(0, h - 1)
    torch.testing.assert_close(out[0, 0], 1 / plane(uo, vo), rtol=1e-9, atol=0)
    # A step edge: every output depth is one of the two surfaces' (no floating points).
    step = torch.where(u < 47.3, torch.full_like(u, 5.0), torch.full_like(u, 20.0))[None, None]
    out = resize_depth(step, H2, W2)
    assert bool(((out == 5.0) | (out == 20.0)).all())


def test_prior_far_mask_and_bad_inputs():
    prior = torch.tensor([0.1, 0.1005, 0.2, 1.1]).view(1, 1, 2, 2)
    far = pointwise.prior_far_mask(prior, torch.tensor([1.0]), torch.tensor([0.1]), 100.0)
    # (prior - shift) / scale < 1/100 m^-1: the first two (sky at the shift, 2 km) are far.
    assert far.flatten().tolist() == [True, True, False, False]
    with pytest.raises(ValueError, match="'far'"):
        pointwise.prior_far_mask(prior, torch.tensor([1.0]), torch.tensor([0.1]), 0.0)
    with pytest.raises(ValueError, match="'shift'"):
        pointwise.prior_far_mask(prior, torch.tensor([1.0]), torch.tensor([0.1, 0.2]), 10.0)
    with pytest.raises(ValueError, match="'rel'"):
        pointwise.source_occlusion(prior, prior, torch.zeros(1, 3, dtype=torch.long), torch.eye(4)[None],
                                   torch.eye(3)[None], torch.eye(3)[None], rel=-1)


def test_warped_prior_samples_on_a_subsampled_target_grid():
    """A target grid of every s-th pixel (with K^-1 of that grid) samples the source prior at the
    same points as the full grid does at those pixels, bounded by the source's size."""
    g = torch.Generator().manual_seed(5)
    C, H, W, s = 3, 24, 40, 4
    prior = torch.rand(C, 1, H, W, generator=g, dtype=torch.float64)
    depth = 2 + 3 * torch.rand(C, 1, H, W, generator=g, dtype=torch.float64)
    K = torch.tensor([[30.0, 0, 20], [0, 30, 12], [0, 0, 1]], dtype=torch.float64).expand(C, 3, 3).contiguous()
    T = torch.eye(4, dtype=torch.float64).repeat(C, 1, 1)
    T[:, :3, 3] = torch.tensor([[0.4, 0.0, 0.1], [-0.3, 0.1, 0.0], [0.0, 0.0, 0.5]], dtype=torch.float64)
    K_inv = torch.linalg.inv(K)
    full = pointwise.warped_prior_samples(prior, depth, K_inv, T, K)
    sub = pointwise.warped_prior_samples(prior, depth[..., ::s, ::s], K_inv * K_inv.new_tensor([s, s, 1.0]), T, K)
    for a, b in zip(full, sub):
        assert b.shape[-2:] == (H // s, W // s)
        torch.testing.assert_close(b, a[..., ::s, ::s], rtol=0, atol=1e-12)
    # p' beyond the small grid but inside the source stays valid
    assert bool(sub[2][..., :, -1].any())
