// Shared test helpers: one Runtime per test binary with the validation layer on
// (any validation message fails the test that caused it), random tensors, and
// comparison against CPU references.
#pragma once
#include <gtest/gtest.h>

#include <filesystem>
#include <map>
#include <utility>
#include <vector>
#include <memory>
#include <random>
#include <string>

#include "engine/graph/executor.h"
#include "engine/graph/graph.h"
#include "engine/runtime.h"

namespace diffcalib::testing {

// The process-wide runtime used by tests (validation on when the layer is installed,
// which the test script ensures; DIFFCALIB_TEST_NO_VALIDATION=1 turns it off).
Runtime& runtime();
// A runtime of its own with a device-memory budget (validation as runtime(); 0: the
// device's memory), and with `kernels` ("cpu", "gpu") where given.
std::unique_ptr<Runtime> budget_runtime(uint64_t max_device_memory, const std::string& kernels = "");
// A runtime that uses the GPU kernel variants even on a CPU device, so both are tested.
Runtime& gpu_kernel_runtime();
// A runtime of the cooperative-matrix family (KernelOptions::coopmat) whose kernels
// plan for subgroups of `subgroup_size` (0: the device's), or null where the device
// or the build has no such kernels.
Runtime* coopmat_runtime(int subgroup_size = 0);
// Why coopmat_runtime() is null, for a test to skip with; a failure instead where
// DIFFCALIB_REQUIRE_COOPMAT=1 (scripts/test-newest-mesa, on a driver that has them).
#define SKIP_WITHOUT_COOPMAT()                                                                       \
  do {                                                                                               \
    if (::diffcalib::testing::coopmat_runtime() == nullptr) {                                        \
      if (::diffcalib::testing::coopmat_required())                                                  \
        FAIL() << "DIFFCALIB_REQUIRE_COOPMAT=1: " << ::diffcalib::testing::coopmat_unavailable();   \
      GTEST_SKIP() << ::diffcalib::testing::coopmat_unavailable();                                  \
    }                                                                                                \
  } while (0)
bool coopmat_required();
const std::string& coopmat_unavailable();
// A runtime whose per-binding limit is `elements`, so ops must split their dispatches.
Runtime& small_binding_runtime(uint64_t elements);
// A runtime that writes every output through a storage texel buffer, never a
// storage buffer (the path fp16 outputs and oversized windows take).
Runtime& texel_output_runtime();

// Fails the current test if the validation layer reported anything.
class VulkanTest : public ::testing::Test {
 protected:
  void TearDown() override;
};
// Collects (and clears) validation messages of every runtime the tests made.
std::vector<std::string> take_all_validation_messages();

// A fresh folder per test (named after it), removed afterwards.
// Runs a shell command line, capturing stdout and stderr and the exit code.
struct CliRun {
  int code;
  std::string out, err;
};
CliRun run_command(const std::string& command_line);

class TempDirTest : public ::testing::Test {
 protected:
  void SetUp() override;
  void TearDown() override;
  std::filesystem::path dir_;
};

HostTensor random_tensor(const Shape& s, std::mt19937& rng, float lo = -1.0f, float hi = 1.0f);

// A zip archive of stored entries (name -> bytes), as release archives and
// PyTorch checkpoints are.
void write_zip(const std::string& path, const std::vector<std::pair<std::string, std::string>>& entries);
// A PyTorch checkpoint as torch.save writes one (zip + pickle protocol 2): an
// OrderedDict of float32 tensors, read back by io::open_torch.
void write_torch_checkpoint(const std::string& path, const std::map<std::string, HostTensor>& tensors);
HostTensor rounded_to_half(const HostTensor& t);

using diffcalib::compare;  // engine/graph/tensor.h
using diffcalib::Diff;

// Asserts max |got - want| <= atol + rtol * max |want|, printing both.
void expect_close(const HostTensor& got, const HostTensor& want, double rtol, double atol, const std::string& what);

// Builds nothing: runs an already built graph with the given inputs and returns the named outputs.
std::map<std::string, HostTensor> run(Runtime& rt, const Graph& g, const std::map<std::string, HostTensor>& inputs,
                                      const std::vector<std::string>& outputs);

}  // namespace diffcalib::testing
