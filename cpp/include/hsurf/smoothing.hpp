// Bilateral smoothing of unoriented normals: each point's normal is re-estimated from its k
// nearest neighbours' normals, with weights falling with distance and with the angle to the
// point's own normal, so that neighbours across a sharp edge hardly count.
//
// Weights. For a point q with normal n_q, k nearest points j (q included) at distances d_j, and
// r the distance to the k-th of them, neighbour j with normal n_j and c = n_q . n_j has weight
//     w_j = exp(-2 (d_j / r)^2) * exp(-((1 - |c|) / angle_scale)^2) * sign(c)
// (the sign aligns unoriented normals). With angle_scale = 0.1, a neighbour at 24 degrees to
// n_q gets half the weight of a parallel one, one at 45 degrees almost none.
//
// Fit. `Constant`: the result is the normalised weighted mean sum_j w_j n_j. `Linear` (the
// default): the normal field is fitted, by weighted least squares, as linear in the neighbours'
// offsets (u_j, v_j) = ((p_j - p_q) . t_1, (p_j - p_q) . t_2) / r in the tangent plane of n_q,
//     n(u, v) ~ a + b u + c v,   minimising sum_j |w_j| |sign(c_j) n_j - n(u_j, v_j)|^2
//                                + lambda (|b|^2 + |c|^2) sum_j |w_j|,   lambda = 1e-3,
// and the result is a / |a|, the fit at the point itself. Where the neighbourhood lies mostly on
// one side of q (a density change, a hole, the border of a scan), the mean of a curved surface's
// normals is pulled towards that side; the linear fit removes that first-order bias. lambda
// keeps the 3 x 3 system solvable when the neighbours lie on a line (a LiDAR ring).
//
// Adaptive k. With min_neighbors = k_min in (1, k), each point gets its own k' in [k_min, k]
// from its local noise s (local_noise below): k' = k_min (k / k_min)^t rounded, with
// t = clamp((s - kNoiseLow) / (kNoiseHigh - kNoiseLow), 0, 1), s measured over its
// min(k, kNoiseNeighbors) nearest points, and is smoothed over its k' nearest points (r that
// of the k'-th). Where the points lie on a smooth surface (s near 0)
// the merged normals are already accurate and a wide smoothing would only blur fine detail;
// where they scatter about it, the wide smoothing averages the noise out.
#pragma once

#include <cstdint>

#include "hsurf/knn.hpp"
#include "hsurf/run_control.hpp"

namespace hsurf {

/// How the neighbours' normals are combined (see Fit above).
enum class SmoothingFit { Constant, Linear };

struct SmoothingOptions {
  int neighbors = 64;        ///< k, the query included; 0 or 1 leaves normals unchanged
  float angle_scale = 0.1f;  ///< scale of the angle weight, in units of 1 - |cos|
  SmoothingFit fit = SmoothingFit::Linear;
  int min_neighbors = 0;     ///< k_min of the adaptive k; 0 (or >= neighbors): fixed k
};

/// Neighbours (the point included) over which local_noise() fits its quadric.
constexpr int kNoiseNeighbors = 32;
/// Local noise at or below which the adaptive k is k_min, and at or above which it is k.
constexpr float kNoiseLow = 0.03f;
constexpr float kNoiseHigh = 0.10f;

/// Local noise at a point from its `count` nearest points (indices `nbr`, squared distances
/// `d2`, nearest first, the point itself first): the RMS residual of the least-squares quadric
/// height field z = a u^2 + b u v + c v^2 + d u + e v + f over their PCA frame, divided by
/// their mean distance to the point. Dimensionless; 0 for points on a plane or quadric. On
/// 100k-point shapes about 0.15 at PCPNet's 0.12 % noise and 0.4 at 0.6 %; it levels off near
/// 0.45 once the noise exceeds the spacing (the mean distance grows with it). 0 when
/// count < 7 or the points coincide. Uses at most the first kNoiseNeighbors points, and
/// allocates nothing.
float local_noise(const float* points, const uint32_t* nbr, const float* d2, int count);

/// The adaptive k for local noise `noise` (see Adaptive k above).
int adaptive_neighbors(float noise, int min_neighbors, int neighbors);

/// Writes local_noise() of `targets` (all points when null) over their kNoiseNeighbors nearest
/// points (fewer if the cloud is smaller) into `out` (count,).
void local_noise(const KnnIndex& index, const int64_t* targets, int64_t count, float* out,
                 int threads, const RunControl* control = nullptr);

/// Writes (count, 3) smoothed unit normals for `targets` (all points in order when null).
/// `normals` holds (n, 3) unit normals of every cloud point; a NaN row is unknown: it neither
/// contributes nor is smoothed (its output row is NaN). Checks `control` between chunks.
void smooth_normals(const KnnIndex& index, const float* normals, const int64_t* targets,
                    int64_t count, const SmoothingOptions& options, float* out, int threads,
                    const RunControl* control = nullptr);

}  // namespace hsurf
