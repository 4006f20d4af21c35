// Option parsing shared by the subcommands.
#pragma once
#include <cstdint>
#include <string>
#include <utility>

#include "engine/error.h"

namespace diffcalib::app {

// "N" or "WxH" (positive integers) as {W, H}; empty gives {fallback, fallback}.
inline std::pair<int64_t, int64_t> parse_size(const std::string& s, int64_t fallback, const char* option) {
  if (s.empty()) return {fallback, fallback};
  auto positive = [](const std::string& t, int64_t* v) {
    if (t.empty() || t.size() > 9 || t.find_first_not_of("0123456789") != std::string::npos) return false;
    *v = std::stoll(t);
    return *v > 0;
  };
  const size_t x = s.find('x');
  int64_t w = 0, h = 0;
  if (x == std::string::npos ? positive(s, &w) && (h = w) : positive(s.substr(0, x), &w) && positive(s.substr(x + 1), &h))
    return {w, h};
  fail(option, " must be N or WxH, not '", s, "'");
}

}  // namespace diffcalib::app
