#include "tests/testing.h"

#include "engine/error.h"

#include <array>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <sys/wait.h>
#include <cstdlib>
#include <unistd.h>
#include <memory>
#include <zlib.h>

namespace diffcalib::testing {

namespace {
bool validation_wanted() {
  const char* off = std::getenv("DIFFCALIB_TEST_NO_VALIDATION");
  return !(off && std::string(off) == "1");
}

// DIFFCALIB_TEST_OFFSET_ALIGNMENT=256 runs the tests' runtimes with buffer-offset
// alignments raised to that many bytes (ContextOptions::min_offset_alignment).
vk::ContextOptions test_context() {
  vk::ContextOptions c;
  c.validation = validation_wanted();
  if (const char* a = std::getenv("DIFFCALIB_TEST_OFFSET_ALIGNMENT"))
    c.min_offset_alignment = std::strtoull(a, nullptr, 10);
  return c;
}
}  // namespace

namespace {
// The runtimes below live until every test has run, then a test environment
// destroys them, before the static destructors: the validation layers of Vulkan
// 1.4 abort at exit when a device outlives their own statics (and their compile
// processes, Prewarmer, are killed with them).
std::vector<std::unique_ptr<Runtime>>& owned_runtimes() {
  static std::vector<std::unique_ptr<Runtime>> all;
  return all;
}
std::vector<Runtime*>& lasting_runtimes() {
  static std::vector<Runtime*> all;
  return all;
}
Runtime* lasting_runtime(const RuntimeOptions& o) {
  owned_runtimes().push_back(std::make_unique<Runtime>(o));
  lasting_runtimes().push_back(owned_runtimes().back().get());
  return lasting_runtimes().back();
}
class RuntimesEnd : public ::testing::Environment {
 public:
  void TearDown() override {
    lasting_runtimes().clear();
    while (!owned_runtimes().empty()) owned_runtimes().pop_back();  // the newest first
  }
};
[[maybe_unused]] ::testing::Environment* const runtimes_end = ::testing::AddGlobalTestEnvironment(new RuntimesEnd);
}  // namespace

Runtime& runtime() {
  static Runtime* rt = [] {
    RuntimeOptions o;
    o.context = test_context();
    return lasting_runtime(o);
  }();
  return *rt;
}

std::unique_ptr<Runtime> budget_runtime(uint64_t max_device_memory, const std::string& kernels) {
  RuntimeOptions o;
  o.context = test_context();
  o.max_device_memory = max_device_memory;
  if (!kernels.empty()) o.context.kernels = kernels;
  return std::make_unique<Runtime>(o);
}

Runtime& gpu_kernel_runtime() {
  static Runtime* rt = [] {
    RuntimeOptions o;
    o.context = test_context();
    o.context.kernels = "gpu";
    return lasting_runtime(o);
  }();
  return *rt;
}

namespace {
struct CoopmatRuntimes {
  std::map<int, Runtime*> by_subgroup_size;
  std::string unavailable;  // the context's error where there are none
};
CoopmatRuntimes& coopmat_runtimes() {
  static CoopmatRuntimes r;
  return r;
}
}  // namespace

Runtime* coopmat_runtime(int subgroup_size) {
  CoopmatRuntimes& all = coopmat_runtimes();
  if (!all.unavailable.empty()) return nullptr;
  auto& rt = all.by_subgroup_size[subgroup_size];
  if (!rt) {
    RuntimeOptions o;
    o.context = test_context();
    o.context.kernels = "coopmat";
    o.context.coopmat_subgroup_size = subgroup_size;
    try {
      rt = lasting_runtime(o);
    } catch (const Error& e) {
      all.unavailable = e.what();
      all.by_subgroup_size.erase(subgroup_size);
      return nullptr;
    }
  }
  return rt;
}

bool coopmat_required() {
  const char* v = std::getenv("DIFFCALIB_REQUIRE_COOPMAT");
  return v != nullptr && std::string(v) == "1";
}

const std::string& coopmat_unavailable() {
  coopmat_runtime();
  return coopmat_runtimes().unavailable;
}

namespace {
std::map<uint64_t, Runtime*>& small_runtimes() {
  static std::map<uint64_t, Runtime*> rts;
  return rts;
}
}  // namespace

std::vector<std::string> take_all_validation_messages() {
  std::vector<std::string> all = runtime().context().take_validation_messages();
  for (Runtime* rt : {&gpu_kernel_runtime(), &texel_output_runtime()}) {
    auto more = rt->context().take_validation_messages();
    all.insert(all.end(), more.begin(), more.end());
  }
  for (auto& [n, rt] : small_runtimes()) {
    auto m = rt->context().take_validation_messages();
    all.insert(all.end(), m.begin(), m.end());
  }
  for (auto& [n, rt] : coopmat_runtimes().by_subgroup_size) {
    auto m = rt->context().take_validation_messages();
    all.insert(all.end(), m.begin(), m.end());
  }
  // and their compile processes' (a compile still under way reports to a later test)
  for (Runtime* rt : lasting_runtimes())
    if (rt->warmer())
      for (std::string& m : rt->warmer()->take_validation_messages()) all.push_back("compile process: " + m);
  return all;
}

Runtime& texel_output_runtime() {
  static Runtime* rt = [] {
    RuntimeOptions o;
    o.context = test_context();
    o.context.storage_outputs = false;
    return lasting_runtime(o);
  }();
  return *rt;
}

Runtime& small_binding_runtime(uint64_t elements) {
  auto& rt = small_runtimes()[elements];
  if (!rt) {
    RuntimeOptions o;
    o.context = test_context();
    o.context.max_binding_elements = elements;
    rt = lasting_runtime(o);
  }
  return *rt;
}

void VulkanTest::TearDown() {
  auto messages = take_all_validation_messages();
  for (const auto& m : messages) ADD_FAILURE() << "validation: " << m;
}

void TempDirTest::SetUp() {
  const auto* info = ::testing::UnitTest::GetInstance()->current_test_info();
  std::string name = "diffcalib-";
  name += std::to_string(::getpid());
  name += '-';
  name += info->test_suite_name();
  name += '-';
  name += info->name();
  dir_ = std::filesystem::temp_directory_path() / name;
  std::filesystem::remove_all(dir_);
  std::filesystem::create_directories(dir_);
}

void TempDirTest::TearDown() { std::filesystem::remove_all(dir_); }

HostTensor random_tensor(const Shape& s, std::mt19937& rng, float lo, float hi) {
  std::uniform_real_distribution<float> u(lo, hi);
  HostTensor t(s);
  for (auto& v : t.data) v = u(rng);
  return t;
}

HostTensor rounded_to_half(const HostTensor& t) {
  HostTensor r = t;
  for (auto& v : r.data) v = round_to_half(v);
  return r;
}

void expect_close(const HostTensor& got, const HostTensor& want, double rtol, double atol, const std::string& what) {
  ASSERT_EQ(got.shape, want.shape) << what;
  Diff d = compare(got, want);
  double tol = atol + rtol * d.max_ref;
  EXPECT_LE(d.max_abs, tol) << what << ": max abs error " << d.max_abs << " (max |ref| " << d.max_ref
                            << ", tolerance " << tol << ")";
}

std::map<std::string, HostTensor> run(Runtime& rt, const Graph& g, const std::map<std::string, HostTensor>& inputs,
                                      const std::vector<std::string>& outputs) {
  Executor ex(rt, g);
  for (const auto& [name, t] : inputs) ex.set_input(name, t.data);
  ex.run();
  std::map<std::string, HostTensor> out;
  for (const auto& name : outputs) out[name] = ex.read(name);
  return out;
}

CliRun run_command(const std::string& command_line) {
  namespace fs = std::filesystem;
  const fs::path err = fs::temp_directory_path() / ("diffcalib-cli-" + std::to_string(::getpid()) + ".err");
  const std::string cmd = command_line + " 2>" + err.string();
  FILE* p = popen(cmd.c_str(), "r");
  std::string out;
  std::array<char, 4096> buf;
  while (size_t n = fread(buf.data(), 1, buf.size(), p)) out.append(buf.data(), n);
  const int status = pclose(p);
  std::ifstream f(err);
  std::string e((std::istreambuf_iterator<char>(f)), {});
  fs::remove(err);
  return {WEXITSTATUS(status), out, e};
}

namespace {
void put_le(std::string& out, uint64_t v, int bytes) {
  for (int i = 0; i < bytes; ++i) out.push_back(static_cast<char>((v >> (8 * i)) & 0xff));
}
}  // namespace

void write_zip(const std::string& path, const std::vector<std::pair<std::string, std::string>>& entries) {
  std::string out, directory;
  for (const auto& [name, bytes] : entries) {
    const uint32_t crc = static_cast<uint32_t>(
        crc32(0L, reinterpret_cast<const Bytef*>(bytes.data()), static_cast<uInt>(bytes.size())));
    const uint64_t offset = out.size();
    put_le(out, 0x04034b50, 4), put_le(out, 20, 2), put_le(out, 0, 2), put_le(out, 0, 2), put_le(out, 0, 4);
    put_le(out, crc, 4), put_le(out, bytes.size(), 4), put_le(out, bytes.size(), 4);
    put_le(out, name.size(), 2), put_le(out, 0, 2);
    out += name;
    out += bytes;
    put_le(directory, 0x02014b50, 4), put_le(directory, 20, 2), put_le(directory, 20, 2), put_le(directory, 0, 2);
    put_le(directory, 0, 2), put_le(directory, 0, 4), put_le(directory, crc, 4), put_le(directory, bytes.size(), 4);
    put_le(directory, bytes.size(), 4), put_le(directory, name.size(), 2), put_le(directory, 0, 2);
    put_le(directory, 0, 2), put_le(directory, 0, 2), put_le(directory, 0, 2), put_le(directory, 0, 4);
    put_le(directory, offset, 4);
    directory += name;
  }
  const uint64_t at = out.size();
  out += directory;
  put_le(out, 0x06054b50, 4), put_le(out, 0, 2), put_le(out, 0, 2), put_le(out, entries.size(), 2);
  put_le(out, entries.size(), 2), put_le(out, directory.size(), 4), put_le(out, at, 4), put_le(out, 0, 2);
  std::ofstream(path, std::ios::binary) << out;
}

void write_torch_checkpoint(const std::string& path, const std::map<std::string, HostTensor>& tensors) {
  auto text = [](std::string& p, const std::string& s) {
    p += 'X';
    put_le(p, s.size(), 4);
    p += s;
  };
  auto integer = [](std::string& p, int64_t v) {
    p += 'J';
    put_le(p, static_cast<uint64_t>(v), 4);
  };
  const std::string ordered_dict = "ccollections\nOrderedDict\n)R";
  std::string pkl = "\x80\x02" + ordered_dict + "(";
  std::vector<std::pair<std::string, std::string>> entries;
  int index = 0;
  for (const auto& [key, t] : tensors) {
    const std::string storage = std::to_string(index++);
    text(pkl, key);
    pkl += "ctorch._utils\n_rebuild_tensor_v2\n((";
    text(pkl, "storage");
    pkl += "ctorch\nFloatStorage\n";
    text(pkl, storage);
    text(pkl, "cpu");
    integer(pkl, t.numel());
    pkl += "tQ";
    integer(pkl, 0);
    pkl += '(';
    for (int64_t d : t.shape) integer(pkl, d);
    pkl += "t(";
    int64_t stride = 1;
    std::vector<int64_t> strides(t.shape.size());
    for (size_t i = t.shape.size(); i-- > 0;) strides[i] = stride, stride *= t.shape[i];
    for (int64_t s : strides) integer(pkl, s);
    pkl += "t\x89" + ordered_dict + "tR";
    entries.emplace_back("archive/data/" + storage,
                         std::string(reinterpret_cast<const char*>(t.data.data()), t.data.size() * sizeof(float)));
  }
  pkl += "u.";
  entries.insert(entries.begin(), {"archive/data.pkl", pkl});
  entries.emplace_back("archive/version", "3\n");
  write_zip(path, entries);
}

}  // namespace diffcalib::testing
