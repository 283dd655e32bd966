"""articu::icp_point_to_plane and articu::estimate_normals on ray-cast 32-beam LiDAR sweeps.

Known transforms: random rotations up to 15 deg about random axes and translations up to
1 m (every fourth draw at the full 15 deg and 1 m), ~50% overlap (two half-sweeps a
quarter turn apart), 10% uniform outliers, registered from the identity through the
coarse-to-fine SCHEDULE with 30-neighbour normals and the multi-hypothesis start
(YAW_SEEDS, MAX_DEVIATION). A single start falls into a wrong minimum on 1 of the 100
draws of the 50-draw study
(benchmarks/results/ops/icp-cpu-intel-xeon-processor-2threads-accuracy.md: noisy draw 12 rotates away;
before the plane test also noise-free draw 12, and noisy draw 32 slid one pole spacing
along the street with a *higher* fitness); with the seeds every draw converges. The normals' plane test (on by default in
icp_multiscale) drops target normals of neighbourhoods that straddle edges, corners and
curves: without it, the objective's own minimum is up to 1.1 cm off noise-free (draw 45,
even started at the true transform; test_plane_test_removes_the_edge_bias_of_the_minimum).
Asserted: 1 cm / 0.1 deg noise-free, and with 2 cm range noise 0.4 deg / 3.5 cm (study
max 0.012 deg / 0.12 cm and 0.31 deg / 2.9 cm, draws 45 and 23/45).
"""
import math
import os

import pytest
import torch

import articu_ops
from articu_ops.poses import articulation_angles, body_poses, make_pose
from articu_ops.rig import load_rig
from articu_ops.synthetic import body_boxes_in_world, lidar_sweep, street_scene, transform_points
from geometry_cases import rotation

SCHEDULE = (2.0, 1.0, 0.5, 0.2, 0.1)
KNN = 30
# Multi-hypothesis start: seeds at half the largest yaw error either side of the initial guess;
# answers beyond 1.5x the largest initial error (15 deg, 1 m) are implausible and discarded.
YAW_SEEDS = (0.0, -7.5, 7.5)
MAX_DEVIATION = (22.5, 1.5)


@pytest.fixture(scope="module")
def scene():
    return street_scene(0)


@pytest.fixture(scope="module")
def lidar_pose():
    T = torch.eye(4, dtype=torch.float64)
    T[2, 3] = 2.0
    return T


def pose_error(truth, T):
    """(rotation error in degrees, translation error in metres) of T against truth."""
    E = torch.linalg.inv(truth) @ T
    c = ((torch.trace(E[:3, :3]) - 1) / 2).clamp(-1, 1)
    return math.degrees(math.acos(float(c))), float(E[:3, 3].norm())


def sector(p, lo_deg, hi_deg):
    az = torch.rad2deg(torch.atan2(p[:, 1], p[:, 0])) % 360
    return p[((az - lo_deg) % 360) < (hi_deg - lo_deg)]


def perturbation(seed, max_deg=15.0, max_m=1.0, full=False):
    g = torch.Generator().manual_seed(100 + seed)
    axis = torch.randn(3, generator=g, dtype=torch.float64)
    t = torch.randn(3, generator=g, dtype=torch.float64)
    a = 1.0 if full else float(torch.rand(1, generator=g))
    b = 1.0 if full else float(torch.rand(1, generator=g))
    R = rotation((axis / axis.norm() * math.radians(max_deg) * a)[None])[0]
    return make_pose(R, t / t.norm() * max_m * b)


def partial_pair(scene, W_T_target, D, noise, seed, outliers=0.1):
    """Target sweep (azimuth 90-270 deg) and a source sweep from W_T_target @ D (0-180 deg):
    each half overlaps the other by half. Outliers: uniform points in the source's bounds."""
    g = torch.Generator().manual_seed(seed)
    tgt = sector(lidar_sweep(scene, W_T_target, range_noise=noise, seed=2 * seed + 1), 90, 270)
    src = sector(lidar_sweep(scene, W_T_target @ D, range_noise=noise, seed=2 * seed + 2), 0, 180)
    lo, hi = src.min(0).values, src.max(0).values
    n_out = int(round(outliers / (1 - outliers) * len(src)))
    src = torch.cat([src, lo + (hi - lo) * torch.rand(n_out, 3, generator=g, dtype=torch.float64)])
    return src, tgt


# The first 4 draws plus the hard ones: where a single start failed (12, 17, 32) and where the
# edge bias was largest without the plane test (44, 45). Each registration runs 3 seeds x 5
# gates, so all 50 take ~12 min on 2 loaded cores; ARTICU_ICP_DRAWS=50 runs them all. The
# 50-draw study of both starts is benchmarks/icp.py (results/ops/icp-*-accuracy.md).
_N_DRAWS = int(os.environ.get("ARTICU_ICP_DRAWS", "4"))
DRAWS = sorted(set(range(_N_DRAWS)) | {12, 17, 32, 44, 45})


@pytest.mark.parametrize("seed", DRAWS)
def test_recovers_known_transforms_noise_free(scene, lidar_pose, seed):
    D = perturbation(seed, full=seed % 4 == 0)
    src, tgt = partial_pair(scene, lidar_pose, D, noise=0.0, seed=seed)
    res = articu_ops.icp_multiscale(src, tgt, None, SCHEDULE, normal_knn=KNN, yaw_seeds_deg=YAW_SEEDS,
                                    max_deviation=MAX_DEVIATION)
    rot, trans = pose_error(D, res.target_T_source)
    assert rot < 0.1 and trans < 0.01, (rot, trans)
    assert res.target_T_source.dtype == torch.float64 and 0 < res.fitness < 1 and res.iterations > 0


@pytest.mark.parametrize("seed", DRAWS)
def test_recovers_known_transforms_with_noise(scene, lidar_pose, seed):
    D = perturbation(seed, full=seed % 4 == 0)
    src, tgt = partial_pair(scene, lidar_pose, D, noise=0.02, seed=seed)
    res = articu_ops.icp_multiscale(src, tgt, None, SCHEDULE, normal_knn=KNN, yaw_seeds_deg=YAW_SEEDS,
                                    max_deviation=MAX_DEVIATION)
    rot, trans = pose_error(D, res.target_T_source)
    assert rot < 0.4 and trans < 0.035, (rot, trans)


def test_plane_test_removes_the_edge_bias_of_the_minimum(scene, lidar_pose):
    """Draw 45, noise-free, started AT the true transform with the last gate: without the plane
    test ICP walks ~1.1 cm away (the objective's minimum itself is biased by matches whose
    target normal blends two faces); with it the minimum is within 2 mm of the truth."""
    D = perturbation(45)
    src, tgt = partial_pair(scene, lidar_pose, D, noise=0.0, seed=45)
    off = articu_ops.icp_point_to_plane(src, tgt, D, 0.1, 60, max_plane_rms=0.0, plane_rms_factor=0.0)
    on = articu_ops.icp_point_to_plane(src, tgt, D, 0.1, 60)
    assert pose_error(D, off.target_T_source)[1] > 0.008
    rot, trans = pose_error(D, on.target_T_source)
    assert rot < 0.02 and trans < 0.002, (rot, trans)


def test_multi_hypothesis_start_picks_the_fittest_plausible_answer(scene, lidar_pose):
    """Its choice against the hypotheses run one by one: the answer is one of them, the
    fittest among those within max_deviation of the start; seeds all beyond the bound fall
    back to the fittest of all; a single seed of 0 is the plain schedule."""
    D = perturbation(12, full=True)                     # the single start's wrong minimum
    src, tgt = partial_pair(scene, lidar_pose, D, noise=0.0, seed=12)
    normals = articu_ops.estimate_normals(tgt, KNN)
    runs = [articu_ops.icp_multiscale(src, tgt, articu_ops.ops._yaw_matrix(y), SCHEDULE, target_normals=normals)
            for y in YAW_SEEDS]
    I = torch.eye(4, dtype=torch.float64)
    devs = [pose_error(I, r.target_T_source) for r in runs]
    plausible = [r for r, (a, t) in zip(runs, devs) if a <= MAX_DEVIATION[0] and t <= MAX_DEVIATION[1]]
    assert 0 < len(plausible) < len(runs)             # this draw needs both the seeds and the bound
    want = max(plausible, key=lambda r: r.fitness)
    got = articu_ops.icp_multiscale(src, tgt, None, SCHEDULE, target_normals=normals, yaw_seeds_deg=YAW_SEEDS,
                                    max_deviation=MAX_DEVIATION)
    assert torch.equal(got.target_T_source, want.target_T_source) and got.fitness == want.fitness
    assert got.iterations == sum(r.iterations for r in runs)
    tight = articu_ops.icp_multiscale(src, tgt, None, SCHEDULE, target_normals=normals, yaw_seeds_deg=YAW_SEEDS,
                                      max_deviation=(1e-3, 1e-3))
    assert tight.fitness == max(r.fitness for r in runs)
    single = articu_ops.icp_multiscale(src, tgt, None, SCHEDULE, target_normals=normals, yaw_seeds_deg=(0.0,))
    assert torch.equal(single.target_T_source, runs[0].target_T_source)
    with pytest.raises(ValueError, match="'yaw_seeds_deg' must list at least one yaw"):
        articu_ops.icp_multiscale(src, tgt, None, SCHEDULE, target_normals=normals, yaw_seeds_deg=())
    with pytest.raises(ValueError, match=r"'max_deviation' must be \(degrees, metres\)"):
        articu_ops.icp_multiscale(src, tgt, None, SCHEDULE, target_normals=normals, max_deviation=(10.0,))


@pytest.mark.parametrize("noise", [0.0, 0.02])
def test_registers_the_two_bodies_of_the_articulated_rig(scene, noise):
    """The paper's use: rear sweep onto front sweep at the same instant gives T_{Lr Lf} = Lf_T_Lr,
    started from the ball-joint model at a measured angle that is 3 deg off; the articulation
    angle read back from the result matches."""
    rig = load_rig("articulated_10cam")
    yaw = math.radians(12.0)
    ref_T_body = body_poses(rig, torch.tensor([[yaw]], dtype=torch.float64))[0]
    W_T_front = torch.eye(4, dtype=torch.float64)
    W_T_front[:3, 3] = torch.tensor([3.0, 0.5, 2.0], dtype=torch.float64)   # front LiDAR 2 m over the ground
    W_T = W_T_front @ ref_T_body
    boxes = rig.body_boxes()
    # Both bodies are in the scene; each LiDAR crops its own body as a driver would.
    world = scene.with_boxes(body_boxes_in_world(boxes[:, 0], boxes[:, 1], W_T))
    front = lidar_sweep(world, W_T[0], range_noise=noise, seed=1, crop_box=boxes[0] + torch.tensor([[-0.1], [0.1]]))
    rear = lidar_sweep(world, W_T[1], range_noise=noise, seed=2, crop_box=boxes[1] + torch.tensor([[-0.1], [0.1]]))
    init = body_poses(rig, torch.tensor([[yaw - math.radians(3.0)]], dtype=torch.float64))[0, 1]
    res = articu_ops.icp_multiscale(rear, front, init, (1.0, 0.5, 0.2, 0.1), normal_knn=KNN)
    rot, trans = pose_error(ref_T_body[1], res.target_T_source)
    # Sensors 5 m apart see different faces of the scene: 32-beam rings then match across
    # edges, which biases even noise-free data by ~0.18 deg / 1.8 cm (0.15 deg / 1.5 cm without
    # the target plane test: the remaining bias is source points at edges matched onto a
    # neighbouring flat face, which a target-side test cannot see; the noisy tolerance).
    tol = (0.25, 0.025)
    assert rot < tol[0] and trans < tol[1], (rot, trans)
    angles, gap = articulation_angles(res.target_T_source, rig.joints[0])
    assert abs(math.degrees(float(angles[0])) - 12.0) < tol[0] and float(gap) < tol[1]


def test_kabsch_closed_form_on_exact_correspondences(lidar_pose, scene):
    """Same samples in both clouds: ICP's answer equals the Procrustes/Kabsch solution of the
    (here known) correspondences, which is the true transform."""
    tgt = lidar_sweep(scene, lidar_pose, azimuth_steps=1024)
    D = perturbation(3, max_deg=3.0, max_m=0.3)
    src = transform_points(torch.linalg.inv(D), tgt)
    res = articu_ops.icp_point_to_plane(src, tgt, None, 1.0, 50)
    # Kabsch: R = V diag(1, 1, det) U^T of the centred cross-covariance.
    ms, mt = src.mean(0), tgt.mean(0)
    U, _, Vh = torch.linalg.svd((src - ms).T @ (tgt - mt))
    S = torch.diag(torch.tensor([1.0, 1.0, float(torch.det(Vh.T @ U.T))], dtype=torch.float64))
    R = Vh.T @ S @ U.T
    kabsch = make_pose(R, mt - R @ ms)
    torch.testing.assert_close(res.target_T_source, kabsch, atol=1e-7, rtol=0)
    assert res.fitness == 1.0 and res.inlier_rmse < 1e-7


def test_fitness_and_rmse_match_their_definition(scene, lidar_pose):
    src, tgt = partial_pair(scene, lidar_pose, perturbation(4, 2.0, 0.2), noise=0.01, seed=4, outliers=0.05)
    src, tgt = src[::8], tgt[::4]
    res = articu_ops.icp_point_to_plane(src, tgt, None, 0.5, 20)
    d = torch.cdist(transform_points(res.target_T_source, src), tgt).min(1).values   # brute-force nearest
    inl = d <= 0.5
    assert res.fitness == pytest.approx(float(inl.double().mean()), abs=1e-12)
    assert res.inlier_rmse == pytest.approx(float(d[inl].pow(2).mean().sqrt()), rel=1e-9)


def test_result_does_not_depend_on_thread_count(scene, lidar_pose):
    src, tgt = partial_pair(scene, lidar_pose, perturbation(5, 5.0, 0.5), noise=0.02, seed=5)
    before = torch.get_num_threads()
    try:
        out = []
        for n in (1, 2, 3):
            torch.set_num_threads(n)
            out.append(articu_ops.icp_point_to_plane(src, tgt, None, 1.0, 15))
    finally:
        torch.set_num_threads(before)
    for r in out[1:]:
        assert torch.equal(r.target_T_source, out[0].target_T_source)
        assert (r.fitness, r.inlier_rmse, r.iterations) == (out[0].fitness, out[0].inlier_rmse, out[0].iterations)


def test_trimming_and_kernels_handle_outliers(scene, lidar_pose):
    D = perturbation(6, 4.0, 0.4)
    src, tgt = partial_pair(scene, lidar_pose, D, noise=0.01, seed=6, outliers=0.3)
    for kw in (dict(robust_kernel="none", trim_fraction=0.3), dict(robust_kernel="huber", kernel_scale=0.05),
               dict(robust_kernel="cauchy", kernel_scale=0.05), dict(robust_kernel="tukey")):
        rot, trans = pose_error(D, articu_ops.icp_multiscale(src, tgt, None, SCHEDULE, normal_knn=KNN, **kw).target_T_source)
        # 1 cm noise, 30% outliers: measured 0.07-0.29 deg / 1.0-1.9 cm (0.07-0.23 deg / 0.9-1.5 cm
        # without the plane test: at this draw it costs ~0.06 deg; over 8 other 1 cm draws it helps on 6).
        assert rot < 0.35 and trans < 0.025, (kw, rot, trans)


def test_normals_against_planes_and_degenerate_neighbourhoods():
    g = torch.Generator().manual_seed(0)
    n = torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64)
    n = n / n.norm()
    a = torch.linalg.svd(n[None]).Vh[1:]                           # two in-plane axes
    pts = (torch.rand(500, 2, generator=g, dtype=torch.float64) * 4) @ a + 2 * n
    N = articu_ops.estimate_normals(pts, 12)
    torch.testing.assert_close((N @ n).abs(), torch.ones(500, dtype=torch.float64), atol=1e-9, rtol=0)
    line = torch.linspace(0, 1, 30, dtype=torch.float64)[:, None] * torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64)
    assert articu_ops.estimate_normals(line, 5).abs().max() == 0   # collinear: no plane, zero normal


def _plane_rms_reference(pts, knn):
    """Brute-force k-NN plane fits: (normal, RMS distance from the fitted plane) per point."""
    idx = torch.cdist(pts, pts).topk(knn, largest=False).indices
    nb = pts[idx] - pts[idx].mean(1, keepdim=True)
    ev, V = torch.linalg.eigh(nb.transpose(1, 2) @ nb)
    return V[:, :, 0], (ev[:, 0].clamp(min=0) / knn).sqrt()


def test_plane_test_zeroes_normals_of_edges_and_keeps_faces():
    """A box corner (three faces, 2 cm grid, 5 mm noise): against brute-force plane fits, the
    normals kept are exactly those whose RMS is within max(floor, factor * median), equal to
    the untested ones there; the zeroed ones lie on the edges; the test off changes nothing."""
    g = torch.Generator().manual_seed(1)
    u = torch.arange(0, 1.0, 0.02, dtype=torch.float64)
    a, b = [t.reshape(-1) for t in torch.meshgrid(u, u, indexing="ij")]
    z = torch.zeros_like(a)
    pts = torch.cat([torch.stack(f, 1) for f in ((a, b, z), (a, z, b), (z, a, b))])
    pts = pts + 0.005 * torch.randn(pts.shape, generator=g, dtype=torch.float64)
    knn = 20
    ref_n, rms = _plane_rms_reference(pts, knn)
    plain = articu_ops.estimate_normals(pts, knn)
    torch.testing.assert_close((plain * ref_n).sum(1).abs(), torch.ones(len(pts), dtype=torch.float64),
                               atol=1e-6, rtol=0)
    for floor, factor in ((0.0, 2.0), (0.01, 0.0), (0.012, 1.0)):   # each above the noise (median ~4.6 mm)
        got = articu_ops.estimate_normals(pts, knn, max_plane_rms=floor, plane_rms_factor=factor)
        threshold = max(floor, factor * float(rms.sort().values[(len(rms) - 1) // 2]))
        keep = rms <= threshold
        near_tie = (rms - threshold).abs() < 1e-9
        zeroed = got.abs().sum(1) == 0
        assert torch.equal(zeroed[~near_tie], ~keep[~near_tie]), (floor, factor)
        assert torch.equal(got[~zeroed], plain[~zeroed])
        if 0 < keep.double().mean() < 1:
            # What it drops is near an edge (two coordinates close to 0), what it keeps mostly is not.
            edge_dist = pts.abs().sort(1).values[:, 1]
            assert edge_dist[zeroed].median() < 0.06 < edge_dist[~zeroed].median(), (floor, factor)
    assert torch.equal(articu_ops.estimate_normals(pts, knn, 0.0, 0.0, 0.0), plain)


def test_zero_normals_constrain_nothing(scene, lidar_pose):
    """A target normal of zero leaves its match out of the normal equations but not out of
    the fitness: the same registration with those target points' normals zeroed by hand
    equals one whose plane test zeroes them."""
    src, tgt = partial_pair(scene, lidar_pose, perturbation(3, 3.0, 0.3), noise=0.01, seed=3)
    src, tgt = src[::4], tgt[::2]
    tested = articu_ops.estimate_normals(tgt, KNN, max_plane_rms=0.002, plane_rms_factor=2.0)
    by_hand = articu_ops.estimate_normals(tgt, KNN)
    by_hand[tested.abs().sum(1) == 0] = 0
    assert 0 < int((by_hand.abs().sum(1) == 0).sum()) < len(tgt) // 2
    a = articu_ops.icp_point_to_plane(src, tgt, None, 0.5, 20, target_normals=by_hand)
    b = articu_ops.icp_point_to_plane(src, tgt, None, 0.5, 20, normal_knn=KNN)   # default plane test inside
    assert torch.equal(a.target_T_source, b.target_T_source) and (a.fitness, a.iterations) == (b.fitness, b.iterations)
    d = torch.cdist(transform_points(a.target_T_source, src), tgt).min(1).values
    assert a.fitness == pytest.approx(float((d <= 0.5).double().mean()), abs=1e-12)


def test_bad_input_gives_clear_errors():
    pts = torch.rand(50, 3, dtype=torch.float64)
    op = articu_ops.icp_point_to_plane
    with pytest.raises(RuntimeError, match=r"argument 'source' must have shape \(N, 3\), got \[50, 2\]"):
        op(pts[:, :2], pts)
    with pytest.raises(RuntimeError, match="argument 'target' must be float32 or float64"):
        op(pts, pts.int())
    with pytest.raises(RuntimeError, match=r"'init_target_T_source' must have shape \(4, 4\)"):
        op(pts, pts, torch.eye(3, dtype=torch.float64))
    with pytest.raises(RuntimeError, match="must be a rigid transform"):
        op(pts, pts, 2 * torch.eye(4, dtype=torch.float64))
    with pytest.raises(RuntimeError, match="'max_correspondence_distance' must be a positive distance"):
        op(pts, pts, None, 0.0)
    with pytest.raises(RuntimeError, match="'robust_kernel' must be one of 'none', 'huber', 'tukey', 'cauchy', got 'welsch'"):
        op(pts, pts, robust_kernel="welsch")
    with pytest.raises(RuntimeError, match=r"'trim_fraction' must be in \[0, 1\)"):
        op(pts, pts, trim_fraction=1.0)
    with pytest.raises(RuntimeError, match="'normal_knn' must be in"):
        op(pts, pts, normal_knn=2)
    with pytest.raises(RuntimeError, match=r"'target_normals' must have shape \(M, 3\) with M = 50"):
        op(pts, pts, target_normals=pts[:10])
    with pytest.raises(RuntimeError, match="'target' needs at least 3 points"):
        op(pts, pts[:2])
    with pytest.raises(RuntimeError, match="estimate_normals: argument 'knn' must be in"):
        articu_ops.estimate_normals(pts, 100)
    with pytest.raises(RuntimeError, match="argument 'max_plane_rms' must be a distance >= 0"):
        op(pts, pts, max_plane_rms=-0.01)
    with pytest.raises(RuntimeError, match="argument 'plane_rms_factor' must be >= 0"):
        articu_ops.estimate_normals(pts, 10, plane_rms_factor=float("nan"))
    if torch.cuda.is_available():
        with pytest.raises(ValueError, match="CPU only: argument 'source' is on cuda"):
            op(pts.cuda(), pts)


def test_empty_source_and_zero_iterations():
    tgt = torch.rand(100, 3, dtype=torch.float64)
    res = articu_ops.icp_point_to_plane(torch.zeros(0, 3, dtype=torch.float64), tgt)
    assert res.fitness == 0.0 and res.iterations == 0
    init = make_pose(rotation(torch.tensor([[0.0, 0.0, 0.2]], dtype=torch.float64))[0],
                     torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
    res = articu_ops.icp_point_to_plane(tgt, tgt, init, 0.5, 0)
    torch.testing.assert_close(res.target_T_source, init)
    assert res.iterations == 0


# ---------------------------------------------------------------- Open3D as an oracle

@pytest.fixture(scope="module")
def o3d():
    return pytest.importorskip("open3d", reason="open3d (test-only oracle) is not installed")


def _o3d_cloud(o3d, p, normals=None):
    import numpy as np

    c = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p.numpy()))
    if normals is not None:
        c.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals.numpy()))
    return c


def test_normals_agree_with_open3d(o3d, scene, lidar_pose):
    import numpy as np

    pts = lidar_sweep(scene, lidar_pose, azimuth_steps=1024, range_noise=0.01)
    c = _o3d_cloud(o3d, pts)
    c.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
    theirs = torch.from_numpy(np.asarray(c.normals).copy())
    ours = articu_ops.estimate_normals(pts, 20)
    assert (ours * theirs).sum(1).abs().min() > 1 - 1e-6


@pytest.mark.parametrize("kernel,gate", [("tukey", 1.0), ("none", 0.5), ("huber", 0.3)])
def test_agrees_with_open3d_point_to_plane_icp(o3d, scene, lidar_pose, kernel, gate):
    import numpy as np

    reg = o3d.pipelines.registration
    src, tgt = partial_pair(scene, lidar_pose, perturbation(7, 4.0, 0.5), noise=0.02, seed=7)
    normals = articu_ops.estimate_normals(tgt, 20)   # the same normals for both, so ICP itself is compared
    k = gate if kernel == "tukey" else 0.05
    loss = {"tukey": reg.TukeyLoss(k=k), "none": reg.L2Loss(), "huber": reg.HuberLoss(k=k)}[kernel]
    theirs = reg.registration_icp(_o3d_cloud(o3d, src), _o3d_cloud(o3d, tgt, normals), gate, np.eye(4),
                                  reg.TransformationEstimationPointToPlane(loss),
                                  reg.ICPConvergenceCriteria(relative_fitness=1e-9, relative_rmse=1e-9, max_iteration=60))
    ours = articu_ops.icp_point_to_plane(src, tgt, None, gate, 60, 1e-9, 1e-9, kernel, k, target_normals=normals)
    rot, trans = pose_error(torch.from_numpy(np.asarray(theirs.transformation).copy()), ours.target_T_source)
    assert rot < 1e-4 and trans < 1e-5, (rot, trans)
    assert ours.fitness == pytest.approx(theirs.fitness, abs=1e-4)
    assert ours.inlier_rmse == pytest.approx(theirs.inlier_rmse, rel=1e-4)
