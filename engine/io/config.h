// diffusers config.json and the other JSON files of a model folder.
#pragma once
#include <nlohmann/json.hpp>

#include <optional>
#include <string>
#include <vector>

namespace diffcalib::io {

// Parses a JSON file; errors name the file and say what is wrong.
nlohmann::json read_json(const std::string& path);

// Typed access with defaults; a present key of the wrong type is an error naming it.
class Config {
 public:
  Config(nlohmann::json j, std::string source) : j_(std::move(j)), source_(std::move(source)) {}
  static Config load(const std::string& path);  // the file must hold a JSON object
  bool has(const std::string& key) const { return j_.contains(key) && !j_[key].is_null(); }
  int64_t integer(const std::string& key, std::optional<int64_t> fallback = std::nullopt) const;
  double number(const std::string& key, std::optional<double> fallback = std::nullopt) const;
  bool boolean(const std::string& key, std::optional<bool> fallback = std::nullopt) const;
  std::string string(const std::string& key, std::optional<std::string> fallback = std::nullopt) const;
  std::vector<std::string> strings(const std::string& key) const;
  // A list of integers, or one integer repeated `count` times (diffusers accepts both).
  std::vector<int64_t> integers(const std::string& key, size_t count, std::optional<int64_t> fallback = std::nullopt) const;
  // The same within [lo, hi]: a value outside is an error naming the key, the file
  // and the range, before anything divides by it or narrows it to a smaller type.
  int64_t integer_in(const std::string& key, int64_t lo, int64_t hi, std::optional<int64_t> fallback = std::nullopt) const;
  std::vector<int64_t> integers_in(const std::string& key, size_t count, int64_t lo, int64_t hi,
                                   std::optional<int64_t> fallback = std::nullopt) const;
  // A finite number within [lo, hi].
  double number_in(const std::string& key, double lo, double hi, std::optional<double> fallback = std::nullopt) const;
  // Keys present that are not in `known` (a typo such as processing_resolution).
  std::vector<std::string> unknown_keys(const std::vector<std::string>& known) const;
  const std::string& source() const { return source_; }
  const nlohmann::json& json() const { return j_; }

 private:
  nlohmann::json j_;
  std::string source_;
};

}  // namespace diffcalib::io
