#include <doctest/doctest.h>

#include <algorithm>
#include <vector>

#include "hsurf/fast_mode.hpp"
#include "test_helpers.hpp"

TEST_CASE("coincident_groups finds every set of copies, in index order") {
  std::vector<double> xyz = hsurf_test::random_points(500, 3);
  auto copy = [&xyz](int from, int to) {
    for (int d = 0; d < 3; ++d) xyz[to * 3 + d] = xyz[from * 3 + d];
  };
  copy(10, 400);
  copy(10, 20);   // a group of three: 10, 20, 400
  copy(499, 0);   // a pair: 0, 499
  const hsurf::Cloud cloud = hsurf_test::make_cloud(xyz);
  hsurf::KnnIndex index(cloud);
  const hsurf::CoincidentGroups groups = hsurf::coincident_groups(index, 2);
  REQUIRE(groups.starts.size() == 3);
  std::vector<std::vector<int64_t>> found;
  for (size_t g = 0; g + 1 < groups.starts.size(); ++g)
    found.emplace_back(groups.members.begin() + groups.starts[g],
                       groups.members.begin() + groups.starts[g + 1]);
  std::sort(found.begin(), found.end());
  CHECK(found == std::vector<std::vector<int64_t>>{{0, 499}, {10, 20, 400}});
}

TEST_CASE("coincident_groups: none without copies, one group for a cloud of one point") {
  const hsurf::Cloud distinct = hsurf_test::make_cloud(hsurf_test::random_points(300, 4));
  hsurf::KnnIndex distinct_index(distinct);
  const hsurf::CoincidentGroups none = hsurf::coincident_groups(distinct_index, 1);
  CHECK(none.members.empty());
  CHECK(none.starts.empty());

  const hsurf::Cloud same = hsurf_test::make_cloud(std::vector<double>(3 * 1000, 2.5));
  hsurf::KnnIndex same_index(same);
  const hsurf::CoincidentGroups one = hsurf::coincident_groups(same_index, 2);
  REQUIRE(one.starts == std::vector<int64_t>{0, 1000});
  for (int64_t i = 0; i < 1000; ++i) CHECK(one.members[i] == i);
}

TEST_CASE("select_seeds counts a group of copies as one point, once per patch") {
  // 2,000 distinct points, then 600 copies of point 0: with kNN ties to the lower index, every
  // patch that reaches the copies takes the same lowest-index ones, so counting coverage per
  // point would make each of the others a seed of its own.
  std::vector<double> xyz = hsurf_test::random_points(2000, 5);
  for (int i = 0; i < 600; ++i) xyz.insert(xyz.end(), xyz.begin(), xyz.begin() + 3);
  const hsurf::Cloud cloud = hsurf_test::make_cloud(xyz);
  hsurf::KnnIndex index(cloud);
  const hsurf::CoincidentGroups copies = hsurf::coincident_groups(index, 2);
  REQUIRE(copies.starts.size() == 2);
  const int reach = 64;
  for (int coverage : {1, 2}) {
    hsurf::FastOptions options;
    options.coverage = coverage;
    const auto grouped = hsurf::select_seeds(index, nullptr, 0, reach, options, 1, &copies);
    const auto plain = hsurf::select_seeds(index, nullptr, 0, reach, options, 1);
    // The distinct points alone need about coverage * 2000 / reach seeds (a few times that).
    CHECK(grouped.size() < static_cast<size_t>(coverage) * 2000 / 8);
    CHECK(plain.size() > 500);  // the copies beyond every reach, each a seed
    const auto copies_seeded = std::count_if(grouped.begin(), grouped.end(), [](int64_t s) {
      return s == 0 || s >= 2000;
    });
    CHECK(copies_seeded <= coverage);
    // The rule still holds, a group counted once per patch that reaches it: every point is
    // covered `coverage` times, or is a seed itself (a point is never a seed twice).
    std::vector<int> covered(2600, 0);
    std::vector<char> seed(2600, 0);
    std::vector<uint32_t> nbr(reach);
    std::vector<float> d2(reach);
    for (int64_t s : grouped) {
      seed[static_cast<size_t>(s == 0 || s >= 2000 ? 0 : s)] = 1;
      index.query_one(s, reach, nbr.data(), d2.data());
      bool group_counted = false;
      for (uint32_t j : nbr) {
        const bool copy = j == 0 || j >= 2000;
        if (copy && group_counted) continue;
        group_counted |= copy;
        ++covered[copy ? 0 : j];
      }
    }
    for (int i = 0; i < 2000; ++i) {
      CHECK(covered[i] >= 1);
      CHECK((covered[i] >= coverage || seed[i]));
    }
  }
}
