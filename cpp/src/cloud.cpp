#include "hsurf/cloud.hpp"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <limits>
#include <string>
#include <utility>

#include "hsurf/errors.hpp"

namespace hsurf {
namespace {

// Largest |coordinate - origin| accepted: 3 * (2 * 5e17)^2 = 3e36 stays below FLT_MAX (3.4e38),
// so squared distances in the float32 kNN never overflow.
constexpr double kMaxLocalCoordinate = 5e17;

// Reads one coordinate; memcpy because numpy arrays need not be aligned.
double read_coordinate(const CoordinateView& v, int64_t row, int64_t col) {
  const char* base = static_cast<const char*>(v.data) + row * v.row_stride + col * v.col_stride;
  if (v.type == ScalarType::Float32) {
    float x;
    std::memcpy(&x, base, sizeof x);
    return static_cast<double>(x);
  }
  double x;
  std::memcpy(&x, base, sizeof x);
  return x;
}

std::string short_number(double x) {
  char text[32];
  std::snprintf(text, sizeof text, "%.3g", x);
  return text;
}

}  // namespace

Cloud::Cloud(std::vector<float> local, const std::array<double, 3>& origin)
    : local_(std::move(local)), origin_(origin) {
  if (local_.size() % 3 != 0) throw InputError("cloud coordinates must hold 3 values per point");
  if (local_.size() / 3 > size_t{std::numeric_limits<uint32_t>::max()} - 1)
    throw InputError("clouds of more than 4,294,967,294 points are not supported");
  for (size_t i = 0; i < local_.size(); ++i)
    if (!(std::abs(local_[i]) <= kMaxLocalCoordinate))  // also false for NaN
      throw InputError("point " + std::to_string(i / 3) + " has a local coordinate beyond " +
                       "+-5e17 (or not finite): squared distances would overflow float32");
}

Cloud Cloud::from_view(const CoordinateView& v) {
  if (v.rows < 0) throw InputError("negative point count");
  if (v.rows > 0 && v.data == nullptr) throw InputError("null coordinate buffer");
  if (v.rows > int64_t{std::numeric_limits<uint32_t>::max()} - 1)
    throw InputError("clouds of more than 4,294,967,294 points are not supported");
  std::array<double, 3> lo{std::numeric_limits<double>::infinity(),
                           std::numeric_limits<double>::infinity(),
                           std::numeric_limits<double>::infinity()};
  std::array<double, 3> hi{-lo[0], -lo[1], -lo[2]};
  for (int64_t i = 0; i < v.rows; ++i) {
    for (int64_t c = 0; c < 3; ++c) {
      const double x = read_coordinate(v, i, c);
      if (!std::isfinite(x))
        throw InputError("point " + std::to_string(i) + " has a non-finite coordinate");
      lo[c] = std::min(lo[c], x);
      hi[c] = std::max(hi[c], x);
    }
  }
  std::array<double, 3> origin{0.0, 0.0, 0.0};
  if (v.rows > 0)
    for (int c = 0; c < 3; ++c) {
      origin[c] = 0.5 * (lo[c] + hi[c]);
      if (!std::isfinite(origin[c])) origin[c] = lo[c] + 0.5 * (hi[c] - lo[c]);  // near DBL_MAX
      if (!(hi[c] - lo[c] <= 2.0 * kMaxLocalCoordinate))  // false on overflow to inf as well
        throw InputError("the cloud spans " + short_number(hi[c] - lo[c]) + " units along " +
                         "axis " + std::to_string(c) + "; at most 1e18 is supported (squared " +
                         "distances are float32)");
    }
  std::vector<float> local(static_cast<size_t>(v.rows) * 3);
  for (int64_t i = 0; i < v.rows; ++i)
    for (int64_t c = 0; c < 3; ++c)
      local[static_cast<size_t>(i * 3 + c)] =
          static_cast<float>(read_coordinate(v, i, c) - origin[c]);
  return Cloud(std::move(local), origin);
}

}  // namespace hsurf
