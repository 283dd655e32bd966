// CPU kernels of articu::icp_point_to_plane and articu::estimate_normals: a
// nanoflann KD-tree over the target cloud, at::parallel_for over fixed blocks
// of points. Block partial sums are merged in block order, so the result does
// not depend on the thread count.
#include "articu/icp.h"
#include "articu/icp_host.h"
#include "articu/ops.h"

#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>
#include <nanoflann.hpp>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <limits>
#include <vector>

namespace articu {
namespace {

#if NANOFLANN_VERSION >= 0x150
using SearchParams = nanoflann::SearchParameters;
#else
using SearchParams = nanoflann::SearchParams;
#endif

constexpr int64_t kBlock = 1024;  // points per parallel work item and per partial sum
constexpr size_t kLeaf = 20;      // KD-tree leaf size

// nanoflann dataset adaptor over a row-major (N, 3) array.
struct Cloud {
  const double* pts;
  size_t n;
  size_t kdtree_get_point_count() const { return n; }
  double kdtree_get_pt(size_t i, size_t d) const { return pts[3 * i + d]; }
  template <class BBox>
  bool kdtree_get_bbox(BBox&) const {
    return false;
  }
};
using Tree = nanoflann::KDTreeSingleIndexAdaptor<nanoflann::L2_Simple_Adaptor<double, Cloud>, Cloud, 3, uint32_t>;

// Nearest neighbour closer than a bound: the tree prunes every branch beyond
// the bound instead of finding far neighbours and rejecting them. Seeded with a
// known candidate (the previous iteration's match) the bound starts tight.
class NearestWithin {
 public:
  explicit NearestWithin(double bound_sq, int64_t idx = -1) : best_(bound_sq), idx_(idx) {}
  bool full() const { return true; }
  double worstDist() const { return best_; }
  bool addPoint(double d, uint32_t i) {
    if (d < best_) {
      best_ = d;
      idx_ = static_cast<int64_t>(i);
    }
    return true;
  }
  int64_t index() const { return idx_; }
  double dist_sq() const { return best_; }

 private:
  double best_;
  int64_t idx_;
};

int64_t n_blocks(int64_t n) { return (n + kBlock - 1) / kBlock; }

// Runs f(block) for blocks 0..nb-1 on torch's threads. Blocks are claimed one
// at a time, so a thread the OS parks (a loaded host) delays the others less
// than a static split would; every block writes only its own slot, so results
// do not depend on who ran it.
template <class F>
void parallel_blocks(int64_t nb, const F& f) {
  const int64_t nt = std::min<int64_t>(at::get_num_threads(), nb);
  if (nt <= 1) {
    for (int64_t b = 0; b < nb; ++b) f(b);
    return;
  }
  std::atomic<int64_t> next{0};
  at::parallel_for(0, nt, 1, [&](int64_t, int64_t) {
    for (int64_t b = next.fetch_add(1); b < nb; b = next.fetch_add(1)) f(b);
  });
}

// Unit normals from the k nearest neighbours' covariance (smallest eigenvector);
// zero where the neighbourhood is (close to) a line: middle / largest eigenvalue
// at most min_ratio (and always at rank < 2), where no plane is defined.
// Plane test (on unless `plane` is all zero): zero also where the RMS distance
// of the neighbourhood from its fitted plane, sqrt(lambda_min / k), exceeds
// max(plane.max_rms, plane.factor * its median over the defined normals). Such
// neighbourhoods straddle an edge, a corner or a curved surface: their normal
// is a blend that belongs to no surface and biases point-to-plane residuals.
struct PlaneTest {
  double max_rms = 0, factor = 0;
  bool on() const { return max_rms > 0 || factor > 0; }
};

void estimate_normals_into(const Tree& tree, const double* pts, int64_t n, int64_t knn, double min_ratio,
                           const PlaneTest& plane, double* out) {
  std::vector<double> rms(plane.on() ? n : 0);
  parallel_blocks(n_blocks(n), [&](int64_t b) {
    std::vector<uint32_t> idx(knn);
    std::vector<double> d2(knn);
    for (int64_t i = b * kBlock; i < std::min(n, (b + 1) * kBlock); ++i) {
      nanoflann::KNNResultSet<double, uint32_t> rs(knn);
      rs.init(idx.data(), d2.data());
      tree.findNeighbors(rs, pts + 3 * i, SearchParams());
      const size_t k = rs.size();
      Eigen::Vector3d mean = Eigen::Vector3d::Zero();
      for (size_t j = 0; j < k; ++j) mean += Eigen::Map<const Eigen::Vector3d>(pts + 3 * idx[j]);
      mean /= static_cast<double>(k);
      Eigen::Matrix3d C = Eigen::Matrix3d::Zero();
      for (size_t j = 0; j < k; ++j) {
        const Eigen::Vector3d d = Eigen::Map<const Eigen::Vector3d>(pts + 3 * idx[j]) - mean;
        C.noalias() += d * d.transpose();
      }
      Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> es;
      es.computeDirect(C);
      const Eigen::Vector3d ev = es.eigenvalues();  // ascending
      Eigen::Map<Eigen::Vector3d> nrm(out + 3 * i);
      if (!(ev(1) > std::max(min_ratio, 1e-8) * std::max(ev(2), 1e-300))) {  // 1e-8: rounding of exact lines
        nrm.setZero();
        if (plane.on()) rms[i] = -1;  // no normal: not part of the median
      } else {
        nrm = es.eigenvectors().col(0).normalized();
        if (plane.on()) rms[i] = std::sqrt(std::max(ev(0), 0.0) / static_cast<double>(k));
      }
    }
  });
  if (!plane.on()) return;
  double threshold = plane.max_rms;
  if (plane.factor > 0) {
    std::vector<double> defined;
    defined.reserve(n);
    for (double r : rms)
      if (r >= 0) defined.push_back(r);
    if (!defined.empty()) {
      auto mid = defined.begin() + (defined.size() - 1) / 2;  // lower median: deterministic, no averaging
      std::nth_element(defined.begin(), mid, defined.end());
      threshold = std::max(threshold, plane.factor * *mid);
    }
  }
  for (int64_t i = 0; i < n; ++i)
    if (rms[i] > threshold) Eigen::Map<Eigen::Vector3d>(out + 3 * i).setZero();
}

struct BlockSums {
  int64_t count = 0;
  double d2 = 0;
  icp::NormalEquations eq;
};

struct Weighting {
  icp::Kernel kernel;
  double scale;
  double trim_threshold;  // |residual| above it gets no weight
};

inline bool has_normal(const double* n) { return n[0] != 0 || n[1] != 0 || n[2] != 0; }

// Weighted point-to-plane normal-equation term of one correspondence.
inline void add_term(icp::NormalEquations& eq, const double* p, const double* n, double r, const Weighting& w) {
  if (std::abs(r) > w.trim_threshold) return;
  if (!has_normal(n)) return;  // no plane at the match: no constraint
  const double wt = icp::robust_weight(w.kernel, r, w.scale);
  if (wt > 0) eq.add(Eigen::Map<const Eigen::Vector3d>(p), Eigen::Map<const Eigen::Vector3d>(n), r, wt);
}

// Correspondences of the source under T: the nearest target point within the
// gate, the point-to-plane residual and the transformed source point. With
// `fused` weighting the normal equations of these correspondences are summed in
// the same pass (one parallel region per iteration instead of two).
BlockSums correspond(const Tree& tree, const double* src, int64_t n, const Eigen::Matrix4d& T, double max_d2,
                     const double* tgt, const double* nrm, int64_t* corr, double* res, double* moved,
                     const Weighting* fused) {
  const Eigen::Matrix3d R = T.topLeftCorner<3, 3>();
  const Eigen::Vector3d t = T.topRightCorner<3, 1>();
  std::vector<BlockSums> sums(n_blocks(n));
  parallel_blocks(n_blocks(n), [&](int64_t b) {
    BlockSums s;
    for (int64_t i = b * kBlock; i < std::min(n, (b + 1) * kBlock); ++i) {
      Eigen::Map<Eigen::Vector3d> p(moved + 3 * i);
      p = R * Eigen::Map<const Eigen::Vector3d>(src + 3 * i) + t;
      // Points move little between iterations: last match's distance bounds the
      // search (exact: only strictly closer points replace it).
      const int64_t prev = corr[i];
      double seed_d2 = max_d2;
      if (prev >= 0) {
        const double d2 = (p - Eigen::Map<const Eigen::Vector3d>(tgt + 3 * prev)).squaredNorm();
        if (d2 < max_d2) seed_d2 = d2;
      }
      NearestWithin rs(seed_d2, seed_d2 < max_d2 ? prev : -1);
      tree.findNeighbors(rs, p.data(), SearchParams());
      corr[i] = rs.index();
      if (rs.index() >= 0) {
        const Eigen::Map<const Eigen::Vector3d> q(tgt + 3 * rs.index()), nq(nrm + 3 * rs.index());
        res[i] = nq.dot(p - q);
        s.count += 1;
        s.d2 += rs.dist_sq();
        if (fused) add_term(s.eq, p.data(), nrm + 3 * rs.index(), res[i], *fused);
      }
    }
    sums[b] = s;
  });
  BlockSums total;
  for (const auto& s : sums) {
    total.count += s.count;
    total.d2 += s.d2;
    total.eq.merge(s.eq);
  }
  return total;
}

// Normal equations of the current correspondences (the trimmed case, whose
// threshold needs every residual first).
icp::NormalEquations accumulate(int64_t n, const int64_t* corr, const double* res, const double* moved,
                                const double* nrm, const Weighting& w) {
  std::vector<icp::NormalEquations> parts(n_blocks(n));
  parallel_blocks(n_blocks(n), [&](int64_t b) {
    icp::NormalEquations eq;
    for (int64_t i = b * kBlock; i < std::min(n, (b + 1) * kBlock); ++i)
      if (corr[i] >= 0) add_term(eq, moved + 3 * i, nrm + 3 * corr[i], res[i], w);
    parts[b] = eq;
  });
  icp::NormalEquations total;
  for (const auto& p : parts) total.merge(p);
  return total;
}

// |residual| below which (1 - trim) of the correspondences that constrain the pose (a
// target normal) lie; +inf without trimming. Matches without a normal have residual 0
// and would otherwise push the threshold down.
double trim_threshold(int64_t n, const int64_t* corr, const double* res, const double* nrm, double trim) {
  if (trim <= 0) return std::numeric_limits<double>::infinity();
  std::vector<double> a;
  a.reserve(n);
  for (int64_t i = 0; i < n; ++i)
    if (corr[i] >= 0 && has_normal(nrm + 3 * corr[i])) a.push_back(std::abs(res[i]));
  if (a.empty()) return std::numeric_limits<double>::infinity();
  const int64_t count = static_cast<int64_t>(a.size());
  const int64_t keep = std::max<int64_t>(1, static_cast<int64_t>(std::ceil((1.0 - trim) * count)));
  std::nth_element(a.begin(), a.begin() + (keep - 1), a.end());
  return a[keep - 1];
}

IcpOutputs icp_point_to_plane_cpu(const at::Tensor& source_in, const at::Tensor& target_in, const at::Tensor& init_in,
                                  double max_correspondence_distance, int64_t max_iterations, double relative_fitness,
                                  double relative_rmse, c10::string_view robust_kernel, double kernel_scale,
                                  double trim_fraction, int64_t normal_knn,
                                  const std::optional<at::Tensor>& target_normals_in, double max_plane_rms,
                                  double plane_rms_factor) {
  const auto in = detail::icp_inputs(source_in, target_in, init_in, max_correspondence_distance, max_iterations,
                                     relative_fitness, relative_rmse, robust_kernel, kernel_scale, trim_fraction,
                                     normal_knn, target_normals_in, max_plane_rms, plane_rms_factor);
  const int64_t N = in.source.size(0), M = in.target.size(0);
  const double* src = in.source.data_ptr<double>();
  const double* tgt = in.target.data_ptr<double>();
  Cloud cloud{tgt, static_cast<size_t>(M)};
  Tree tree(3, cloud, nanoflann::KDTreeSingleIndexAdaptorParams(kLeaf));

  at::Tensor normals = in.target_normals;
  if (!normals.defined()) {
    normals = at::empty({M, 3}, in.target.options());
    estimate_normals_into(tree, tgt, M, in.normal_knn, 0.0, PlaneTest{in.max_plane_rms, in.plane_rms_factor},
                          normals.data_ptr<double>());
  }
  const double* nrm = normals.data_ptr<double>();

  std::vector<int64_t> corr(N, -1);
  std::vector<double> res(N), moved(3 * N);
  const double max_d2 = in.max_distance * in.max_distance;
  const auto kernel = static_cast<icp::Kernel>(in.kernel);
  Eigen::Matrix4d T = in.init;

  auto stats = [&](const BlockSums& c) {
    const double fitness = N > 0 ? static_cast<double>(c.count) / N : 0.0;
    const double rmse = c.count > 0 ? std::sqrt(c.d2 / c.count) : 0.0;
    return std::make_pair(fitness, rmse);
  };
  const bool trimmed = in.trim_fraction > 0;
  const Weighting untrimmed{kernel, in.kernel_scale, std::numeric_limits<double>::infinity()};
  const Weighting* fused = trimmed ? nullptr : &untrimmed;
  auto c = correspond(tree, src, N, T, max_d2, tgt, nrm, corr.data(), res.data(), moved.data(), fused);
  auto [fitness, rmse] = stats(c);
  int64_t iterations = 0;
  for (int64_t it = 0; it < in.max_iterations && c.count >= 6; ++it) {
    icp::NormalEquations eq = c.eq;
    if (trimmed) {
      const Weighting w{kernel, in.kernel_scale, trim_threshold(N, corr.data(), res.data(), nrm, in.trim_fraction)};
      eq = accumulate(N, corr.data(), res.data(), moved.data(), nrm, w);
    }
    icp::Vec6 x;
    if (eq.weight <= 0 || !eq.solve(x)) break;  // no constraint left, or degenerate geometry
    T = icp::update_matrix(x) * T;
    iterations = it + 1;
    c = correspond(tree, src, N, T, max_d2, tgt, nrm, corr.data(), res.data(), moved.data(), fused);
    const auto [f, r] = stats(c);
    const bool converged = std::abs(f - fitness) < in.relative_fitness && std::abs(r - rmse) < in.relative_rmse;
    fitness = f;
    rmse = r;
    if (converged) break;
  }
  // Re-orthonormalise: many small left-multiplied updates accumulate rounding.
  Eigen::Matrix3d R = T.topLeftCorner<3, 3>();
  Eigen::JacobiSVD<Eigen::Matrix3d> svd(R, Eigen::ComputeFullU | Eigen::ComputeFullV);
  T.topLeftCorner<3, 3>() = svd.matrixU() * svd.matrixV().transpose();

  auto out = at::empty({4, 4}, in.source.options());
  auto acc = out.accessor<double, 2>();
  for (int r = 0; r < 4; ++r)
    for (int col = 0; col < 4; ++col) acc[r][col] = T(r, col);
  return {out, fitness, rmse, iterations};
}

at::Tensor estimate_normals_cpu(const at::Tensor& points_in, int64_t knn, double min_eigen_ratio, double max_plane_rms,
                                double plane_rms_factor) {
  const auto pts = detail::normals_inputs(points_in, knn, min_eigen_ratio, max_plane_rms, plane_rms_factor);
  const int64_t n = pts.size(0);
  Cloud cloud{pts.data_ptr<double>(), static_cast<size_t>(n)};
  Tree tree(3, cloud, nanoflann::KDTreeSingleIndexAdaptorParams(kLeaf));
  auto out = at::empty({n, 3}, pts.options());
  estimate_normals_into(tree, pts.data_ptr<double>(), n, knn, min_eigen_ratio,
                        PlaneTest{max_plane_rms, plane_rms_factor}, out.data_ptr<double>());
  return out;
}

}  // namespace
}  // namespace articu

TORCH_LIBRARY_IMPL(articu, CPU, m) {
  m.impl("icp_point_to_plane", &articu::icp_point_to_plane_cpu);
  m.impl("estimate_normals", &articu::estimate_normals_cpu);
}
