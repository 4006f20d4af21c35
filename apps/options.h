// Option parsing shared by the subcommands.
#pragma once
#include <CLI/CLI.hpp>

#include <cmath>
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

// CLI11 validators: they see the flag's text before it is converted, so a value
// outside the flag's range is refused in one line instead of wrapping or passing.

// A whole number from 0 to `max`, digits only: "-1" and values past 2^64 would
// otherwise become 2^64 - 1 as unsigned.
inline CLI::Validator whole_number(uint64_t max) {
  return CLI::Validator(
      [max](std::string& s) -> std::string {
        if (s.empty() || s.size() > 20 || s.find_first_not_of("0123456789") != std::string::npos)
          return "'" + s + "' is not a whole number from 0 to " + std::to_string(max);
        if (s.size() == 20 && s > "18446744073709551615") return "'" + s + "' is past 2^64 - 1";
        if (std::stoull(s) > max) return "'" + s + "' is more than " + std::to_string(max);
        return "";
      },
      "0.." + std::to_string(max), "whole number");
}

// A finite number in [lo, hi] (CLI::Range lets NaN through).
inline CLI::Validator finite_in(double lo, double hi) {
  return CLI::Validator(
      [lo, hi](std::string& s) -> std::string {
        double v = 0;
        try {
          size_t used = 0;
          v = std::stod(s, &used);
          if (used != s.size()) return "'" + s + "' is not a number";
        } catch (const std::exception&) {
          return "'" + s + "' is not a number";
        }
        if (!std::isfinite(v) || v < lo || v > hi)
          return "'" + s + "' must be between " + CLI::detail::to_string(lo) + " and " + CLI::detail::to_string(hi);
        return "";
      },
      "number", "finite number");
}

// An integer in [lo, hi], refused in one line (a conversion failure, too).
inline CLI::Validator integer_in(int64_t lo, int64_t hi) {
  return CLI::Validator(
      [lo, hi](std::string& s) -> std::string {
        const size_t start = !s.empty() && s[0] == '-' ? 1 : 0;
        if (s.size() == start || s.size() > 19 || s.find_first_not_of("0123456789", start) != std::string::npos)
          return "'" + s + "' is not an integer from " + std::to_string(lo) + " to " + std::to_string(hi);
        const int64_t v = std::stoll(s);
        if (v < lo || v > hi) return "'" + s + "' must be between " + std::to_string(lo) + " and " + std::to_string(hi);
        return "";
      },
      "integer", "integer");
}

}  // namespace diffcalib::app
