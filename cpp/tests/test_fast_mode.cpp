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
