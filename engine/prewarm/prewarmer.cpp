#include "engine/prewarm/prewarmer.h"

#include <dlfcn.h>
#include <fcntl.h>
#include <signal.h>
#include <spawn.h>
#include <sys/prctl.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <array>
#include <cerrno>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <sstream>
#include <utility>

#include "engine/error.h"
#include "engine/vk/context.h"
#include "engine/vk/pipeline.h"
#include "engine/vk/shader_registry.h"

#include "engine/prewarm/protocol.h"

extern char** environ;

namespace diffcalib::prewarm {

using namespace vk;

class Prewarmer::CompileProcess {
 public:
  // Starts the program (quick: it opens its device on its own time, before its
  // first answer).
  CompileProcess(const std::string& program, const std::string& device, bool validation) {
    int sv[2];
    check(socketpair(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0, sv) == 0, "socketpair: ", std::strerror(errno));
    // Above 2, so that the dup2s below are real ones (a caller may have closed its
    // stdin or stdout, and a dup2 onto itself would keep close-on-exec).
    for (int& fd : sv) {
      if (fd > 2) continue;
      const int moved = fcntl(fd, F_DUPFD_CLOEXEC, 3);
      close(fd);
      fd = moved;
    }
    if (sv[0] < 0 || sv[1] < 0) {
      for (int fd : sv)
        if (fd >= 0) close(fd);
      fail("cannot open a socket to ", kProgram, ": ", std::strerror(errno));
    }
    posix_spawn_file_actions_t files;
    posix_spawn_file_actions_init(&files);
    posix_spawn_file_actions_adddup2(&files, sv[1], 0);
    posix_spawn_file_actions_adddup2(&files, sv[1], 1);
    posix_spawn_file_actions_addopen(&files, 2, "/dev/null", O_WRONLY, 0);  // the driver's banner, not ours
    posix_spawn_file_actions_addclosefrom_np(&files, 3);
    posix_spawnattr_t attr;
    posix_spawnattr_init(&attr);
    sigset_t none, defaults;
    sigemptyset(&none);
    sigemptyset(&defaults);
    sigaddset(&defaults, SIGPIPE);
    posix_spawnattr_setsigmask(&attr, &none);
    posix_spawnattr_setsigdefault(&attr, &defaults);
    posix_spawnattr_setflags(&attr, POSIX_SPAWN_SETSIGMASK | POSIX_SPAWN_SETSIGDEF);
    std::string validate = validation ? "1" : "0", parent = std::to_string(getpid());
    std::string name = program, index = device;
    char* argv[] = {name.data(), index.data(), validate.data(), parent.data(), nullptr};
    const int rc = posix_spawn(&pid_, program.c_str(), &files, &attr, argv, environ);
    posix_spawn_file_actions_destroy(&files);
    posix_spawnattr_destroy(&attr);
    close(sv[1]);
    if (rc != 0) {
      close(sv[0]);
      pid_ = 0;
      fail("cannot start ", program, ": ", std::strerror(rc));
    }
    fd_ = sv[0];
  }

  // Closes its stdin, which ends it, and reaps it.
  ~CompileProcess() {
    if (fd_ >= 0) close(fd_);
    int status = 0;
    while (pid_ > 0 && waitpid(pid_, &status, 0) < 0 && errno == EINTR) {
    }
  }
  CompileProcess(const CompileProcess&) = delete;
  CompileProcess& operator=(const CompileProcess&) = delete;

  pid_t pid() const { return pid_; }
  // It ended, or cannot work: no more kernels go to it.
  bool ended() const { return ended_; }

  // Compiles one kernel there and returns its validation messages. Throws where the
  // kernel failed (ended() then says whether the process can go on).
  std::vector<std::string> compile(const KernelUse& u) {
    if (!ready_) {
      const std::string hello = read_line();
      if (hello.rfind("failed ", 0) == 0) end_with(hello.substr(7));
      std::ostringstream want;
      want << "ready " << std::hex << shaders_hash();
      if (hello != want.str()) end_with(std::string(kProgram) + " holds other shaders than this library");
      ready_ = true;
    }
    send_all(encode(u));
    const std::string reply = read_line();
    if (reply.rfind("error ", 0) == 0) fail(reply.substr(6));
    check(reply.rfind("ok ", 0) == 0, "unexpected answer from ", kProgram, ": '", reply, "'");
    std::vector<std::string> messages(std::stoul(reply.substr(3)));
    for (std::string& m : messages) m = read_line();
    return messages;
  }

 private:
  [[noreturn]] void end_with(const std::string& why) {
    ended_ = true;
    fail(why);
  }

  void send_all(const std::string& text) {
    for (size_t done = 0; done < text.size();) {
      const ssize_t n = send(fd_, text.data() + done, text.size() - done, MSG_NOSIGNAL);  // no SIGPIPE here
      if (n < 0 && errno == EINTR) continue;
      if (n <= 0) end_with(std::string(kProgram) + " ended");
      done += static_cast<size_t>(n);
    }
  }

  std::string read_line() {
    for (;;) {
      if (const size_t end = buffer_.find('\n'); end != std::string::npos) {
        std::string line = buffer_.substr(0, end);
        buffer_.erase(0, end + 1);
        return line;
      }
      char chunk[4096];
      const ssize_t n = recv(fd_, chunk, sizeof chunk, 0);
      if (n < 0 && errno == EINTR) continue;
      if (n <= 0) end_with(std::string(kProgram) + " ended without an answer");
      buffer_.append(chunk, static_cast<size_t>(n));
    }
  }

  pid_t pid_ = 0;
  int fd_ = -1;
  std::string buffer_;
  bool ready_ = false, ended_ = false;
};

bool Prewarmer::wanted(const Context& ctx) {
  if (const char* env = std::getenv("DIFFCALIB_PREWARM")) return std::string(env) != "0";
  return ctx.info().driver_id == VK_DRIVER_ID_MESA_LLVMPIPE && !ctx.cache_dir().empty() &&
         std::thread::hardware_concurrency() >= 2 && !program_path().empty();
}

std::string Prewarmer::program_path() {
  namespace fs = std::filesystem;
  const auto runnable = [](const fs::path& p) {
    std::error_code ec;
    return fs::is_regular_file(p, ec) && access(p.c_str(), X_OK) == 0;
  };
  if (const char* env = std::getenv("DIFFCALIB_PREWARM_PROGRAM")) return runnable(env) ? env : "";
  std::vector<fs::path> places;
  std::error_code ec;
  if (const fs::path exe = fs::read_symlink("/proc/self/exe", ec); !ec) places.push_back(exe.parent_path() / kProgram);
  static const int anchor = 0;  // an object of this module, to ask which file holds it
  Dl_info info{};
  if (dladdr(&anchor, &info) && info.dli_fname && *info.dli_fname) {
    const fs::path module = fs::absolute(info.dli_fname, ec).parent_path();
    places.push_back(module / kProgram);
    places.push_back(module / ".." / "libexec" / "diffcalib" / kProgram);
  }
#ifdef DIFFCALIB_PREWARM_INSTALLED
  places.push_back(DIFFCALIB_PREWARM_INSTALLED);
#endif
#ifdef DIFFCALIB_PREWARM_BUILT
  places.push_back(DIFFCALIB_PREWARM_BUILT);
#endif
  for (const fs::path& p : places)
    if (runnable(p)) return p.lexically_normal().string();
  return "";
}

Prewarmer::Prewarmer(const Context& ctx)
    : device_(std::to_string(ctx.info().index)), validation_(ctx.validation_enabled()), main_device_(ctx.device()) {
  if (const char* dir = std::getenv("MESA_SHADER_CACHE_DIR")) salt_ = dir;
  if (!ctx.cache_dir().empty()) {
    list_path_ = ctx.cache_dir() + "/compiled-kernels-" + ctx.pipeline_cache_uuid_hex() + ".txt";
    std::ifstream f(list_path_);
    std::string line;
    while (std::getline(f, line))
      if (line.size() == 16) compiled_set_.insert(std::strtoull(line.c_str(), nullptr, 16));
  }
  thread_ = std::thread([this] { loop(); });
}

Prewarmer::~Prewarmer() { stop(); }

void Prewarmer::stop() {
  {
    std::lock_guard lock(mutex_);
    stopping_ = true;
    queue_.clear();
    // not yet reaped (that waits for process_id_ to be cleared), so the pid is still ours
    if (process_id_ > 0) kill(process_id_, SIGKILL);
  }
  wake_.notify_all();
  if (thread_.joinable()) thread_.join();
  process_.reset();
  process_id_ = 0;
  idle_.notify_all();
}

uint64_t Prewarmer::hash(const KernelUse& u) {
  auto [it, added] = spirv_hashes_.try_emplace({u.shader, u.output}, 0);
  if (added) {
    uint64_t h = 0xcbf29ce484222325ull;
    if (const EmbeddedShader* s = find_embedded_shader(u.shader, variant_name(u.output)))
      h = fnv1a(h, s->code, s->words * sizeof(uint32_t));
    it->second = h;
  }
  uint64_t h = fnv1a(it->second, salt_.data(), salt_.size());
  h = fnv1a(h, u.shader.data(), u.shader.size() + 1);
  h = fnv1a(h, u.spec.data(), u.spec.size() * sizeof(uint32_t));
  for (const KernelBinding& b : u.bindings) {
    const uint32_t v[2] = {static_cast<uint32_t>(b.format), b.range_bits_zero ? 1u : 0u};
    h = fnv1a(h, v, sizeof v);
  }
  return h;
}

void Prewarmer::remember(uint64_t h) {
  if (!compiled_set_.insert(h).second || list_path_.empty()) return;
  // Appends of one short line: processes sharing the folder do not interleave them.
  std::error_code ec;
  std::filesystem::create_directories(std::filesystem::path(list_path_).parent_path(), ec);
  if (std::FILE* f = std::fopen(list_path_.c_str(), "a")) {
    std::fprintf(f, "%016llx\n", static_cast<unsigned long long>(h));
    std::fclose(f);
  }
}

void Prewarmer::warm(const std::vector<KernelUse>& uses, const std::vector<VkEvent>& progress) {
  // For tools/bench/compile_times.py: every kernel a program uses, as the compile
  // process would get it, whether or not it is compiled already.
  if (const char* log = std::getenv("DIFFCALIB_PREWARM_LOG"); log && *log) {
    if (std::FILE* f = std::fopen(log, "a")) {
      for (const KernelUse& u : uses) std::fputs(encode(u).c_str(), f);
      std::fclose(f);
    }
  }
  {
    std::lock_guard lock(mutex_);
    if (!failure_.empty() || stopping_) return;
    for (size_t i = 0; i < uses.size(); ++i) {
      const uint64_t h = hash(uses[i]);
      if (compiled_set_.count(h) || (busy_ && compiling_ == h)) continue;  // known, or under way
      bool queued = false;
      for (const Job& q : queue_) queued |= q.hash == h;
      if (!queued) queue_.push_back({h, uses[i], i < progress.size() ? progress[i] : VK_NULL_HANDLE});
    }
  }
  wake_.notify_all();
}

void Prewarmer::forget(const std::vector<VkEvent>& progress) {
  std::lock_guard lock(mutex_);
  std::erase_if(queue_, [&](const Job& q) {
    return q.reached && std::find(progress.begin(), progress.end(), q.reached) != progress.end();
  });
  if (queue_.empty() && !busy_) idle_.notify_all();
}

void Prewarmer::ran(const std::vector<KernelUse>& uses) {
  std::lock_guard lock(mutex_);
  for (const KernelUse& u : uses) {
    const uint64_t h = hash(u);
    remember(h);
    std::erase_if(queue_, [h](const Job& q) { return q.hash == h; });
  }
  if (queue_.empty() && !busy_) idle_.notify_all();
}

void Prewarmer::wait_idle() {
  std::unique_lock lock(mutex_);
  idle_.wait(lock, [this] { return (queue_.empty() && !busy_) || stopping_; });
}

size_t Prewarmer::compiled() const {
  std::lock_guard lock(mutex_);
  return compiled_;
}

size_t Prewarmer::skipped() const {
  std::lock_guard lock(mutex_);
  return skipped_;
}

std::vector<std::string> Prewarmer::take_validation_messages() {
  std::lock_guard lock(mutex_);
  return std::exchange(validation_messages_, {});
}

std::string Prewarmer::failure() const {
  std::lock_guard lock(mutex_);
  return failure_;
}

void Prewarmer::loop() {
  std::unique_lock lock(mutex_);
  for (;;) {
    wake_.wait(lock, [this] { return stopping_ || !queue_.empty(); });
    if (stopping_) return;
    Job job = std::move(queue_.back());
    queue_.pop_back();
    // The run got here first: it compiles this one itself.
    if (job.reached && vkGetEventStatus(main_device_, job.reached) == VK_EVENT_SET) {
      ++skipped_;
      if (queue_.empty()) idle_.notify_all();
      continue;
    }
    const uint64_t h = job.hash;
    busy_ = true;
    compiling_ = h;
    std::string error;
    if (!process_) {
      try {
        const std::string program = program_path();
        check(!program.empty(), "no ", kProgram, " program found (DIFFCALIB_PREWARM_PROGRAM names one)");
        process_ = std::make_unique<CompileProcess>(program, device_, validation_);
        process_id_ = process_->pid();
      } catch (const std::exception& e) {
        error = e.what();
      }
    }
    std::vector<std::string> messages;
    if (process_) {
      lock.unlock();
      try {
        messages = process_->compile(job.use);
      } catch (const std::exception& e) {
        error = e.what();
      }
      lock.lock();
    }
    if (stopping_) {  // stop() killed it
      busy_ = false;
      return;
    }
    for (std::string& m : messages) validation_messages_.push_back(std::move(m));
    if (error.empty()) {
      ++compiled_;
      remember(h);
    } else if (!process_ || process_->ended()) {
      // No compile process: nothing more can be warmed. The main device compiles
      // everything itself, as without a Prewarmer.
      failure_ = error;
      queue_.clear();
    }
    if (queue_.empty() && process_) {
      // Idle: the process ends (the next program starts another), so that none
      // outlives the work it was started for.
      std::unique_ptr<CompileProcess> done = std::move(process_);
      process_id_ = 0;
      lock.unlock();
      done.reset();
      lock.lock();
    }
    busy_ = false;
    if (queue_.empty()) idle_.notify_all();
  }
}

std::unique_ptr<vk::KernelWarmer> make_warmer(const vk::Context& ctx) {
  if (!Prewarmer::wanted(ctx)) return nullptr;
  return std::make_unique<Prewarmer>(ctx);
}

}  // namespace diffcalib::prewarm
