#include "engine/io/config.h"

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

int64_t Config::integer(const std::string& key, std::optional<int64_t> fallback) const {
  if (!has(key)) return need(*this, key, fallback);
  check(j_[key].is_number_integer(), source_, ": '", key, "' must be an integer");
  return j_[key].get<int64_t>();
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
  if (v.is_number_integer()) return std::vector<int64_t>(count, v.get<int64_t>());
  check(v.is_array() && v.size() == count, source_, ": '", key, "' must be an integer or a list of ", count);
  std::vector<int64_t> out;
  for (auto& x : v) {
    check(x.is_number_integer(), source_, ": '", key, "' must hold integers");
    out.push_back(x.get<int64_t>());
  }
  return out;
}

}  // namespace diffcalib::io
