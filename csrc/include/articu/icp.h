// Point-to-plane ICP maths shared by the CPU kernel and its tests: robust
// weights, the per-correspondence normal-equation terms and the pose update.
// Host only (ICP runs on the CPU: it is a calibration step, not a training op).
#pragma once

#include <Eigen/Dense>

#include <cmath>
#include <cstdint>
#include <string>

namespace articu {
namespace icp {

enum class Kernel : int { L2 = 0, Huber = 1, Tukey = 2, Cauchy = 3 };

inline bool parse_kernel(const std::string& name, Kernel& out) {
  if (name == "none" || name == "l2") out = Kernel::L2;
  else if (name == "huber") out = Kernel::Huber;
  else if (name == "tukey") out = Kernel::Tukey;
  else if (name == "cauchy") out = Kernel::Cauchy;
  else return false;
  return true;
}

// IRLS weight of a residual r for kernel scale k (the same definitions as
// Open3D's robust kernels, so both minimise the same objective).
inline double robust_weight(Kernel kernel, double r, double k) {
  const double a = std::abs(r);
  switch (kernel) {
    case Kernel::Huber:
      return a <= k ? 1.0 : k / a;
    case Kernel::Tukey: {
      if (a > k) return 0.0;
      const double q = 1.0 - (r / k) * (r / k);
      return q * q;
    }
    case Kernel::Cauchy:
      return 1.0 / (1.0 + (r / k) * (r / k));
    case Kernel::L2:
    default:
      return 1.0;
  }
}

using Mat6 = Eigen::Matrix<double, 6, 6>;
using Vec6 = Eigen::Matrix<double, 6, 1>;

// Normal equations sum_k w_k J_k J_k^T x = -sum_k w_k J_k r_k of the point-to-plane
// residual r = n . (p - q) under a left update p -> exp(w^) p + v, J = [p x n; n].
struct NormalEquations {
  Mat6 A = Mat6::Zero();
  Vec6 b = Vec6::Zero();
  double weight = 0;  // sum of w, to detect an empty system

  void add(const Eigen::Vector3d& p, const Eigen::Vector3d& n, double r, double w) {
    Vec6 J;
    J.head<3>() = p.cross(n);
    J.tail<3>() = n;
    A.selfadjointView<Eigen::Upper>().rankUpdate(J, w);
    b += (w * r) * J;
    weight += w;
  }
  void merge(const NormalEquations& o) {
    A += o.A;
    b += o.b;
    weight += o.weight;
  }
  // The update [w; v] (rotation vector, translation); false if the system is singular.
  bool solve(Vec6& x) const {
    Mat6 full = A.selfadjointView<Eigen::Upper>();
    Eigen::LDLT<Mat6> ldlt(full);
    if (ldlt.info() != Eigen::Success) return false;
    x = ldlt.solve(-b);
    return x.allFinite() && ldlt.isPositive();
  }
};

// Rigid update [R(w) | v] with R(w) = exp(w^) (Rodrigues; exact for large angles too).
inline Eigen::Matrix4d update_matrix(const Vec6& x) {
  Eigen::Matrix4d T = Eigen::Matrix4d::Identity();
  const Eigen::Vector3d w = x.head<3>();
  const double theta = w.norm();
  if (theta > 0) T.topLeftCorner<3, 3>() = Eigen::AngleAxisd(theta, w / theta).toRotationMatrix();
  T.topRightCorner<3, 1>() = x.tail<3>();
  return T;
}

}  // namespace icp
}  // namespace articu
