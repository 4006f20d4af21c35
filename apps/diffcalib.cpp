// The diffcalib command line. Every failure ends here: one line on stderr, exit 1.
#include <CLI/CLI.hpp>

#include "apps/commands.h"

int main(int argc, char** argv) {
  CLI::App app{"diffcalib: single-image camera calibration (DiffCalib) on any Vulkan device"};
  app.require_subcommand(1);
  app.set_version_flag("--version", "diffcalib " DIFFCALIB_VERSION);  // CMake's PROJECT_VERSION
  diffcalib::app::add_calibrate_command(app);
  diffcalib::app::add_eval_command(app);
  diffcalib::app::add_info_command(app);
  diffcalib::app::add_bench_command(app);
  diffcalib::app::add_model_command(app);
  diffcalib::app::add_summary_command(app);
  return diffcalib::app::run_app(app, argc, argv, "diffcalib");
}
