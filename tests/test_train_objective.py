"""The training objective: a one-step smoke run, each switch removing exactly its term, and
the photometric / VPC terms against independent per-camera computations on exact geometry."""
import dataclasses
import math
import warnings

import pytest
import torch

from articu_ops.reference import photometric_error, warp_image
from articu_ops.rig import load_rig
from train.config import Config, ObjectiveConfig, within_vehicle_only
from train.nets import SurroundModel, axis_angle_to_matrix, disp_to_depth
from train.objective import Objective
from train.train import collate
from train_fixtures import cached_dataset, small_config

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def batch():
    ds = cached_dataset(2, 24, 40, 0)
    return ds, collate([ds[0], ds[1]])


def objective(rig, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return Objective(rig, dataclasses.replace(ObjectiveConfig(), **kw))


def exact_outputs(b, seed=0):
    """True depth (sky at 80 m) times a smooth random factor, true body motions slightly off: a
    state of a network in training, with gradients."""
    g = torch.Generator().manual_seed(seed)
    D = b["depth_gt"].flatten(0, 1)
    D = torch.where(D > 0, D, torch.full_like(D, 80.0))
    D = (D * (1 + 0.1 * torch.rand(D.shape, generator=g))).requires_grad_()
    T = b["gt_body_motion"].clone()
    T[..., :3, 3] += 0.05 * torch.randn(T[..., :3, 3].shape, generator=g)
    T.requires_grad_()
    return {0: (1 / D)}, {0: D}, T


def test_one_step_full_objective_smoke(batch, tmp_path):
    ds, b = batch
    cfg = small_config(tmp_path)
    model = SurroundModel(ds.rig, cfg.model, cfg.objective.taus)
    obj = objective(ds.rig)
    disp, depth, motion = model(b["images_aug"], b["K"])
    loss, terms, aux = obj(b, disp, depth, motion)
    loss.backward()
    available = {n for n in cfg.objective.term_weights() if n not in obj.dropped}
    assert set(terms) == available, (set(terms), available)
    assert math.isfinite(loss.item()) and loss.item() > 0
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert len(grads) > 0.9 * len(list(model.parameters()))
    assert all(torch.isfinite(g).all() for g in grads)
    # The pose network gets gradients through the temporal warps and VPC.
    assert model.pose_net.encoder.conv1.weight.grad.abs().sum() > 0
    assert model.pose_net.camera_logits.grad.abs().sum() > 0


@pytest.mark.parametrize("name", ObjectiveConfig().term_weights().keys())
def test_each_switch_removes_exactly_its_term(batch, name):
    ds, b = batch
    full = objective(ds.rig)
    if name not in full.weights:
        pytest.skip(f"term '{name}' not available yet: {full.dropped.get(name, 'weight 0')}")
    disp, depth, T = exact_outputs(b)
    total, terms, _ = full(b, disp, depth, T)
    off = objective(ds.rig, **{f"w_{name}": 0.0})
    total_off, terms_off, _ = off(b, disp, depth, T)
    assert name not in terms_off
    assert float(terms[name]) > 0
    torch.testing.assert_close(total - total_off, full.weights[name] * terms[name], rtol=1e-5, atol=1e-7)
    for k, v in terms_off.items():
        torch.testing.assert_close(v, terms[k], rtol=1e-5, atol=1e-7)


def test_context_switches_remove_their_rows(batch):
    ds, b = batch
    disp, depth, T = exact_outputs(b)
    full = objective(ds.rig)
    _, terms, _ = full(b, disp, depth, T)
    wv = objective(ds.rig, **dataclasses.asdict(within_vehicle_only(ObjectiveConfig())))
    _, terms_wv, _ = wv(b, disp, depth, T)
    assert "photo_cv_s" not in terms_wv and "photo_cv_st" not in terms_wv and "vpc" not in terms_wv
    for k in ("photo_t", "photo_wv_s", "photo_wv_st"):
        torch.testing.assert_close(terms_wv[k], terms[k], rtol=1e-5, atol=1e-7)
    # MVRC loses its cross-vehicle pairs: a different value.
    assert abs(float(terms_wv["photo_mvrc"]) - float(terms["photo_mvrc"])) > 1e-6
    # One CV type only: fewer CV groups, a different CV mean.
    t1 = objective(ds.rig, cv_spatial=(1,), cv_spatial_temporal=(1,))
    _, terms_1, _ = t1(b, disp, depth, T)
    assert abs(float(terms_1["photo_cv_s"]) - float(terms["photo_cv_s"])) > 1e-6
    torch.testing.assert_close(terms_1["photo_t"], terms["photo_t"])


def _reference_camera_means(b, D, T, rig, kind):
    """Per (rig, camera) masked mean of the temporal min (with auto-mask) or of every WV
    spatial pair's own masked map, written from the paper's equations with whole-image warps."""
    from articu_ops.contexts import ring_neighbours
    from articu_ops.poses import distribute_pose, rigid_inverse
    B, S, n = b["images"].shape[:3]
    E = rig.E(torch.float32)
    K = b["K"]
    means = []
    for r in range(B):
        Tc = distribute_pose(T[r], rig)                                  # (n_taus, n, 4, 4)
        for i in range(n):
            tgt = b["images"][r, 1, i:i + 1]
            d = D[r * n + i:r * n + i + 1]
            Kinv = torch.linalg.inv(K[r, i])[None]
            tmask = b["mask"][r, 1, i:i + 1] != 0
            if kind == "temporal":
                errs, oks, ident = [], [], []
                for k, slot in enumerate((0, 2)):
                    src = b["images"][r, slot, i:i + 1]
                    w, ok = warp_image(src, d, Kinv, Tc[k, i][None], K[r, i][None], "border",
                                       source_mask=b["mask"][r, slot, i:i + 1])
                    errs.append(photometric_error(w, tgt))
                    oks.append(ok)
                    ident.append(photometric_error(src, tgt) + 1e-5)
                e = torch.where(torch.cat(oks, 1), torch.cat(errs, 1), torch.full_like(torch.cat(errs, 1), float("inf")))
                loss = e.min(1, keepdim=True).values
                valid = torch.cat(oks, 1).any(1, keepdim=True) & ~(torch.cat(ident, 1).min(1, keepdim=True).values < loss)
                valid &= tmask
                maps = [(torch.where(valid, loss, torch.zeros_like(loss)), valid)]
            else:
                maps = []
                for a, c in ring_neighbours(rig):
                    if i not in (a, c):
                        continue
                    j = c if a == i else a
                    X = rigid_inverse(E[j]) @ E[i]
                    w, ok = warp_image(b["images"][r, 1, j:j + 1], d, Kinv, X[None], K[r, j][None], "zeros",
                                       source_mask=b["mask"][r, 1, j:j + 1])
                    ok &= tmask
                    maps.append((torch.where(ok, photometric_error(w, tgt), torch.zeros(1)), ok))
            num = sum(float((l * v).sum()) for l, v in maps)
            den = sum(float(v.sum()) for _, v in maps)
            if den > 0:
                means.append(num / den)
    return sum(means) / len(means)


@pytest.mark.parametrize("kind,term", [("temporal", "photo_t"), ("wv_spatial", "photo_wv_s")])
def test_photometric_terms_match_independent_computation(batch, kind, term):
    ds, b = batch
    disp, depth, T = exact_outputs(b)
    _, terms, _ = objective(ds.rig)(b, disp, depth, T)
    ref = _reference_camera_means(b, depth[0].detach(), T.detach(), ds.rig, kind)
    assert abs(float(terms[term]) - ref) < 2e-4 * max(1.0, ref), (float(terms[term]), ref)


def test_exact_geometry_beats_wrong_geometry(batch):
    """On the exact scene the true depth and motion give lower photometric terms than a
    wrong scale or no motion, and zero VPC (the fixture's poses are consistent)."""
    ds, b = batch
    D = b["depth_gt"].flatten(0, 1)
    D = torch.where(D > 0, D, torch.full_like(D, 80.0))
    obj = objective(ds.rig)
    _, good, _ = obj(b, {0: 1 / D}, {0: D}, b["gt_body_motion"])
    _, scaled, _ = obj(b, {0: 1 / (2 * D)}, {0: 2 * D}, b["gt_body_motion"])
    _, still, _ = obj(b, {0: 1 / D}, {0: D}, torch.eye(4).expand_as(b["gt_body_motion"]).clone())
    assert float(good["vpc"]) < 1e-5
    assert float(still["vpc"]) > 0.05
    for k in ("photo_t", "photo_wv_st", "photo_cv_st"):
        assert float(good[k]) < float(still[k])
    for k in ("photo_t", "photo_wv_s", "photo_cv_s"):
        assert float(good[k]) < float(scaled[k])


def test_depth_parameterisation_and_rotation():
    # Sigmoid 0 / 1 hit the range ends; focal scaling by fx at the reference width.
    d = disp_to_depth(torch.tensor([0.0, 1.0]), 0.1, 100.0)
    torch.testing.assert_close(d, torch.tensor([100.0, 0.1]))
    from train.nets import DepthNet
    net = DepthNet(scales=(0,), min_depth=0.1, max_depth=100.0, focal_scale=300.0, focal_ref_width=640)
    K = torch.tensor([[[30.0, 0, 20], [0, 30, 12], [0, 0, 1]]])
    out = net.depth(torch.zeros(1, 1, 2, 2), K, width=40)       # fx at 640 wide: 30 * 16 = 480
    torch.testing.assert_close(out, torch.full((1, 1, 2, 2), 100.0 * 480 / 300))
    v = torch.tensor([[0.0, 0.0, 0.3], [1e-6, -2e-6, 0.0]])
    R = axis_angle_to_matrix(v)
    c, s = math.cos(0.3), math.sin(0.3)
    torch.testing.assert_close(R[0], torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]))
    torch.testing.assert_close(R[1] @ R[1].T, torch.eye(3))


def test_single_camera_pose_variant_maps_camera_motion_to_body(batch):
    ds, b = batch
    cfg = small_config("/tmp/unused", model__pose="single")
    model = SurroundModel(ds.rig, cfg.model, cfg.objective.taus)
    _, _, T = model(b["images_aug"], b["K"])
    assert T.shape == (2, 2, 2, 4, 4)
    # The body motion is E T_C E^-1 of the chosen camera's predicted motion.
    from articu_ops.poses import distribute_pose
    cams = [ds.rig.camera_index(n) for n in cfg.model.pose_cameras]
    Tc = distribute_pose(T, ds.rig)[:, :, cams]
    with torch.no_grad():
        pn = model.pose_net
        x = torch.stack([torch.cat([b["images_aug"][:, 1, cams], b["images_aug"][:, s, cams]], 2) for s in (0, 2)], 1)
        from train.nets import encode
        feat = encode(pn.encoder, (x.flatten(0, 2) - 0.45) / 0.225)[-1]
        direct = pn.decoder(feat).view(2, 2, 2, 4, 4)
    torch.testing.assert_close(Tc, direct, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("switch,value,term", [("snc_mode", "depth", "snc"), ("ch_mask", "estimated", "ch")])
def test_variant_switches_change_only_their_term(batch, switch, value, term):
    """The ablation variants (GeoSurDepth's depth-interpolation ~L_NC for SNC, the ground mask
    from estimated normals for CH) change their own term and nothing else."""
    ds, b = batch
    full = objective(ds.rig)
    if term not in full.weights:
        pytest.skip(f"term '{term}' not available yet")
    disp, depth, T = exact_outputs(b)
    _, terms, _ = full(b, disp, depth, T)
    total_v, terms_v, _ = objective(ds.rig, **{switch: value})(b, disp, depth, T)
    assert torch.isfinite(terms_v[term]) and abs(float(terms_v[term]) - float(terms[term])) > 1e-6
    for k in terms:
        if k != term:
            torch.testing.assert_close(terms_v[k], terms[k])
    total_v.backward()
    assert torch.isfinite(depth[0].grad).all() and depth[0].grad.abs().sum() > 0



def test_configs_saved_by_older_versions_still_load():
    from train.config import Config
    d = Config().to_dict()
    d["objective"]["allow_missing"] = True          # a key older versions wrote
    cfg = Config.from_dict(d)
    assert not hasattr(cfg.objective, "allow_missing")
    d["objective"]["no_such_key"] = 1               # anything else is still an error naming the key
    with pytest.raises(KeyError, match="objective.no_such_key"):
        Config.from_dict(d)


def test_a_batch_gives_the_mean_of_its_rigs_terms(batch):
    """Every term is reduced per rig, then over rigs: a rig's value does not depend on the other
    rigs of the batch (what makes a data-parallel run equal one process on the global batch)."""
    ds, b = batch
    obj = objective(ds.rig)
    disp, depth, T = exact_outputs(b)
    _, both, _ = obj(b, disp, depth, T)
    n = ds.rig.n_cams
    singles = []
    for r in range(2):
        br = {k: v[r:r + 1] if torch.is_tensor(v) and v.shape[:1] == (2,) else v for k, v in b.items()}
        singles.append(obj(br, {0: disp[0][r * n:(r + 1) * n]}, {0: depth[0][r * n:(r + 1) * n]}, T[r:r + 1])[1])
    for k in both:
        torch.testing.assert_close(both[k], (singles[0][k] + singles[1][k]) / 2, rtol=2e-5, atol=1e-7)


def test_masked_mean_per_rig_against_reference():
    from articu_ops import reference
    g = torch.Generator().manual_seed(3)
    loss = torch.rand(6, 1, 5, 4, generator=g, dtype=torch.float64)
    valid = torch.rand(6, 1, 5, 4, generator=g) > 0.5
    valid[1] = False                       # a camera of rig 0 without valid pixels
    cam = torch.tensor([0, 1, 2, 3, 4, 5])
    import articu_ops
    for min_count in (0.0, 8.0):
        got = articu_ops.masked_mean(loss, valid, cam, 6, min_count, num_rigs=2)
        torch.testing.assert_close(got, reference.masked_mean(loss, valid, cam, 6, min_count, num_rigs=2))
        one = [articu_ops.masked_mean(loss[3 * r:3 * r + 3], valid[3 * r:3 * r + 3], cam[:3], 3, min_count) for r in range(2)]
        torch.testing.assert_close(got, (one[0] + one[1]) / 2)


def test_kornia_objective_matches_the_reference_warps_and_terms():
    pytest.importorskip("kornia")
    import kornia
    import train.experiments.kornia_objective  # noqa: F401  (registers the backend)
    from articu_ops import reference
    from train.experiments.benchmark import synthetic_batch
    cfg = Config()
    rig = load_rig(cfg.data.rig)
    batch = synthetic_batch(rig, 1, 24, 40, cfg.objective.taus)
    torch.manual_seed(0)
    depth = 5 + torch.rand(rig.n_cams, 1, 24, 40)
    motion = batch["gt_body_motion"].float()
    terms = {}
    for backend in ("eager", "kornia"):
        obj = Objective(rig, cfg.objective, backend=backend)
        terms[backend] = obj(batch, {0: 1 / depth}, {0: depth}, motion)[1]
    for name in (t for t in terms["eager"] if t.startswith("photo")):
        # Same warps; kornia's 3x3 SSIM window is Gaussian-weighted, the paper's a box.
        assert abs(float(terms["kornia"][name]) / float(terms["eager"][name]) - 1) < 0.02, name
    # kornia's warp convention is the reference's (align_corners=True, target depth, src_T_tgt).
    K = rig.intrinsics(24, 40).float()[:1]
    src_T_tgt = torch.eye(4)[None].clone()
    src_T_tgt[0, :3, 3] = torch.tensor([0.3, 0.0, 0.5])
    image = torch.rand(1, 3, 24, 40)
    want, valid = reference.warp_image(image, depth[:1], torch.linalg.inv(K), src_T_tgt, K, "zeros")
    got = kornia.geometry.depth.warp_frame_depth(image, depth[:1], src_T_tgt, K)
    assert valid.float().mean() > 0.5
    torch.testing.assert_close(got * valid, want * valid, atol=1e-5, rtol=0)


def test_step_benchmark_times_and_counts_each_variant(tmp_path):
    import json
    from train.experiments.benchmark import main as bench
    bench(["--device", "cpu", "--threads", "1", "--height", "32", "--width", "56", "--batches", "1", "--steps", "1",
           "--warmup", "0", "--objectives", "articu,graphed", "--out", str(tmp_path)])
    rows = json.loads((tmp_path / "benchmark.json").read_text())["rows"]
    assert [r["objective_variant"] for r in rows] == ["articu"]   # CUDA graphs: GPU only
    r = rows[0]
    assert r["step_s"] > r["objective_s"] > 0 and r["step_aten_ops"] > r["objective_aten_ops"] > 0
    assert "ATen operators" in (tmp_path / "benchmark.md").read_text()
    # the most dispatched operators: a count each, the largest first, and together no more than all
    counts = [c for _, c, _ in r["objective_top"]]
    assert counts == sorted(counts, reverse=True) and 0 < sum(counts) <= r["objective_aten_ops"]
    assert all(n.startswith("aten::") for n, _, _ in r["objective_top"])
    assert "most dispatched ATen operators" in (tmp_path / "benchmark.md").read_text()
    # time by call: every forward call of the objective and the backward nodes, largest first
    parts = dict(r["objective_by_call"])
    assert {"fwd photometric", "fwd spatial_consistency", "fwd prior_normal_consistency"} <= set(parts)
    assert any(k.startswith("bwd ") for k in parts) and all(v > 0 for v in parts.values())
    assert list(parts.values()) == sorted(parts.values(), reverse=True)
    assert "fwd+bwd by call" in (tmp_path / "benchmark.md").read_text()
    # operators by call: they add up to the whole objective's count
    launches = r["objective_launches_by_call"]
    assert sum(launches.values()) == r["objective_aten_ops"] and launches["fwd photometric"] > 0


def test_sdc_and_snc_in_one_pass_equal_the_two_calls():
    import articu_ops
    from train.experiments.benchmark import synthetic_batch
    cfg = Config()
    rig = load_rig(cfg.data.rig)
    batch = synthetic_batch(rig, 1, 24, 40, cfg.objective.taus)
    torch.manual_seed(0)
    depth = (5 + torch.rand(rig.n_cams, 1, 24, 40)).requires_grad_()
    motion = batch["gt_body_motion"].float()

    def two_calls(td, sd, tn, sn, contexts, T, Ks, Ki, groups, mvrc, tmask, smask, plan=None, **visibility):
        d = articu_ops.depth_consistency(td, sd, contexts, T, Ks, Ki, groups, tmask, smask, mvrc=mvrc, plan=plan,
                                         **visibility)
        n = articu_ops.normal_consistency(tn, td, sn, contexts, T, Ks, Ki, mvrc, groups, tmask, smask, plan=plan)
        return articu_ops.SpatialConsistency(*d, *n)

    apart = Objective(rig, cfg.objective)
    apart.ops = dataclasses.replace(apart.ops, spatial_consistency=two_calls)
    out = {}
    for name, obj in (("one pass", Objective(rig, cfg.objective)), ("apart", apart)):
        _, terms, _ = obj(batch, {0: 1 / depth}, {0: depth}, motion)
        out[name] = (terms["sdc"], terms["snc"], torch.autograd.grad(terms["sdc"] + terms["snc"], depth)[0])
    assert float(out["apart"][0]) > 0 and float(out["apart"][1]) > 0 and out["apart"][2].abs().sum() > 0
    assert torch.equal(out["one pass"][0], out["apart"][0]) and torch.equal(out["one pass"][1], out["apart"][1])
    torch.testing.assert_close(out["one pass"][2], out["apart"][2], rtol=1e-4, atol=1e-7)
