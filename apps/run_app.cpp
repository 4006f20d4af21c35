// The shared ending of every command-line program: one line per failure, exit 1.
#include <cstdio>
#include <exception>
#include <new>
#include <string>

#include "engine/error.h"

#include "apps/commands.h"

namespace diffcalib::app {

namespace {

// The flag that sets an engine parameter (ParameterError::parameter).
std::string flag_of(const std::string& parameter) {
  if (parameter == "processing_size") return "--processing-res";
  std::string flag = "--" + parameter;
  for (char& c : flag)
    if (c == '_') c = '-';
  return flag;
}

}  // namespace

std::string error_line(const std::exception& e) {
  if (const auto* p = dynamic_cast<const ParameterError*>(&e)) return flag_of(p->parameter()) + " " + p->detail();
  return e.what();
}

int run_app(CLI::App& app, int argc, char** argv, const char* program) {
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    if (e.get_exit_code() == 0) return app.exit(e);  // --help, --version
    // one line, as every other failure (CLI11's own ending adds a second)
    std::fprintf(stderr, "%s: error: %s\n", program, e.what());
    return 1;
  } catch (const std::bad_alloc&) {
    std::fprintf(stderr, "%s: error: out of host memory\n", program);
    return 1;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "%s: error: %s\n", program, error_line(e).c_str());
    return 1;
  }
  return 0;
}

}  // namespace diffcalib::app
