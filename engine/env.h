// Switches read from the environment, for comparisons (DIFFCALIB_WINOGRAD=0 and
// the like): on unless the variable is set to "0".
#pragma once
#include <cstdlib>
#include <string>

namespace diffcalib {

inline bool env_switch_on(const char* name) {
  const char* env = std::getenv(name);
  return env == nullptr || std::string(env) != "0";
}

}  // namespace diffcalib
