// Bilateral smoothing of unoriented normals: each point's normal becomes a weighted mean of its
// k nearest neighbours' normals, the weights falling with distance and with the angle to the
// point's own normal, so that neighbours across a sharp edge hardly count.
//
// Weights. For a point q with normal n_q, k nearest points j (q included) at distances d_j, and
// r the distance to the k-th of them, neighbour j with normal n_j and c = n_q . n_j has weight
//     w_j = exp(-2 (d_j / r)^2) * exp(-((1 - |c|) / angle_scale)^2) * sign(c)
// (the sign aligns unoriented normals), and the result is the normalised sum of w_j n_j.
// With angle_scale = 0.1, a neighbour at 24 degrees to n_q gets half the weight of a parallel
// one, one at 45 degrees almost none.
#pragma once

#include <cstdint>

#include "hsurf/knn.hpp"
#include "hsurf/run_control.hpp"

namespace hsurf {

struct SmoothingOptions {
  int neighbors = 64;        ///< k, the query included; 0 or 1 leaves normals unchanged
  float angle_scale = 0.1f;  ///< scale of the angle weight, in units of 1 - |cos|
};

/// Writes (count, 3) smoothed unit normals for `targets` (all points in order when null).
/// `normals` holds (n, 3) unit normals of every cloud point; a NaN row is unknown: it neither
/// contributes nor is smoothed (its output row is NaN). Checks `control` between chunks.
void smooth_normals(const KnnIndex& index, const float* normals, const int64_t* targets,
                    int64_t count, const SmoothingOptions& options, float* out, int threads,
                    const RunControl* control = nullptr);

}  // namespace hsurf
