// diffcalib-devcheck: `info` and `bench` alone, linked without the image and HDF5
// libraries, so the binary can be carried to a machine that has only a Vulkan
// driver (GPU checks: tools/bench/device_check.sh, docs/performance.md). Same failure contract as diffcalib.
#include <CLI/CLI.hpp>

#include "apps/commands.h"

int main(int argc, char** argv) {
  CLI::App app{"diffcalib-devcheck: device information and benchmarks (diffcalib info / bench)"};
  app.require_subcommand(1);
  diffcalib::app::add_info_command(app);
  diffcalib::app::add_bench_command(app);
  return diffcalib::app::run_app(app, argc, argv, "diffcalib-devcheck");
}
