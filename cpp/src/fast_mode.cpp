#include "hsurf/fast_mode.hpp"

#include <algorithm>
#include <numeric>
#include <random>

#include "hsurf/errors.hpp"
#include "hsurf/parallel.hpp"

namespace hsurf {

CoincidentGroups coincident_groups(const KnnIndex& index, int threads,
                                   const RunControl* control) {
  CoincidentGroups groups;
  const int64_t n = index.cloud().size();
  if (n < 2) return groups;
  std::vector<char> has_copy(static_cast<size_t>(n), 0);
  constexpr int64_t kChunk = 4096;
  parallel_for((n + kChunk - 1) / kChunk, threads, [&](int64_t first, int64_t last) {
    uint32_t nbr[2];
    float d2[2];
    for (int64_t c = first; c < last; ++c) {
      if (control) control->check();
      const int64_t end = std::min(n, (c + 1) * kChunk);
      for (int64_t i = c * kChunk; i < end; ++i) {
        index.query_one(i, 2, nbr, d2);
        has_copy[static_cast<size_t>(i)] = d2[1] == 0.0f;
      }
    }
  });
  std::vector<int64_t> candidates;
  for (int64_t i = 0; i < n; ++i)
    if (has_copy[static_cast<size_t>(i)]) candidates.push_back(i);
  if (control) control->check();
  // Sorted by coordinates, then index: each group is a run of equal coordinates.
  const float* xyz = index.cloud().local();
  auto same = [xyz](int64_t a, int64_t b) {
    return xyz[a * 3] == xyz[b * 3] && xyz[a * 3 + 1] == xyz[b * 3 + 1] &&
           xyz[a * 3 + 2] == xyz[b * 3 + 2];
  };
  std::sort(candidates.begin(), candidates.end(), [xyz](int64_t a, int64_t b) {
    for (int d = 0; d < 3; ++d)
      if (xyz[a * 3 + d] != xyz[b * 3 + d]) return xyz[a * 3 + d] < xyz[b * 3 + d];
    return a < b;
  });
  // A squared distance can underflow to 0 between points that differ: such a point has no copy.
  for (size_t begin = 0; begin < candidates.size();) {
    size_t end = begin + 1;
    while (end < candidates.size() && same(candidates[begin], candidates[end])) ++end;
    if (end - begin >= 2) {
      groups.starts.push_back(static_cast<int64_t>(groups.members.size()));
      groups.members.insert(groups.members.end(), candidates.begin() + begin,
                            candidates.begin() + end);
    }
    begin = end;
  }
  if (!groups.starts.empty()) groups.starts.push_back(static_cast<int64_t>(groups.members.size()));
  return groups;
}

std::vector<int64_t> select_seeds(const KnnIndex& index, const int64_t* targets, int64_t count,
                                  int reach, const FastOptions& options, int /*threads*/,
                                  const CoincidentGroups* copies, const RunControl* control) {
  const int64_t n = index.cloud().size();
  if (reach < 1 || reach > n) throw InputError("fast mode: reach must be in [1, cloud size]");
  if (options.coverage < 1) throw InputError("fast mode: coverage must be >= 1");
  const int64_t total = targets ? count : n;
  // Coverage is counted per point, or per group of copies at its first member (`owner`); the
  // seed whose patch last counted a group (`counted_by`) keeps a patch from counting it twice.
  const bool grouped = copies && !copies->starts.empty();
  std::vector<int64_t> owner, counted_by;
  if (grouped) {
    owner.resize(static_cast<size_t>(n));
    std::iota(owner.begin(), owner.end(), int64_t{0});
    for (size_t g = 0; g + 1 < copies->starts.size(); ++g)
      for (int64_t k = copies->starts[g]; k < copies->starts[g + 1]; ++k)
        owner[static_cast<size_t>(copies->members[k])] = copies->members[copies->starts[g]];
    counted_by.assign(static_cast<size_t>(n), -1);
  }
  auto count_of = [&](int64_t i) -> size_t {
    return static_cast<size_t>(grouped ? owner[static_cast<size_t>(i)] : i);
  };
  // Coverage counts of target points only (others are -1 and never become seeds).
  std::vector<int32_t> covered(static_cast<size_t>(n), targets ? -1 : 0);
  if (targets)
    for (int64_t i = 0; i < count; ++i) {
      if (targets[i] < 0 || targets[i] >= n) throw InputError("fast mode: index out of range");
      covered[count_of(targets[i])] = 0;
    }
  std::vector<int64_t> order(static_cast<size_t>(total));
  for (int64_t i = 0; i < total; ++i) order[i] = targets ? targets[i] : i;
  std::mt19937_64 gen(options.order_seed);
  std::shuffle(order.begin(), order.end(), gen);

  std::vector<int64_t> seeds;
  std::vector<char> is_seed(static_cast<size_t>(n), 0);
  std::vector<uint32_t> nbr(static_cast<size_t>(reach));
  std::vector<float> d2(static_cast<size_t>(reach));
  // Pass k makes every target covered more than k times (a point is never a seed twice).
  for (int pass = 0; pass < options.coverage; ++pass) {
    int64_t visited = 0;
    for (int64_t p : order) {
      if (control && (++visited & 4095) == 0) control->check();
      if (covered[count_of(p)] > pass || is_seed[static_cast<size_t>(p)]) continue;
      is_seed[static_cast<size_t>(p)] = 1;
      const int64_t seed = static_cast<int64_t>(seeds.size());
      seeds.push_back(p);
      index.query_one(p, reach, nbr.data(), d2.data());
      for (uint32_t j : nbr) {
        const size_t c = count_of(j);
        if (covered[c] < 0) continue;
        if (grouped) {
          if (counted_by[c] == seed) continue;
          counted_by[c] = seed;
        }
        ++covered[c];
      }
    }
  }
  return seeds;
}

}  // namespace hsurf
