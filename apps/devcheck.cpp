// diffcalib-devcheck: `info` and `bench` alone, linked without the image and HDF5
// libraries, so the binary can be carried to a machine that has only a Vulkan
// driver (GPU checks; see tools/bench/README.md). Same failure contract as diffcalib.
#include <CLI/CLI.hpp>
#include <cstdio>

#include "apps/commands.h"

int main(int argc, char** argv) {
  CLI::App app{"diffcalib-devcheck: device information and benchmarks (diffcalib info / bench)"};
  app.require_subcommand(1);
  diffcalib::app::add_info_command(app);
  diffcalib::app::add_bench_command(app);
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "diffcalib-devcheck: error: %s\n", e.what());
    return 1;
  }
  return 0;
}
