#include <doctest/doctest.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <random>
#include <vector>

#include "hsurf/errors.hpp"
#include "hsurf/smoothing.hpp"
#include "test_helpers.hpp"

namespace {

// Two faces meeting at a right-angle edge along the y axis: x = 0 (normal x) for z > 0 and
// z = 0 (normal z) for x > 0; `noise` radians of random tilt on the given normals.
struct Fold {
  std::vector<double> xyz;
  std::vector<float> exact, noisy;
};

Fold make_fold(int n, double noise, unsigned seed) {
  std::mt19937 gen(seed);
  std::uniform_real_distribution<double> u(0.0, 1.0);
  std::normal_distribution<double> g(0.0, noise);
  Fold f;
  for (int i = 0; i < n; ++i) {
    const bool wall = i % 2 == 0;
    const double a = u(gen), y = u(gen);
    f.xyz.insert(f.xyz.end(), {wall ? 0.0 : a, y, wall ? a : 0.0});
    const float nx = wall ? 1.0f : 0.0f, nz = wall ? 0.0f : 1.0f;
    f.exact.insert(f.exact.end(), {nx, 0.0f, nz});
    float v[3] = {nx + float(g(gen)), float(g(gen)), nz + float(g(gen))};
    const float len = std::sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    const float sign = i % 3 == 0 ? -1.0f : 1.0f;  // unoriented input
    f.noisy.insert(f.noisy.end(), {sign * v[0] / len, sign * v[1] / len, sign * v[2] / len});
  }
  return f;
}

double angle_deg(const float* a, const float* b) {
  const double c = std::abs(a[0] * b[0] + a[1] * b[1] + a[2] * b[2]);
  return std::acos(std::min(1.0, c)) * 180.0 / 3.14159265358979323846;
}

}  // namespace

TEST_CASE("smoothing lowers the noise on both faces of an edge") {
  const Fold f = make_fold(8000, 0.15, 3);
  const hsurf::Cloud cloud = hsurf_test::make_cloud(f.xyz);
  hsurf::KnnIndex index(cloud, 2);
  std::vector<float> out(f.noisy.size());
  for (const auto fit : {hsurf::SmoothingFit::Linear, hsurf::SmoothingFit::Constant}) {
    hsurf::smooth_normals(index, f.noisy.data(), nullptr, cloud.size(), {64, 0.1f, fit},
                          out.data(), 2);
    double before = 0.0, after = 0.0;
    for (int64_t i = 0; i < cloud.size(); ++i) {
      before += angle_deg(&f.noisy[i * 3], &f.exact[i * 3]);
      after += angle_deg(&out[i * 3], &f.exact[i * 3]);
      CHECK(std::abs(std::hypot(out[i * 3], out[i * 3 + 1], out[i * 3 + 2]) - 1.0) < 1e-5);
    }
    CHECK(after < 0.5 * before);
  }
}

TEST_CASE("the linear fit has no lean where all neighbours lie on one side") {
  // Half a unit sphere (x < 0) with its exact normals: at the cut x = 0 the weighted mean of
  // the neighbours' normals leans away from the cut, the linear fit does not.
  std::mt19937 gen(5);
  std::normal_distribution<double> g(0.0, 1.0);
  std::vector<double> xyz;
  std::vector<float> normals;
  while (xyz.size() < 3 * 20000) {
    double v[3] = {g(gen), g(gen), g(gen)};
    const double len = std::sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    if (v[0] >= 0.0) continue;
    for (double& c : v) c /= len;
    xyz.insert(xyz.end(), {v[0], v[1], v[2]});
    normals.insert(normals.end(), {float(v[0]), float(v[1]), float(v[2])});
  }
  const hsurf::Cloud cloud = hsurf_test::make_cloud(xyz);
  hsurf::KnnIndex index(cloud, 2);
  std::vector<float> linear(normals.size()), constant(normals.size());
  hsurf::smooth_normals(index, normals.data(), nullptr, cloud.size(), {128, 0.1f},
                        linear.data(), 2);  // the default fit is linear
  hsurf::smooth_normals(index, normals.data(), nullptr, cloud.size(),
                        {128, 0.1f, hsurf::SmoothingFit::Constant}, constant.data(), 2);
  double lean_linear = 0.0, lean_constant = 0.0;
  int border = 0;
  for (int64_t i = 0; i < cloud.size(); ++i) {
    if (xyz[i * 3] < -0.02) continue;
    ++border;
    lean_linear += angle_deg(&linear[i * 3], &normals[i * 3]);
    lean_constant += angle_deg(&constant[i * 3], &normals[i * 3]);
  }
  REQUIRE(border > 100);
  CHECK(lean_constant / border > 2.0);  // measured: 2.63 degrees, and 0.04 for the linear fit
  CHECK(lean_linear < 0.05 * lean_constant);
}

TEST_CASE("smoothing skips unknown normals and leaves k = 1 unchanged") {
  Fold f = make_fold(500, 0.1, 4);
  const float nan = std::numeric_limits<float>::quiet_NaN();
  f.noisy[30] = f.noisy[31] = f.noisy[32] = nan;  // point 10
  const hsurf::Cloud cloud = hsurf_test::make_cloud(f.xyz);
  hsurf::KnnIndex index(cloud);
  const int64_t targets[] = {10, 11, 11};
  std::vector<float> out(9);
  hsurf::smooth_normals(index, f.noisy.data(), targets, 3, {16, 0.1f}, out.data(), 1);
  CHECK(std::isnan(out[0]));
  CHECK(std::isfinite(out[3]));
  CHECK(out[3] == out[6]);
  hsurf::smooth_normals(index, f.noisy.data(), targets + 1, 1, {1, 0.1f}, out.data(), 1);
  CHECK(out[0] == f.noisy[33]);
  CHECK_THROWS_AS(hsurf::smooth_normals(index, f.noisy.data(), nullptr, cloud.size(),
                                        {16, 0.0f}, out.data(), 1),
                  hsurf::InputError);
}

TEST_CASE("adaptive k runs from min_neighbors on a smooth surface to neighbors at high noise") {
  using hsurf::adaptive_neighbors;
  CHECK(adaptive_neighbors(0.0f, 16, 128) == 16);
  CHECK(adaptive_neighbors(hsurf::kNoiseLow, 16, 128) == 16);
  CHECK(adaptive_neighbors(hsurf::kNoiseHigh, 16, 128) == 128);
  CHECK(adaptive_neighbors(5.0f, 16, 128) == 128);
  // Log-linear in between: half way is the geometric mean.
  CHECK(adaptive_neighbors(0.5f * (hsurf::kNoiseLow + hsurf::kNoiseHigh), 16, 128) == 45);
  int previous = 0;
  for (float s = 0.0f; s < 0.2f; s += 0.005f) {
    const int k = adaptive_neighbors(s, 16, 128);
    CHECK(k >= previous);
    previous = k;
  }
  // Without a smaller k_min the k is fixed.
  CHECK(adaptive_neighbors(0.0f, 0, 128) == 128);
  CHECK(adaptive_neighbors(0.0f, 128, 128) == 128);
}

TEST_CASE("local noise is zero on a quadric and grows with noise") {
  for (double noise : {0.0, 0.02, 0.2}) {
    std::mt19937 gen(3);
    std::uniform_real_distribution<double> u(-1.0, 1.0);
    std::normal_distribution<double> g(0.0, noise);
    std::vector<double> xyz;
    for (int i = 0; i < 4000; ++i) {
      const double x = u(gen), y = u(gen);
      xyz.insert(xyz.end(), {x, y, 0.4 * x * x - 0.3 * x * y + 0.1 * y + g(gen)});
    }
    const hsurf::Cloud cloud = hsurf_test::make_cloud(xyz);
    const hsurf::KnnIndex index(cloud, 1);
    std::vector<float> s(cloud.size());
    hsurf::local_noise(index, nullptr, cloud.size(), s.data(), 1);
    std::vector<float> sorted(s);
    std::nth_element(sorted.begin(), sorted.begin() + sorted.size() / 2, sorted.end());
    const float median = sorted[sorted.size() / 2];
    // Spacing about 0.02: noise 0 -> ~0, 0.02 (one spacing) -> well above kNoiseHigh.
    if (noise == 0.0) CHECK(median < 1e-3f);
    if (noise == 0.02) CHECK(median > hsurf::kNoiseHigh);
    if (noise == 0.2) CHECK(median > 0.3f);
  }
}
