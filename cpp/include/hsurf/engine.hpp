// Engine: normals for all or selected points of a cloud, through a Model, in bounded memory.
#pragma once

#include <cstdint>
#include <memory>

#include "hsurf/fast_mode.hpp"
#include "hsurf/knn.hpp"
#include "hsurf/model.hpp"
#include "hsurf/run_control.hpp"

namespace hsurf {

struct EngineOptions {
  int threads = 1;                          ///< threads for patch extraction
  int64_t batch_size = 0;                   ///< patches per network call; 0 = from the budget
  int64_t memory_budget = int64_t{1} << 30;  ///< bytes for one batch's patches and activations
};

/// Estimated bytes one patch costs in a network call: the model's "hsurf.bytes_per_patch"
/// metadata when present, else 16 KiB per patch point (about 11 MB at P = 700).
int64_t bytes_per_patch(const Model& model);

/// The batch size used for `model` under `options` (from the budget: between 1 and 256).
int64_t choose_batch_size(const Model& model, const EngineOptions& options);

class Engine {
 public:
  Engine(std::shared_ptr<const Model> model, const EngineOptions& options);

  const Model& model() const { return *model_; }
  int64_t batch_size() const { return batch_size_; }

  /// Writes unit normals (count, 3) in the world frame for `queries` (all points in order when
  /// `queries` is null, count = cloud size). Rows are NaN where the neighbourhood is degenerate
  /// (all points coincide) or the network gives a zero or non-finite vector. Thread-safe.
  void estimate(const KnnIndex& index, const int64_t* queries, int64_t count, float* normals,
                RunControl& control) const;

  /// Patch-to-patch mode (see fast_mode.hpp): same contract as estimate(), for models with a
  /// point head. Progress counts the target points whose seeds are all done, approximately.
  void estimate_fast(const KnnIndex& index, const int64_t* queries, int64_t count,
                     float* normals, const FastOptions& fast, RunControl& control) const;

 private:
  /// estimate_fast() without smoothing; progress is reported in units of `progress_total`.
  void merge_fast(const KnnIndex& index, const int64_t* queries, int64_t count, float* normals,
                  const FastOptions& fast, RunControl& control, int64_t progress_total) const;

  std::shared_ptr<const Model> model_;
  EngineOptions options_;
  int64_t batch_size_;
};

}  // namespace hsurf
