#include "hsurf/smoothing.hpp"

#include <Eigen/Core>
#include <Eigen/Dense>
#include <Eigen/Eigenvalues>
#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

#include "hsurf/errors.hpp"
#include "hsurf/parallel.hpp"

namespace hsurf {
namespace {

// Ridge weight lambda of the linear fit's slopes (smoothing.hpp), relative to the weight sum.
constexpr double kSlopeRidge = 1e-3;

// Weight of neighbour j (signed: the sign aligns n_j with n_q), as in smoothing.hpp.
inline float neighbour_weight(float cosine, float d2, float r2, float inv_scale) {
  const float t = r2 > 0.0f ? d2 / r2 : 0.0f;  // (d / r)^2
  const float a = (1.0f - std::abs(cosine)) * inv_scale;
  const float w = std::exp(-2.0f * t - a * a);
  return cosine < 0.0f ? -w : w;
}

// sum_j w_j n_j over the known neighbours (not normalised).
Eigen::Vector3f weighted_mean(const float* normals, const Eigen::Vector3f& own,
                              const uint32_t* nbr, const float* d2, int k, float inv_scale) {
  const float r2 = d2[k - 1];
  Eigen::Vector3f sum = Eigen::Vector3f::Zero();
  for (int j = 0; j < k; ++j) {
    const Eigen::Map<const Eigen::Vector3f> other(normals + int64_t{nbr[j]} * 3);
    if (!other.allFinite()) continue;
    sum += neighbour_weight(own.dot(other), d2[j], r2, inv_scale) * other;
  }
  return sum;
}

// Intercept a of the weighted linear fit n(u, v) ~ a + b u + c v (not normalised); falls back
// to the weighted mean where the system cannot be solved.
Eigen::Vector3f linear_fit(const float* points, const float* normals, int64_t q,
                           const uint32_t* nbr, const float* d2, int k, float inv_scale) {
  const Eigen::Map<const Eigen::Vector3f> own(normals + q * 3);
  const Eigen::Map<const Eigen::Vector3f> origin(points + q * 3);
  // Tangent basis of the point's own normal.
  const Eigen::Vector3f helper =
      std::abs(own[0]) < 0.9f ? Eigen::Vector3f::UnitX() : Eigen::Vector3f::UnitY();
  const Eigen::Vector3f t1 = own.cross(helper).normalized();
  const Eigen::Vector3f t2 = own.cross(t1);
  const float r2 = d2[k - 1];
  const float inv_r = r2 > 0.0f ? 1.0f / std::sqrt(r2) : 0.0f;
  Eigen::Matrix3d normal = Eigen::Matrix3d::Zero();  // sum |w| x x^T, x = (1, u, v)
  Eigen::Matrix3d rhs = Eigen::Matrix3d::Zero();     // sum |w| x y^T, y = sign(c) n_j
  for (int j = 0; j < k; ++j) {
    const Eigen::Map<const Eigen::Vector3f> other(normals + int64_t{nbr[j]} * 3);
    if (!other.allFinite()) continue;
    const float w = neighbour_weight(own.dot(other), d2[j], r2, inv_scale);
    const Eigen::Vector3f offset =
        (Eigen::Map<const Eigen::Vector3f>(points + int64_t{nbr[j]} * 3) - origin) * inv_r;
    const Eigen::Vector3d x(1.0, offset.dot(t1), offset.dot(t2));
    const double a = std::abs(w);
    normal.noalias() += a * x * x.transpose();
    rhs.noalias() += x * (double(w) * other.cast<double>()).transpose();
  }
  const Eigen::Vector3f mean = rhs.row(0).transpose().cast<float>();  // sum_j w_j n_j
  const double total = normal(0, 0);
  if (!(total > 0.0)) return mean;
  normal(1, 1) += kSlopeRidge * total;
  normal(2, 2) += kSlopeRidge * total;
  const Eigen::Vector3d intercept = normal.ldlt().solve(rhs).row(0).transpose();
  return intercept.allFinite() ? intercept.cast<float>() : mean;
}

}  // namespace

float local_noise(const float* points, const uint32_t* nbr, const float* d2, int count) {
  count = std::min(count, kNoiseNeighbors);
  if (count < 7) return 0.0f;
  double spacing = 0.0;
  for (int j = 1; j < count; ++j) spacing += std::sqrt(double(d2[j]));
  spacing /= count - 1;
  if (!(spacing > 0.0)) return 0.0f;
  // Fixed maximum sizes: the matrices live on the stack, no allocation per point.
  using Offsets = Eigen::Matrix<double, 3, Eigen::Dynamic, Eigen::ColMajor, 3, kNoiseNeighbors>;
  using Terms = Eigen::Matrix<double, 6, Eigen::Dynamic, Eigen::ColMajor, 6, kNoiseNeighbors>;
  using Heights = Eigen::Matrix<double, Eigen::Dynamic, 1, Eigen::ColMajor, kNoiseNeighbors, 1>;
  // Offsets from the centroid in units of the spacing, so that the fit is scale-free.
  Offsets offsets(3, count);
  for (int j = 0; j < count; ++j)
    offsets.col(j) = Eigen::Map<const Eigen::Vector3f>(points + int64_t{nbr[j]} * 3).cast<double>();
  const Eigen::Vector3d centroid = offsets.rowwise().mean();
  offsets = (offsets.colwise() - centroid) / spacing;
  const Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> frame(offsets * offsets.transpose());
  const Eigen::Matrix3d axes = frame.eigenvectors();  // ascending: column 0 is the normal
  Heights height(count);
  Terms terms(6, count);
  for (int j = 0; j < count; ++j) {
    const Eigen::Vector3d local = axes.transpose() * offsets.col(j);
    const double u = local[2], v = local[1];
    terms.col(j) << u * u, u * v, v * v, u, v, 1.0;
    height[j] = local[0];
  }
  Eigen::Matrix<double, 6, 6> normal = terms * terms.transpose();
  const Eigen::Matrix<double, 6, 1> rhs = terms * height;
  // A tiny ridge keeps the system solvable when the points lie on a line (a LiDAR ring).
  normal.diagonal().array() += 1e-9 * normal.trace();
  const Eigen::Matrix<double, 6, 1> coef = normal.ldlt().solve(rhs);
  if (!coef.allFinite()) return 0.0f;
  const double residual = (height.transpose() - coef.transpose() * terms).squaredNorm() / count;
  return static_cast<float>(std::sqrt(residual));
}

int adaptive_neighbors(float noise, int min_neighbors, int neighbors) {
  if (min_neighbors <= 1 || min_neighbors >= neighbors) return neighbors;
  const float t = std::clamp((noise - kNoiseLow) / (kNoiseHigh - kNoiseLow), 0.0f, 1.0f);
  const double k = min_neighbors * std::pow(double(neighbors) / min_neighbors, double(t));
  return std::clamp(static_cast<int>(std::lround(k)), min_neighbors, neighbors);
}

void local_noise(const KnnIndex& index, const int64_t* targets, int64_t count, float* out,
                 int threads, const RunControl* control) {
  const int64_t n = index.cloud().size();
  const int64_t total = targets ? count : n;
  const int k = static_cast<int>(std::min<int64_t>(kNoiseNeighbors, n));
  if (total == 0 || k < 1) return;
  const float* points = index.cloud().local();
  constexpr int64_t kChunk = 4096;
  parallel_for((total + kChunk - 1) / kChunk, threads, [&](int64_t first, int64_t last) {
    std::vector<uint32_t> nbr(static_cast<size_t>(k));
    std::vector<float> d2(nbr.size());
    for (int64_t c = first; c < last; ++c) {
      const int64_t end = std::min(total, (c + 1) * kChunk);
      for (int64_t r = c * kChunk; r < end; ++r) {
        if (control) control->check();  // per point: a row of a large k takes milliseconds
        index.query_one(targets ? targets[r] : r, k, nbr.data(), d2.data());
        out[r] = local_noise(points, nbr.data(), d2.data(), k);
      }
    }
  });
}

void smooth_normals(const KnnIndex& index, const float* normals, const int64_t* targets,
                    int64_t count, const SmoothingOptions& options, float* out, int threads,
                    const RunControl* control) {
  const int64_t n = index.cloud().size();
  const int64_t total = targets ? count : n;
  if (!(options.angle_scale > 0.0f) || !std::isfinite(options.angle_scale))
    throw InputError("smoothing: angle_scale must be a positive number");
  if (options.neighbors < 0) throw InputError("smoothing: neighbors must be >= 0");
  if (options.min_neighbors < 0) throw InputError("smoothing: min_neighbors must be >= 0");
  const int k = static_cast<int>(std::min<int64_t>(options.neighbors, n));
  const bool adaptive = options.min_neighbors > 1 && options.min_neighbors < k;
  const float nan = std::numeric_limits<float>::quiet_NaN();
  const float inv_scale = 1.0f / options.angle_scale;
  const float* points = index.cloud().local();
  constexpr int64_t kChunk = 4096;
  const int64_t chunks = (total + kChunk - 1) / kChunk;
  parallel_for(chunks, threads, [&](int64_t first, int64_t last) {
    std::vector<uint32_t> nbr(static_cast<size_t>(std::max(k, 1)));
    std::vector<float> d2(nbr.size());
    for (int64_t c = first; c < last; ++c) {
      const int64_t end = std::min(total, (c + 1) * kChunk);
      for (int64_t r = c * kChunk; r < end; ++r) {
        if (control) control->check();  // per point: a row of a large k takes milliseconds
        const int64_t q = targets ? targets[r] : r;
        const Eigen::Map<const Eigen::Vector3f> own(normals + q * 3);
        float* dst = out + r * 3;
        if (!own.allFinite()) {
          dst[0] = dst[1] = dst[2] = nan;
          continue;
        }
        if (k <= 1) {
          dst[0] = own[0], dst[1] = own[1], dst[2] = own[2];
          continue;
        }
        index.query_one(q, k, nbr.data(), d2.data());
        const int used =
            adaptive ? adaptive_neighbors(local_noise(points, nbr.data(), d2.data(),
                                                      std::min(k, kNoiseNeighbors)),
                                          options.min_neighbors, k)
                     : k;
        const Eigen::Vector3f sum = options.fit == SmoothingFit::Linear
                                        ? linear_fit(points, normals, q, nbr.data(), d2.data(),
                                                     used, inv_scale)
                                        : weighted_mean(normals, own, nbr.data(), d2.data(),
                                                        used, inv_scale);
        const float len = sum.norm();
        if (len > 1e-20f && std::isfinite(len)) {
          dst[0] = sum[0] / len, dst[1] = sum[1] / len, dst[2] = sum[2] / len;
        } else {
          dst[0] = own[0], dst[1] = own[1], dst[2] = own[2];
        }
      }
    }
  });
}

}  // namespace hsurf
