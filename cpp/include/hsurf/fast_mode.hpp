// Patch-to-patch ("fast") mode: one network call predicts the normals of the M nearest points of
// a seed's patch, so far fewer patches than points are needed.
//
// Coverage rule. The points to estimate are visited in a fixed pseudo-random order (seeded, so
// results are deterministic); a point that is covered fewer than `coverage` times becomes a
// seed, and each of its `reach` nearest points (reach <= M, the query included) gains one
// coverage. Every point is thus covered at least `coverage` times, usually by seeds near it.
//
// Merging. Each seed contributes a normal to each point within its reach, the query from the
// model's per-point head ("normals") and the others from its point head ("point_normals"). A
// contribution n from a seed at distance d with reach radius r (distance of the seed's
// reach-th neighbour) has weight w = exp(-(d / r)^2 * 2) and is accumulated sign-free as
// w * n n^T; the point's normal is the principal eigenvector of the sum.
//
// Copies. Points with identical coordinates share one accumulator (coincident_groups), so they
// get one normal: a seed's reach can end between two copies of a point (kNN ties go to the lower
// index), and a copy that is a seed takes the seed head's prediction where the others do not.
// For the same reason they share one coverage count, which a patch raises once however many of
// the copies it holds: otherwise the copies beyond every patch's reach (all but the lowest
// indices of a large group) would each become a seed, as in per-point mode.
//
// Smoothing. With `smoothing` = k > 1, the merged normals are then smoothed bilaterally over
// each point's k nearest points (smoothing.hpp). For selected targets, fast mode first
// estimates the targets and their k nearest points, so a target's result is what the whole
// cloud's run would use at that point, up to the seeds chosen.
#pragma once

#include <cstdint>
#include <vector>

#include "hsurf/knn.hpp"
#include "hsurf/run_control.hpp"
#include "hsurf/smoothing.hpp"

namespace hsurf {

struct FastOptions {
  int coverage = 1;         ///< minimum number of seeds whose reach covers each point
  double reach_fraction = 1.0;  ///< reach = round(reach_fraction * M), at least 1
  uint64_t order_seed = 0x5eed;  ///< seed of the visiting order
  int smoothing = 0;             ///< neighbours of the bilateral smoothing; 0 or 1: none
  float smoothing_angle_scale = 0.1f;  ///< SmoothingOptions::angle_scale
  SmoothingFit smoothing_fit = SmoothingFit::Linear;  ///< SmoothingOptions::fit
  int smoothing_min = 0;  ///< SmoothingOptions::min_neighbors (adaptive k); 0: fixed k
};

/// Groups of two or more points with identical (float32, re-centred) coordinates: group g is
/// members[starts[g]] ... members[starts[g + 1] - 1], in ascending index order; `starts` ends
/// with members.size() (and is empty when no point has a copy).
struct CoincidentGroups {
  std::vector<int64_t> members;
  std::vector<int64_t> starts;
};

/// The coincident groups of the whole cloud: one 2-nearest-neighbour query per point, then a
/// sort of the points that have a copy. Checks `control` (if given) every few thousand points.
CoincidentGroups coincident_groups(const KnnIndex& index, int threads,
                                   const RunControl* control = nullptr);

/// Seeds (cloud indices) covering `targets` (all points when null) under the rule above, each
/// group of `copies` (if given) counted as one point. Checks `control` (if given) for
/// cancellation every few thousand points.
std::vector<int64_t> select_seeds(const KnnIndex& index, const int64_t* targets, int64_t count,
                                  int reach, const FastOptions& options, int threads,
                                  const CoincidentGroups* copies = nullptr,
                                  const RunControl* control = nullptr);

}  // namespace hsurf
