// The diffcalib command line. Every failure ends here: one line on stderr, exit 1.
#include <CLI/CLI.hpp>
#include <cstdio>
#include <iostream>

#include "apps/commands.h"
#include "engine/error.h"

int main(int argc, char** argv) {
  CLI::App app{"diffcalib: single-image camera calibration (DiffCalib) on any Vulkan device"};
  app.require_subcommand(1);
  app.set_version_flag("--version", "diffcalib 0.1.0");
  diffcalib::app::add_calibrate_command(app);
  diffcalib::app::add_eval_command(app);
  diffcalib::app::add_info_command(app);
  diffcalib::app::add_bench_command(app);
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "diffcalib: error: %s\n", e.what());
    return 1;
  }
  return 0;
}
