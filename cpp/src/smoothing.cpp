#include "hsurf/smoothing.hpp"

#include <Eigen/Core>
#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

#include "hsurf/errors.hpp"
#include "hsurf/parallel.hpp"

namespace hsurf {

void smooth_normals(const KnnIndex& index, const float* normals, const int64_t* targets,
                    int64_t count, const SmoothingOptions& options, float* out, int threads,
                    const RunControl* control) {
  const int64_t n = index.cloud().size();
  const int64_t total = targets ? count : n;
  if (!(options.angle_scale > 0.0f) || !std::isfinite(options.angle_scale))
    throw InputError("smoothing: angle_scale must be a positive number");
  if (options.neighbors < 0) throw InputError("smoothing: neighbors must be >= 0");
  const int k = static_cast<int>(std::min<int64_t>(options.neighbors, n));
  const float nan = std::numeric_limits<float>::quiet_NaN();
  const float inv_scale = 1.0f / options.angle_scale;
  constexpr int64_t kChunk = 4096;
  const int64_t chunks = (total + kChunk - 1) / kChunk;
  parallel_for(chunks, threads, [&](int64_t first, int64_t last) {
    std::vector<uint32_t> nbr(static_cast<size_t>(std::max(k, 1)));
    std::vector<float> d2(nbr.size());
    for (int64_t c = first; c < last; ++c) {
      if (control) control->check();
      const int64_t end = std::min(total, (c + 1) * kChunk);
      for (int64_t r = c * kChunk; r < end; ++r) {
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
        const float r2 = d2[static_cast<size_t>(k - 1)];
        Eigen::Vector3f sum = Eigen::Vector3f::Zero();
        for (int j = 0; j < k; ++j) {
          const Eigen::Map<const Eigen::Vector3f> other(normals + int64_t{nbr[j]} * 3);
          if (!other.allFinite()) continue;
          const float cosine = own.dot(other);
          const float t = r2 > 0.0f ? d2[j] / r2 : 0.0f;  // (d / r)^2
          const float a = (1.0f - std::abs(cosine)) * inv_scale;
          const float w = std::exp(-2.0f * t - a * a);
          sum += (cosine < 0.0f ? -w : w) * other;
        }
        const float len = sum.norm();
        if (len > 1e-20f && std::isfinite(len)) {
          sum /= len;
          dst[0] = sum[0], dst[1] = sum[1], dst[2] = sum[2];
        } else {
          dst[0] = own[0], dst[1] = own[1], dst[2] = own[2];
        }
      }
    }
  });
}

}  // namespace hsurf
