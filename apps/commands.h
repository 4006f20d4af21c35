// One function per subcommand; each registers its options and its callback.
#pragma once
#include <CLI/CLI.hpp>

namespace diffcalib::app {
void add_info_command(CLI::App& app);
void add_bench_command(CLI::App& app);
void add_calibrate_command(CLI::App& app);  // calibrate and solve
}  // namespace diffcalib::app
