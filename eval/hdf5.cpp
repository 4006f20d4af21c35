#include "eval/hdf5.h"

#include <hdf5.h>
#include <signal.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstdio>
#include <cmath>
#include <fstream>
#include <mutex>
#include <set>
#include <vector>

#include "engine/error.h"
#include "engine/util/sha256.h"

namespace diffcalib::eval {
namespace {

constexpr hsize_t kMaxColorBytes = 512ull << 20;
constexpr hsize_t kMaxDepthPixels = 200'000'000;

// Owns one HDF5 identifier and closes it with the matching call.
class Handle {
 public:
  Handle(hid_t id, herr_t (*close)(hid_t)) : id_(id), close_(close) {}
  ~Handle() {
    if (id_ >= 0) close_(id_);
  }
  Handle(Handle&& other) noexcept : id_(other.id_), close_(other.close_) { other.id_ = -1; }
  Handle(const Handle&) = delete;
  Handle& operator=(const Handle&) = delete;
  Handle& operator=(Handle&&) = delete;
  void reset(hid_t id) {
    if (id_ >= 0) close_(id_);
    id_ = id;
  }
  hid_t get() const { return id_; }
  bool ok() const { return id_ >= 0; }

 private:
  hid_t id_;
  herr_t (*close_)(hid_t);
};

// libhdf5 prints an error stack on every failure by default; ours become messages.
void silence_hdf5() {
  static const bool done = [] {
    H5Eset_auto2(H5E_DEFAULT, nullptr, nullptr);
    return true;
  }();
  (void)done;
}

Handle open_file(const std::string& path) {
  silence_hdf5();
  check(H5Fis_hdf5(path.c_str()) > 0, path, ": not an HDF5 file");
  Handle file(H5Fopen(path.c_str(), H5F_ACC_RDONLY, H5P_DEFAULT), H5Fclose);
  check(file.ok(), path, ": cannot open the HDF5 file");
  return file;
}

bool link_exists(hid_t file, const std::string& name) {
  // H5Lexists needs every intermediate group to exist; the names here come from a visit.
  return H5Lexists(file, name.c_str(), H5P_DEFAULT) > 0;
}

std::string child(const std::string& group, const char* name) {
  return group == "/" ? std::string("/") + name : group + "/" + name;
}

herr_t collect_link(hid_t, const char* name, const H5L_info_t*, void* data) {
  auto* names = static_cast<std::vector<std::string>*>(data);
  names->push_back(name);
  return names->size() > 10'000'000 ? 1 : 0;
}

struct Dataset {
  Handle set, space, type;
  std::vector<hsize_t> dims;
};

Dataset open_dataset(hid_t file, const std::string& path, const std::string& name) {
  Dataset d{Handle(H5Dopen2(file, name.c_str(), H5P_DEFAULT), H5Dclose), Handle(-1, H5Sclose), Handle(-1, H5Tclose), {}};
  check(d.set.ok(), path, ": ", name, " is not a dataset");
  d.space.reset(H5Dget_space(d.set.get()));
  d.type.reset(H5Dget_type(d.set.get()));
  check(d.space.ok() && d.type.ok(), path, ": cannot read the shape of ", name);
  const int rank = H5Sget_simple_extent_ndims(d.space.get());
  check(rank >= 0 && rank <= 8, path, ": ", name, " has an unsupported rank");
  d.dims.resize(static_cast<size_t>(rank));
  if (rank > 0) H5Sget_simple_extent_dims(d.space.get(), d.dims.data(), nullptr);
  return d;
}

// A dataset stored whole (compact or contiguous) must hold the bytes its shape
// needs: libhdf5 1.10 copies from a null buffer when a malformed file's compact
// data is missing (found by fuzz_hdf5). Chunked data may be compressed and smaller.
void check_stored(const Dataset& d, const std::string& path, const std::string& name, hsize_t bytes) {
  Handle plist(H5Dget_create_plist(d.set.get()), H5Pclose);
  check(plist.ok(), path, ": cannot read how ", name, " is stored");
  const H5D_layout_t layout = H5Pget_layout(plist.get());
  check(layout >= 0, path, ": cannot read how ", name, " is stored");
  if (layout == H5D_COMPACT || layout == H5D_CONTIGUOUS)
    check(H5Dget_storage_size(d.set.get()) >= bytes, path, ": ", name, " holds fewer bytes than its shape needs");
}

hsize_t element_count(const std::vector<hsize_t>& dims, const std::string& what, hsize_t limit) {
  hsize_t n = 1;
  for (hsize_t d : dims) {
    check(d == 0 || n <= limit / d, what, " is too large");
    n *= d;
  }
  return n;
}

std::vector<uint8_t> read_color(hid_t file, const std::string& path, const std::string& name) {
  Dataset d = open_dataset(file, path, name);
  const H5T_class_t cls = H5Tget_class(d.type.get());
  std::vector<uint8_t> bytes;
  if (cls == H5T_INTEGER && H5Tget_size(d.type.get()) == 1) {
    const hsize_t n = element_count(d.dims, path + ": " + name, kMaxColorBytes);
    check(n > 0, path, ": ", name, " is empty");
    bytes.resize(n);
    check_stored(d, path, name, n);
    check(H5Dread(d.set.get(), H5T_NATIVE_UCHAR, H5S_ALL, H5S_ALL, H5P_DEFAULT, bytes.data()) >= 0, path,
          ": cannot read ", name);
  } else if (cls == H5T_OPAQUE || (cls == H5T_STRING && H5Tis_variable_str(d.type.get()) <= 0)) {
    // h5py stores np.void(bytes) as an opaque scalar; fixed-length strings work the same way
    check(d.dims.empty() || element_count(d.dims, path + ": " + name, 1) == 1, path, ": ", name,
          " must be one encoded image");
    const size_t size = H5Tget_size(d.type.get());
    check(size > 0 && size <= kMaxColorBytes, path, ": ", name, " has an unsupported size");
    bytes.resize(size);
    check_stored(d, path, name, size);
    check(H5Dread(d.set.get(), d.type.get(), H5S_ALL, H5S_ALL, H5P_DEFAULT, bytes.data()) >= 0, path, ": cannot read ",
          name);
  } else {
    fail(path, ": ", name, " must hold the encoded image as uint8 bytes");
  }
  return bytes;
}

std::array<double, 9> read_intrinsic(hid_t file, const std::string& path, const std::string& name) {
  Dataset d = open_dataset(file, path, name);
  const H5T_class_t cls = H5Tget_class(d.type.get());
  check(cls == H5T_FLOAT || cls == H5T_INTEGER, path, ": ", name, " must be numeric");
  check(element_count(d.dims, path + ": " + name, 1024) == 9, path, ": ", name, " must be a 3x3 matrix");
  std::array<double, 9> k{};
  check_stored(d, path, name, 9 * H5Tget_size(d.type.get()));
  check(H5Dread(d.set.get(), H5T_NATIVE_DOUBLE, H5S_ALL, H5S_ALL, H5P_DEFAULT, k.data()) >= 0, path, ": cannot read ",
        name);
  for (double v : k) check(std::isfinite(v), path, ": ", name, " holds a non-finite value");
  check(k[0] > 0 && k[4] > 0, path, ": ", name, " has a non-positive focal length");
  return k;
}

HostTensor read_depth(hid_t file, const std::string& path, const std::string& name) {
  Dataset d = open_dataset(file, path, name);
  check(H5Tget_class(d.type.get()) == H5T_FLOAT || H5Tget_class(d.type.get()) == H5T_INTEGER, path, ": ", name,
        " must be numeric");
  std::vector<hsize_t> dims = d.dims;
  if (dims.size() == 3 && dims[2] == 1) dims.pop_back();
  check(dims.size() == 2 && dims[0] > 0 && dims[1] > 0, path, ": ", name, " must be [H, W]");
  element_count(dims, path + ": " + name, kMaxDepthPixels);
  HostTensor depth({static_cast<int64_t>(dims[0]), static_cast<int64_t>(dims[1])});
  check_stored(d, path, name, dims[0] * dims[1] * H5Tget_size(d.type.get()));
  check(H5Dread(d.set.get(), H5T_NATIVE_FLOAT, H5S_ALL, H5S_ALL, H5P_DEFAULT, depth.data.data()) >= 0, path,
        ": cannot read ", name);
  return depth;
}

std::vector<std::string> list_samples(const std::string& path);
MonoCalibSample read_sample(const std::string& path, const std::string& group);

// libhdf5 1.10 can crash on a malformed file (it copies into the null buffer of a
// failed allocation whose size the file states; found by fuzz_hdf5), which no
// check of ours before the call can rule out. So each file is first listed and
// read whole in a child process: one that dies by a signal makes the file an
// Error here, and one that ends makes the reads in this process safe, since
// libhdf5 reads a file the same way every time. Once per file per process.
// What identifies a file's bytes for the probe's memory: its inode, size and
// modification time, and the SHA-256 of its first and last 64 KiB (a fuzzer
// rewrites one path faster than timestamps change).
std::string fingerprint(const std::string& path) {
  struct stat st {};
  check(::stat(path.c_str(), &st) == 0, path, ": cannot read");
  util::Sha256 h;
  std::ifstream f(path, std::ios::binary);
  std::vector<char> piece(64 << 10);
  f.read(piece.data(), static_cast<std::streamsize>(piece.size()));
  h.update(piece.data(), static_cast<size_t>(f.gcount()));
  if (st.st_size > static_cast<off_t>(2 * piece.size())) {
    f.clear();
    f.seekg(st.st_size - static_cast<off_t>(piece.size()));
    f.read(piece.data(), static_cast<std::streamsize>(piece.size()));
    h.update(piece.data(), static_cast<size_t>(f.gcount()));
  }
  return path + "|" + std::to_string(st.st_ino) + "|" + std::to_string(st.st_size) + "|" +
         std::to_string(st.st_mtim.tv_sec) + "." + std::to_string(st.st_mtim.tv_nsec) + "|" + h.hex();
}

void probe(const std::string& path) {
  static std::mutex mutex;
  static std::set<std::string> safe;
  std::lock_guard lock(mutex);
  const std::string key = fingerprint(path);
  if (safe.count(key)) return;
  std::fflush(nullptr);
  const pid_t child = ::fork();
  check(child >= 0, path, ": cannot start the process that checks the HDF5 file");
  constexpr int kRefused = 77;  // the child met an Error, which this process will meet and report
  if (child == 0) {
    // a crash ends the child by its signal, whatever handlers it inherited
    for (const int sig : {SIGSEGV, SIGBUS, SIGFPE, SIGILL, SIGABRT}) ::signal(sig, SIG_DFL);
    int status = 0;
    try {
      for (const std::string& group : list_samples(path)) (void)read_sample(path, group);
    } catch (...) {
      status = kRefused;
    }
    ::_exit(status);
  }
  int status = 0;
  while (::waitpid(child, &status, 0) < 0 && errno == EINTR) {
  }
  // anything else is a crash: a signal, or a sanitizer's exit code
  const bool ended = WIFEXITED(status) && (WEXITSTATUS(status) == 0 || WEXITSTATUS(status) == kRefused);
  check(ended, path, ": malformed HDF5 file (libhdf5 crashed reading it, ",
        WIFSIGNALED(status) ? "signal " + std::to_string(WTERMSIG(status)) : "exit status " + std::to_string(WEXITSTATUS(status)),
        ")");
  safe.insert(key);
}

}  // namespace

std::vector<std::string> list_monocalib_samples(const std::string& path) {
  probe(path);
  return list_samples(path);
}

MonoCalibSample read_monocalib_sample(const std::string& path, const std::string& group) {
  probe(path);
  return read_sample(path, group);
}

namespace {

std::vector<std::string> list_samples(const std::string& path) {
  Handle file = open_file(path);
  std::vector<std::string> links;
  check(H5Lvisit(file.get(), H5_INDEX_NAME, H5_ITER_INC, collect_link, &links) >= 0, path,
        ": cannot list the HDF5 file's contents");
  std::set<std::string> groups;
  if (link_exists(file.get(), "color") && link_exists(file.get(), "intrinsic")) groups.insert("/");
  for (const std::string& link : links) {
    const size_t slash = link.rfind('/');
    if (slash == std::string::npos || link.compare(slash + 1, std::string::npos, "color") != 0) continue;
    std::string group(1, '/');
    group.append(link, 0, slash);
    if (link_exists(file.get(), group + "/intrinsic")) groups.insert(group);
  }
  return {groups.begin(), groups.end()};
}

MonoCalibSample read_sample(const std::string& path, const std::string& group) {
  Handle file = open_file(path);
  MonoCalibSample s;
  s.name = group;
  s.color = read_color(file.get(), path, child(group, "color"));
  s.K = read_intrinsic(file.get(), path, child(group, "intrinsic"));
  if (link_exists(file.get(), child(group, "depth"))) s.depth = read_depth(file.get(), path, child(group, "depth"));
  return s;
}

}  // namespace

}  // namespace diffcalib::eval
