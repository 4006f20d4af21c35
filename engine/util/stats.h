// Summary statistics (eval's tables, bench's step times).
#pragma once
#include <algorithm>
#include <numeric>
#include <vector>

namespace diffcalib::util {

inline double mean_of(const std::vector<double>& v) {
  return v.empty() ? 0 : std::accumulate(v.begin(), v.end(), 0.0) / static_cast<double>(v.size());
}

// The median; for an even count, the mean of the middle two; 0 for none.
inline double median_of(std::vector<double> v) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  const size_t n = v.size();
  return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

}  // namespace diffcalib::util
