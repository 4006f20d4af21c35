// The engine's exception type (and Cancelled, for a run stopped on request). Messages carry their context (op, tensor
// key, file, shapes) so the command line can print them as one line and exit.
#pragma once
#include <stdexcept>
#include <string>
#include <sstream>
#include <utility>
#include <cstdint>
#include <ostream>
#include <vector>

namespace diffcalib {

class Error : public std::runtime_error {
 public:
  explicit Error(const std::string& what) : std::runtime_error(what) {}
};

// A caller's value out of its range. The message starts with the parameter's name
// as the C++ options spell it (steps, ensemble, noise, processing_size, max_pixels,
// ...), so that a front end can word it as its own flag (apps/run_app.cpp).
class ParameterError : public Error {
 public:
  ParameterError(std::string parameter, const std::string& detail)
      : Error(parameter + " " + detail), parameter_(std::move(parameter)), detail_(detail) {}
  const std::string& parameter() const { return parameter_; }
  const std::string& detail() const { return detail_; }  // the message after the name

 private:
  std::string parameter_, detail_;
};

// The Vulkan device or driver failed (a call returned an error, no device exists):
// not the caller's input.
class DeviceError : public Error {
 public:
  explicit DeviceError(const std::string& what) : Error(what) {}
};

// A run stopped because its progress callback asked it to (diffusion::RunOptions::progress).
class Cancelled : public Error {
 public:
  Cancelled() : Error("cancelled") {}
};

// Shapes print as [1, 2, 3] in messages (defined in engine/graph/tensor.cpp).
std::ostream& operator<<(std::ostream& o, const std::vector<int64_t>& shape);

// A message from streamable parts: message("conv2d: weight ", shape, " ...").
template <typename... Parts>
std::string message(Parts&&... parts) {
  std::ostringstream s;
  (s << ... << std::forward<Parts>(parts));
  return s.str();
}

// Throws an Error with the message of `parts`: fail("conv2d: weight ", shape, " ...").
template <typename... Parts>
[[noreturn]] void fail(Parts&&... parts) {
  throw Error(message(std::forward<Parts>(parts)...));
}

template <typename... Parts>
void check(bool ok, Parts&&... parts) {
  if (!ok) fail(std::forward<Parts>(parts)...);
}

// check() for a caller's parameter: check_parameter(steps >= 1, "steps", "must be ...").
template <typename... Parts>
void check_parameter(bool ok, const char* parameter, Parts&&... parts) {
  if (!ok) throw ParameterError(parameter, message(std::forward<Parts>(parts)...));
}

}  // namespace diffcalib
