// One function per subcommand; each registers its options and its callback.
#pragma once
#include <CLI/CLI.hpp>
#include <exception>
#include <string>

namespace diffcalib::app {
void add_info_command(CLI::App& app);
void add_bench_command(CLI::App& app);
void add_calibrate_command(CLI::App& app);  // calibrate and solve
void add_eval_command(CLI::App& app);
void add_model_command(CLI::App& app);  // model import and model check
void add_summary_command(CLI::App& app);
// The model `calibrate` and `eval` use without --model (throws when there is none).
std::string default_model();
// Parses and runs `app`; every failure ends as one line on stderr ("PROGRAM: error: ...")
// and exit status 1.
int run_app(CLI::App& app, int argc, char** argv, const char* program);
// An exception's message for the command line: the engine's parameter errors
// (ParameterError) worded as the flags that set them.
std::string error_line(const std::exception& e);
}  // namespace diffcalib::app
