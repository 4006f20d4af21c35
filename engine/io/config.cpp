#include "engine/io/config.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <fstream>
#include <iterator>

#include "engine/error.h"

namespace diffcalib::io {

nlohmann::json read_json(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  check(static_cast<bool>(f), path, ": cannot open");
  std::string text((std::istreambuf_iterator<char>(f)), {});
  try {
    return nlohmann::json::parse(text);
  } catch (const nlohmann::json::exception& e) {
    fail(path, ": not valid JSON (", e.what(), ")");
  }
}

Config Config::load(const std::string& path) {
  nlohmann::json j = read_json(path);
  check(j.is_object(), path, ": must hold a JSON object");
  return {std::move(j), path};
}

namespace {
template <typename T>
T need(const Config& c, const std::string& key, const std::optional<T>& fallback) {
  if (!c.has(key)) {
    check(fallback.has_value(), c.source(), ": missing key '", key, "'");
    return *fallback;
  }
  return T{};
}
}  // namespace

namespace {

// An integer of the JSON as int64, refusing one past its range (nlohmann keeps those
// as unsigned, and get<int64_t> would wrap them).
int64_t as_int64(const nlohmann::json& v, const std::string& source, const std::string& key) {
  check(v.is_number_integer(), source, ": '", key, "' must be an integer");
  check(!v.is_number_unsigned() || v.get<uint64_t>() <= static_cast<uint64_t>(INT64_MAX), source, ": '", key,
        "' is too large");
  return v.get<int64_t>();
}

void check_range(int64_t v, int64_t lo, int64_t hi, const std::string& source, const std::string& key) {
  check(v >= lo && v <= hi, source, ": '", key, "' is ", v, "; it must be between ", lo, " and ", hi);
}

}  // namespace

int64_t Config::integer(const std::string& key, std::optional<int64_t> fallback) const {
  if (!has(key)) return need(*this, key, fallback);
  return as_int64(j_[key], source_, key);
}

int64_t Config::integer_in(const std::string& key, int64_t lo, int64_t hi, std::optional<int64_t> fallback) const {
  const int64_t v = integer(key, fallback);
  check_range(v, lo, hi, source_, key);
  return v;
}

std::vector<int64_t> Config::integers_in(const std::string& key, size_t count, int64_t lo, int64_t hi,
                                         std::optional<int64_t> fallback) const {
  std::vector<int64_t> v = integers(key, count, fallback);
  for (int64_t x : v) check_range(x, lo, hi, source_, key);
  return v;
}

double Config::number_in(const std::string& key, double lo, double hi, std::optional<double> fallback) const {
  const double v = number(key, fallback);
  check(std::isfinite(v) && v >= lo && v <= hi, source_, ": '", key, "' is ", v, "; it must be between ", lo, " and ",
        hi);
  return v;
}

std::vector<std::string> Config::unknown_keys(const std::vector<std::string>& known) const {
  std::vector<std::string> out;
  if (!j_.is_object()) return out;
  for (auto it = j_.begin(); it != j_.end(); ++it)
    if (std::find(known.begin(), known.end(), it.key()) == known.end()) out.push_back(it.key());
  return out;
}

double Config::number(const std::string& key, std::optional<double> fallback) const {
  if (!has(key)) return need(*this, key, fallback);
  check(j_[key].is_number(), source_, ": '", key, "' must be a number");
  return j_[key].get<double>();
}

bool Config::boolean(const std::string& key, std::optional<bool> fallback) const {
  if (!has(key)) return need(*this, key, fallback);
  check(j_[key].is_boolean(), source_, ": '", key, "' must be true or false");
  return j_[key].get<bool>();
}

std::string Config::string(const std::string& key, std::optional<std::string> fallback) const {
  if (!has(key)) return need(*this, key, fallback);
  check(j_[key].is_string(), source_, ": '", key, "' must be a string");
  return j_[key].get<std::string>();
}

std::vector<std::string> Config::strings(const std::string& key) const {
  check(has(key) && j_[key].is_array(), source_, ": '", key, "' must be a list of strings");
  std::vector<std::string> out;
  for (auto& v : j_[key]) {
    check(v.is_string(), source_, ": '", key, "' must be a list of strings");
    out.push_back(v.get<std::string>());
  }
  return out;
}

std::vector<int64_t> Config::integers(const std::string& key, size_t count, std::optional<int64_t> fallback) const {
  if (!has(key)) {
    check(fallback.has_value(), source_, ": missing key '", key, "'");
    return std::vector<int64_t>(count, *fallback);
  }
  const auto& v = j_[key];
  if (v.is_number_integer()) return std::vector<int64_t>(count, as_int64(v, source_, key));
  check(v.is_array() && v.size() == count, source_, ": '", key, "' must be an integer or a list of ", count);
  std::vector<int64_t> out;
  for (auto& x : v) {
    check(x.is_number_integer(), source_, ": '", key, "' must hold integers");
    out.push_back(as_int64(x, source_, key));
  }
  return out;
}

}  // namespace diffcalib::io
