#include "engine/kernel_options.h"

#include <cstdlib>

#include "engine/error.h"

namespace diffcalib {

namespace {

// A switch that is on unless the variable is "0".
bool switched_off(const char* name) {
  const char* v = std::getenv(name);
  return v != nullptr && std::string(v) == "0";
}

}  // namespace

const char* kernel_family(const KernelOptions& o) { return o.cpu ? "cpu" : o.coopmat ? "coopmat" : "gpu"; }

KernelOptions kernel_options(KernelOptions o, const std::string& kind) {
  std::string k = kind;
  if (k.empty())
    if (const char* env = std::getenv("DIFFCALIB_KERNELS")) k = env;
  check(k.empty() || k == "cpu" || k == "gpu" || k == "coopmat",
        "kernel variants must be 'cpu', 'gpu' or 'coopmat', not '", k, "'");
  if (!k.empty()) {
    o.cpu = k == "cpu";
    o.coopmat = k == "coopmat";
  }
  if (switched_off("DIFFCALIB_WINOGRAD")) o.winograd = false;
  if (switched_off("DIFFCALIB_WINOGRAD2")) o.winograd2 = false;
  if (switched_off("DIFFCALIB_ATTENTION_ROWS")) o.attention_rows = false;
  if (switched_off("DIFFCALIB_STORAGE_OUTPUTS")) o.storage_outputs = false;
  return o;
}

}  // namespace diffcalib
