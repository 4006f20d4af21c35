// Switches read from the environment, for comparisons: on unless the variable is
// set to "0" (the CPU-device kernels' DIFFCALIB_WINOGRAD, DIFFCALIB_WINOGRAD2,
// DIFFCALIB_SMALLCONV, DIFFCALIB_PIXELMAJOR, DIFFCALIB_ATTENTION_ROWS;
// DIFFCALIB_STORAGE_OUTPUTS, DIFFCALIB_HOIST).
#pragma once
#include <cstdlib>
#include <string>

namespace diffcalib {

inline bool env_switch_on(const char* name) {
  const char* env = std::getenv(name);
  return env == nullptr || std::string(env) != "0";
}

}  // namespace diffcalib
