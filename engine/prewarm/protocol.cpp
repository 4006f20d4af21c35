#include "engine/prewarm/protocol.h"

#include <algorithm>
#include <cstring>
#include <sstream>

#include "engine/error.h"
#include "engine/vk/shader_registry.h"

namespace diffcalib::prewarm {

uint64_t fnv1a(uint64_t h, const void* data, size_t n) {
  const auto* p = static_cast<const uint8_t*>(data);
  for (size_t i = 0; i < n; ++i) h = (h ^ p[i]) * 0x100000001b3ull;
  return h;
}

VkDeviceSize stand_in_range(const vk::KernelBinding& b, bool input) {
  if (input) return b.range_bits_zero ? kSpan : 256;
  return b.range_bits_zero ? 256 : 272;
}

uint64_t shaders_hash() {
  static const uint64_t hash = [] {
    uint64_t h = 0xcbf29ce484222325ull;
    for (const auto& s : vk::embedded_shaders()) {
      h = fnv1a(h, s.name, std::strlen(s.name) + 1);
      h = fnv1a(h, s.variant, std::strlen(s.variant) + 1);
      h = fnv1a(h, s.code, s.words * sizeof(uint32_t));
    }
    return h;
  }();
  return hash;
}

std::string encode(const vk::KernelUse& u) {
  std::ostringstream o;
  o << u.shader << ' ' << static_cast<int>(u.output) << ' ' << u.spec.size();
  for (uint32_t v : u.spec) o << ' ' << v;
  o << ' ' << u.bindings.size();
  for (const vk::KernelBinding& b : u.bindings) o << ' ' << static_cast<int64_t>(b.format) << ' ' << b.range_bits_zero;
  o << '\n';
  return o.str();
}

vk::KernelUse decode(const std::string& line) {
  std::istringstream in(line);
  vk::KernelUse u;
  int output = -1;
  size_t spec = 0, bindings = 0;
  in >> u.shader >> output >> spec;
  check(in && output >= 0 && output <= static_cast<int>(vk::Output::storage_f16) && spec <= 64, "bad kernel line '",
        line, "'");
  u.output = static_cast<vk::Output>(output);
  u.spec.resize(spec);
  for (uint32_t& v : u.spec) in >> v;
  in >> bindings;
  check(in && bindings <= 64, "bad kernel line '", line, "'");
  u.bindings.resize(bindings);
  for (vk::KernelBinding& b : u.bindings) {
    int64_t format = 0;
    in >> format >> b.range_bits_zero;
    b.format = static_cast<VkFormat>(format);
  }
  check(static_cast<bool>(in), "bad kernel line '", line, "'");
  return u;
}

std::string one_line(std::string s) {
  std::replace_if(s.begin(), s.end(), [](char c) { return c == '\n' || c == '\r'; }, ' ');
  return s;
}

}  // namespace diffcalib::prewarm
