// Kernel compiles in a second process, for drivers that compile a kernel at its first
// dispatch. lavapipe (llvmpipe) does: vkCreateComputePipelines only translates the
// SPIR-V, and the LLVM compile, seconds for a large kernel, runs on the queue's one
// thread when the kernel is first dispatched. So a cold start compiles a U-Net's 30-40
// kernels one after another while the other cores wait, and the pipeline workers
// (PipelineCache) cannot help.
//
// A Prewarmer starts a compile process (the diffcalib-prewarm program, which calls
// serve_compiles) that opens the same physical device. For each kernel a recorded
// program will dispatch (Program::kernel_uses) that process creates the same pipeline,
// binds views of the same formats over a small buffer and dispatches it with no
// workgroups: lavapipe compiles it and writes the code to Mesa's shader cache, where
// the main device finds it when it gets there. A thread of the Prewarmer's own sends
// the kernels from the last one dispatched, so it meets the program's own compiles
// halfway, and leaves to the run the kernels it has reached (events the program sets
// before each kernel's first dispatch, Program::track_progress). The process ends
// whenever nothing is queued. Nothing it does reaches the main device but that cache:
// results are the same bits.
//
// Why a process and not a second device here: a compile cannot be interrupted, and
// one still under way in this process when exit() runs its handlers (a caller that
// never closes its calibrator) would have LLVM's static state destroyed under it. A
// process of its own is killed instead; at worst a cache entry is not written.
//
// Kernels known to be compiled (run once, or warmed) are listed by a hash in the
// pipeline cache folder (Context::cache_dir), so a warm start does no work twice.
#pragma once
#include <condition_variable>
#include <cstdint>
#include <deque>
#include <map>
#include <memory>
#include <mutex>
#include <set>
#include <string>
#include <thread>
#include <vector>

#include "engine/vk/context.h"
#include "engine/vk/kernel_warmer.h"
#include "engine/vk/program.h"

namespace diffcalib::prewarm {

class Prewarmer : public vk::KernelWarmer {
 public:
  // Whether a runtime on `ctx` keeps one: on lavapipe with a pipeline cache folder,
  // at least 2 cores and the compile program (program_path). DIFFCALIB_PREWARM=0
  // turns it off, =1 on for any device.
  static bool wanted(const vk::Context& ctx);
  // The diffcalib-prewarm program: $DIFFCALIB_PREWARM_PROGRAM, else the first found
  // beside this process's executable, beside the library or executable that holds
  // this code (and in its ../libexec/diffcalib), in the install's libexec folder, in
  // the build tree. Empty where there is none.
  static std::string program_path();

  explicit Prewarmer(const vk::Context& ctx);
  ~Prewarmer() override;  // stop()
  Prewarmer(const Prewarmer&) = delete;
  Prewarmer& operator=(const Prewarmer&) = delete;

  // Queues the kernels of a recorded program (in the order it dispatches them)
  // that are not known to be compiled. `progress`, where given, holds per kernel the
  // event set just before its first dispatch (Program::track_progress): a kernel whose
  // event is set has been reached by the run, which compiles it itself, so the
  // compile process is not asked for it.
  void warm(const std::vector<vk::KernelUse>& uses, const std::vector<VkEvent>& progress = {}) override;
  // Drops the queued kernels that look at these events (their program is going).
  void forget(const std::vector<VkEvent>& progress) override;
  // The program ran, so its kernels are compiled and in the driver's cache: they
  // leave the queue and are remembered.
  void ran(const std::vector<vk::KernelUse>& uses) override;

  // Drops what is queued, ends the compile process (a compile under way is killed)
  // and the thread; warm() then does nothing.
  void stop();

  // For tests: waits until the queue is empty and no compile is under way.
  void wait_idle();
  size_t compiled() const;  // kernels compiled in the compile process
  size_t skipped() const;   // kernels left to the run, which had reached them
  // Why the compile process could not work (it then warms nothing); empty while it can.
  std::string failure() const;
  // The compile process's validation messages, where the main device validates
  // (Context::validation_enabled); clears them.
  std::vector<std::string> take_validation_messages() override;

 private:
  class CompileProcess;
  uint64_t hash(const vk::KernelUse& u);  // with mutex_ held
  void remember(uint64_t h);          // with mutex_ held
  void loop();

  std::string device_;     // the main device's index, for the compile process
  bool validation_ = false;
  std::string list_path_;  // the file of compiled kernels' hashes; empty: kept in memory only
  std::string salt_;       // what else the driver's cache depends on (MESA_SHADER_CACHE_DIR)
  std::map<std::pair<std::string, vk::Output>, uint64_t> spirv_hashes_;
  std::set<uint64_t> compiled_set_;
  struct Job {
    uint64_t hash;
    vk::KernelUse use;
    VkEvent reached;  // set once the run has reached this kernel; null: not known
  };
  std::deque<Job> queue_;
  VkDevice main_device_ = VK_NULL_HANDLE;  // where the events live
  mutable std::mutex mutex_;
  std::condition_variable wake_, idle_;
  bool stopping_ = false, busy_ = false;
  uint64_t compiling_ = 0;  // the hash of the kernel under way while busy_
  size_t compiled_ = 0, skipped_ = 0;
  std::string failure_;
  std::vector<std::string> validation_messages_;
  std::unique_ptr<CompileProcess> process_;  // the thread's own
  int process_id_ = 0;                      // its pid while it may be killed (stop), with mutex_
  std::thread thread_;
};

// The compile process's side (the diffcalib-prewarm program's main): opens device
// argv[1] (validated where argv[2] is "1"), then compiles each kernel read from stdin
// and answers on stdout, until stdin ends. argv[3], where given, is the parent's pid:
// the process ends with it. Returns the exit status.
int serve_compiles(int argc, char** argv);

// A Prewarmer where the device wants one (Prewarmer::wanted), else null.
std::unique_ptr<vk::KernelWarmer> make_warmer(const vk::Context& ctx);

}  // namespace diffcalib::prewarm
