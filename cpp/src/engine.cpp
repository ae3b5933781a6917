#include "hsurf/engine.hpp"

#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <limits>
#include <string>
#include <vector>

#include "hsurf/errors.hpp"
#include "hsurf/parallel.hpp"
#include "hsurf/patches.hpp"
#include "hsurf/smoothing.hpp"

namespace hsurf {

int64_t bytes_per_patch(const Model& model) {
  auto it = model.metadata().find("hsurf.bytes_per_patch");
  if (it != model.metadata().end()) {
    try {
      const long long v = std::stoll(it->second);
      if (v > 0) return v;
    } catch (const std::exception&) {
    }
  }
  return int64_t{model.patch_size()} * 16384;
}

int64_t choose_batch_size(const Model& model, const EngineOptions& options) {
  if (options.batch_size > 0) return std::min<int64_t>(options.batch_size, int64_t{1} << 20);
  if (options.memory_budget <= 0) throw InputError("memory budget must be positive");
  const int64_t per_patch = bytes_per_patch(model) + int64_t{model.patch_size()} * 3 * 4 * 2;
  // At most 256 patches a call, so progress and cancellation stay responsive with lean graphs.
  return std::clamp<int64_t>(options.memory_budget / per_patch, 1, 256);
}

Engine::Engine(std::shared_ptr<const Model> model, const EngineOptions& options)
    : model_(std::move(model)), options_(options) {
  if (!model_) throw InputError("engine needs a model");
  if (options_.threads < 1 || options_.threads > kMaxThreads)
    throw InputError("threads must be between 1 and " + std::to_string(kMaxThreads));
  if (options_.batch_size < 0) throw InputError("batch size must be >= 0 (0 = automatic)");
  batch_size_ = choose_batch_size(*model_, options_);
}

void Engine::estimate(const KnnIndex& index, const int64_t* queries, int64_t count,
                      float* normals, RunControl& control) const {
  const int64_t n = index.cloud().size();
  const int p = model_->patch_size();
  if (n < p)
    throw InputError("the cloud has " + std::to_string(n) + " points; this model needs at least " +
                     std::to_string(p) + " (its patch size)");
  const int64_t total = queries ? count : n;
  const int64_t bs = std::min(batch_size_, std::max<int64_t>(total, 1));
  std::vector<float> patches(static_cast<size_t>(bs * p * 3));
  std::vector<float> rotations(static_cast<size_t>(bs * 9));
  std::vector<float> scales(static_cast<size_t>(bs));
  std::vector<float> raw(static_cast<size_t>(bs * 3));
  std::vector<int64_t> ids(static_cast<size_t>(bs));
  const PatchOutput out{patches.data(), rotations.data(), scales.data(), nullptr};
  const float nan = std::numeric_limits<float>::quiet_NaN();

  for (int64_t start = 0; start < total; start += bs) {
    control.check();
    const int64_t b = std::min(bs, total - start);
    for (int64_t i = 0; i < b; ++i) ids[i] = queries ? queries[start + i] : start + i;
    extract_patches(index, ids.data(), b, p, out, options_.threads);
    model_->run(patches.data(), b, raw.data(), &control);
    for (int64_t i = 0; i < b; ++i) {
      const float* r = rotations.data() + i * 9;
      const float* v = raw.data() + i * 3;
      float* dst = normals + (start + i) * 3;
      double w[3];
      for (int row = 0; row < 3; ++row)
        w[row] = double{r[row * 3]} * v[0] + double{r[row * 3 + 1]} * v[1] +
                 double{r[row * 3 + 2]} * v[2];
      const double len = std::sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
      if (scales[i] > 0.0f && std::isfinite(len) && len > 1e-20) {
        for (int c = 0; c < 3; ++c) dst[c] = static_cast<float>(w[c] / len);
      } else {
        dst[0] = dst[1] = dst[2] = nan;
      }
    }
    control.add_done(b);
  }
}

void Engine::estimate_fast(const KnnIndex& index, const int64_t* queries, int64_t count,
                           float* normals, const FastOptions& fast, RunControl& control) const {
  const int64_t n = index.cloud().size();
  const int64_t total = queries ? count : n;
  if (fast.smoothing < 0) throw InputError("fast mode: smoothing must be >= 0");
  if (fast.smoothing_min < 0) throw InputError("fast mode: smoothing_min must be >= 0");
  if (!(fast.smoothing_angle_scale > 0.0f) || !std::isfinite(fast.smoothing_angle_scale))
    throw InputError("fast mode: smoothing_angle_scale must be a positive number");
  // Without smoothing, or where merge_fast() returns at once or throws.
  if (fast.smoothing <= 1 || total == 0 || n < model_->patch_size() ||
      model_->point_normals() <= 0) {
    merge_fast(index, queries, count, normals, fast, control, total);
    return;
  }
  const int k = static_cast<int>(std::min<int64_t>(fast.smoothing, n));
  const float nan = std::numeric_limits<float>::quiet_NaN();
  std::vector<float> merged(static_cast<size_t>(n) * 3, nan);
  if (!queries) {
    merge_fast(index, nullptr, n, merged.data(), fast, control, total);
  } else {
    // The targets and their k nearest points, each once, in cloud order.
    std::vector<char> wanted(static_cast<size_t>(n), 0);
    // About 2^19 neighbours between checks for Ctrl-C, whatever k.
    const int64_t chunk = std::max<int64_t>(64, (int64_t{1} << 19) / k);
    std::vector<int64_t> nbr(static_cast<size_t>(std::min(count, chunk)) * k);
    std::vector<float> d2(nbr.size());
    for (int64_t start = 0; start < count; start += chunk) {
      control.check();
      const int64_t b = std::min(chunk, count - start);
      index.query(queries + start, b, k, nbr.data(), d2.data(), options_.threads);
      for (int64_t i = 0; i < b * k; ++i) wanted[static_cast<size_t>(nbr[i])] = 1;
    }
    std::vector<int64_t> support;
    for (int64_t i = 0; i < n; ++i)
      if (wanted[static_cast<size_t>(i)]) support.push_back(i);
    std::vector<float> part(support.size() * 3);
    merge_fast(index, support.data(), static_cast<int64_t>(support.size()), part.data(), fast,
               control, total);
    for (size_t i = 0; i < support.size(); ++i)
      std::copy_n(&part[i * 3], 3, &merged[static_cast<size_t>(support[i]) * 3]);
  }
  control.check();
  smooth_normals(index, merged.data(), queries, count,
                 SmoothingOptions{k, fast.smoothing_angle_scale, fast.smoothing_fit,
                                  fast.smoothing_min},
                 normals,
                 options_.threads, &control);
}

void Engine::merge_fast(const KnnIndex& index, const int64_t* queries, int64_t count,
                        float* normals, const FastOptions& fast, RunControl& control,
                        int64_t progress_total) const {
  const int64_t n = index.cloud().size();
  const int p = model_->patch_size();
  const int m = model_->point_normals();
  if (m <= 0)
    throw InputError("fast mode needs a model with a patch-to-patch head (output "
                     "'point_normals'); this model has none");
  if (n < p)
    throw InputError("the cloud has " + std::to_string(n) + " points; this model needs at least " +
                     std::to_string(p) + " (its patch size)");
  if (!(fast.reach_fraction > 0.0 && fast.reach_fraction <= 1.0))
    throw InputError("fast mode: reach_fraction must be in (0, 1]");
  const int reach = std::max(1, std::min(m, static_cast<int>(std::lround(fast.reach_fraction * m))));
  const int64_t total = queries ? count : n;
  if (total == 0) return;
  if (queries)
    for (int64_t i = 0; i < count; ++i)
      if (queries[i] < 0 || queries[i] >= n)
        throw InputError("query index " + std::to_string(queries[i]) + " is out of range [0, " +
                         std::to_string(n) + ")");

  // Accumulator slot of each cloud point (-1: not requested). Repeated queries share a slot.
  std::vector<int64_t> row(static_cast<size_t>(n), queries ? -1 : 0);
  int64_t slots = n;
  if (queries) {
    slots = 0;
    for (int64_t i = 0; i < count; ++i) {
      int64_t& r = row[static_cast<size_t>(queries[i])];
      if (r < 0) r = slots++;
    }
  } else {
    for (int64_t i = 0; i < n; ++i) row[static_cast<size_t>(i)] = i;
  }
  // All copies of a requested point accumulate into its slot (fast_mode.hpp, "Copies").
  const CoincidentGroups copies = coincident_groups(index, options_.threads, &control);
  for (size_t g = 0; g + 1 < copies.starts.size(); ++g) {
    const int64_t* first = copies.members.data() + copies.starts[g];
    const int64_t* last = copies.members.data() + copies.starts[g + 1];
    const int64_t* owner = std::find_if(
        first, last, [&](int64_t i) { return row[static_cast<size_t>(i)] >= 0; });
    if (owner == last) continue;
    const int64_t slot = row[static_cast<size_t>(*owner)];
    for (const int64_t* i = first; i != last; ++i) row[static_cast<size_t>(*i)] = slot;
  }
  const std::vector<int64_t> seeds =
      select_seeds(index, queries, count, reach, fast, options_.threads, &copies, &control);
  control.check();

  const int64_t bs = std::min<int64_t>(batch_size_, std::max<int64_t>(1, seeds.size()));
  std::vector<float> patches(static_cast<size_t>(bs * p * 3));
  std::vector<float> rotations(static_cast<size_t>(bs * 9));
  std::vector<float> scales(static_cast<size_t>(bs));
  std::vector<int64_t> nbr(static_cast<size_t>(bs * p));
  std::vector<float> raw(static_cast<size_t>(bs * 3));
  std::vector<float> raw_points(static_cast<size_t>(bs * m * 3));
  // Sign-free accumulation per output row: w n n^T as (xx, xy, xz, yy, yz, zz).
  std::vector<float> acc(static_cast<size_t>(slots) * 6, 0.0f);
  const PatchOutput out{patches.data(), rotations.data(), scales.data(), nbr.data()};
  const int64_t n_seeds = static_cast<int64_t>(seeds.size());

  for (int64_t start = 0; start < n_seeds; start += bs) {
    control.check();
    const int64_t b = std::min(bs, n_seeds - start);
    extract_patches(index, seeds.data() + start, b, p, out, options_.threads);
    model_->run_with_points(patches.data(), b, raw.data(), raw_points.data(), &control);
    for (int64_t i = 0; i < b; ++i) {
      if (!(scales[i] > 0.0f)) continue;
      const Eigen::Map<const Eigen::Matrix<float, 3, 3, Eigen::RowMajor>> rot(&rotations[i * 9]);
      const float* patch = &patches[i * p * 3];
      const float reach_radius =
          Eigen::Map<const Eigen::Vector3f>(patch + (reach - 1) * 3).norm();
      for (int j = 0; j < reach; ++j) {
        const int64_t r = row[static_cast<size_t>(nbr[i * p + j])];
        if (r < 0) continue;
        const float* v = j == 0 ? &raw[i * 3] : &raw_points[(i * m + j) * 3];
        // In double, as per-point mode: the contract allows any length (float32 squares
        // overflow beyond about 1.8e19).
        const Eigen::Vector3d turned =
            rot.cast<double>() * Eigen::Map<const Eigen::Vector3f>(v).cast<double>();
        const double len = turned.norm();
        if (!(len > 1e-20) || !std::isfinite(len)) continue;
        const Eigen::Vector3f world = (turned / len).cast<float>();
        const float d = Eigen::Map<const Eigen::Vector3f>(patch + j * 3).norm();
        const float t = reach_radius > 0.0f ? d / reach_radius : 0.0f;
        const float w = std::exp(-2.0f * t * t);
        float* a = &acc[static_cast<size_t>(r) * 6];
        a[0] += w * world[0] * world[0];
        a[1] += w * world[0] * world[1];
        a[2] += w * world[0] * world[2];
        a[3] += w * world[1] * world[1];
        a[4] += w * world[1] * world[2];
        a[5] += w * world[2] * world[2];
      }
    }
    // Progress in target points, proportional to the seeds done.
    const int64_t done_before = start * progress_total / n_seeds;
    const int64_t done_after = (start + b) * progress_total / n_seeds;
    control.add_done(done_after - done_before);
  }

  const float nan = std::numeric_limits<float>::quiet_NaN();
  parallel_for(total, options_.threads, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const int64_t slot = row[static_cast<size_t>(queries ? queries[r] : r)];
      const float* a = &acc[static_cast<size_t>(slot) * 6];
      float* dst = normals + r * 3;
      if (!(a[0] + a[3] + a[5] > 0.0f)) {
        dst[0] = dst[1] = dst[2] = nan;
        continue;
      }
      Eigen::Matrix3f s;
      s << a[0], a[1], a[2], a[1], a[3], a[4], a[2], a[4], a[5];
      Eigen::SelfAdjointEigenSolver<Eigen::Matrix3f> solver(s);
      const Eigen::Vector3f v = solver.eigenvectors().col(2).normalized();
      dst[0] = v[0];
      dst[1] = v[1];
      dst[2] = v[2];
    }
  });
}

}  // namespace hsurf
