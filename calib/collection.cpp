#include "calib/collection.h"

#include <fcntl.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <map>
#include <sstream>

#include "engine/error.h"
#include "engine/util/sha256.h"

namespace diffcalib::calib {

namespace fs = std::filesystem;

namespace {

std::string lower(std::string s) {
  for (char& c : s) c = static_cast<char>(std::tolower(static_cast<unsigned char>(c)));
  return s;
}

// The folder key of a path relative to its root: '/'-separated, extension dropped.
std::string key_of(const fs::path& relative) {
  fs::path p = relative;
  p.replace_extension();
  return p.generic_string();
}

fs::path absolute_normal(const std::string& path) { return fs::absolute(fs::path(path)).lexically_normal(); }

bool is_hidden(const fs::path& p) {
  const std::string name = p.filename().string();
  return !name.empty() && name[0] == '.';
}

// A folder's image files, recursively, skipping hidden entries and the output folder.
std::vector<CollectionImage> images_in(const std::string& folder, const fs::path& out) {
  std::vector<CollectionImage> found;
  std::error_code ec;
  const fs::path root = fs::path(folder);
  const fs::path out_canon = fs::weakly_canonical(out, ec);
  fs::recursive_directory_iterator it(root, fs::directory_options::follow_directory_symlink, ec), end;
  check(!ec, folder, ": cannot read the folder (", ec.message(), ")");
  for (; it != end; it.increment(ec)) {
    check(!ec, folder, ": cannot read the folder (", ec.message(), ")");
    const fs::directory_entry& e = *it;
    if (is_hidden(e.path())) {
      if (e.is_directory(ec)) it.disable_recursion_pending();
      continue;
    }
    if (e.is_directory(ec)) {
      std::error_code ec2;
      if (!out_canon.empty() && fs::weakly_canonical(e.path(), ec2) == out_canon) it.disable_recursion_pending();
      continue;
    }
    if (!e.is_regular_file(ec) || !is_image_name(e.path().filename().string())) continue;
    found.push_back({e.path().string(), key_of(e.path().lexically_relative(root))});
  }
  std::sort(found.begin(), found.end(), [](const CollectionImage& a, const CollectionImage& b) { return a.key < b.key; });
  return found;
}

std::vector<std::string> read_list(const std::string& list) {
  std::vector<std::string> paths;
  std::ifstream file;
  std::istream* in = &std::cin;
  if (list != "-") {
    file.open(list);
    check(file.good(), list, ": cannot read the list (", std::strerror(errno), ")");
    in = &file;
  }
  const std::string name = list == "-" ? "the list on stdin" : list;
  std::string line;
  int64_t number = 0;
  while (std::getline(*in, line)) {
    ++number;
    if (!line.empty() && line.back() == '\r') line.pop_back();
    if (line.empty() || line[0] == '#') continue;
    check(line.find('\0') == std::string::npos, name, " line ", number, ": not a path");
    paths.push_back(line);
  }
  check(!in->bad(), name, ": cannot read the list");
  return paths;
}

// The deepest folder that holds every path.
fs::path common_folder(const std::vector<fs::path>& paths) {
  fs::path common = paths[0].parent_path();
  for (const fs::path& p : paths) {
    while (!common.empty()) {
      const fs::path rel = p.parent_path().lexically_relative(common);
      if (!rel.empty() && *rel.begin() != "..") break;
      if (common == common.root_path()) break;
      common = common.parent_path();
    }
  }
  return common;
}

uint64_t mix64(uint64_t x) {  // splitmix64's finaliser
  x ^= x >> 30, x *= 0xbf58476d1ce4e5b9ull;
  x ^= x >> 27, x *= 0x94d049bb133111ebull;
  return x ^ (x >> 31);
}

}  // namespace

std::string CollectionImage::folder(const std::string& out) const {
  return key.empty() ? out : (fs::path(out) / key).string();
}

bool is_image_name(const std::string& name) {
  static const char* const kExtensions[] = {".png", ".jpg", ".jpeg", ".jpe", ".exr", ".tif", ".tiff", ".bmp",
                                            ".webp", ".ppm", ".pgm", ".pnm", ".hdr", ".tga", ".jp2"};
  const std::string ext = lower(fs::path(name).extension().string());
  return std::find(std::begin(kExtensions), std::end(kExtensions), ext) != std::end(kExtensions);
}

std::vector<CollectionImage> gather_images(const std::vector<std::string>& inputs, const std::vector<std::string>& lists,
                                           const std::string& out) {
  std::vector<CollectionImage> images;
  for (const std::string& in : inputs) {
    std::error_code ec;
    const fs::file_status st = fs::status(in, ec);
    check(fs::exists(st), in, ": no such file");
    if (fs::is_directory(st)) {
      std::vector<CollectionImage> found = images_in(in, out);
      check(!found.empty(), in, ": the folder holds no image files");
      images.insert(images.end(), found.begin(), found.end());
    } else {
      images.push_back({in, key_of(fs::path(in).filename())});
    }
  }
  for (const std::string& list : lists) {
    const std::vector<std::string> paths = read_list(list);
    check(!paths.empty(), list == "-" ? std::string("the list on stdin") : list, ": the list names no images");
    std::vector<fs::path> abs;
    for (const std::string& p : paths) {
      std::error_code ec;
      check(fs::exists(p, ec), p, ": no such file (listed in ", list == "-" ? std::string("stdin") : list, ")");
      check(!fs::is_directory(p, ec), p, ": a folder, not an image (listed in ", list == "-" ? std::string("stdin") : list,
            "; give folders as arguments)");
      abs.push_back(absolute_normal(p));
    }
    const fs::path root = common_folder(abs);
    for (size_t i = 0; i < paths.size(); ++i) images.push_back({paths[i], key_of(abs[i].lexically_relative(root))});
  }
  check(!images.empty(), "no images to calibrate");
  std::error_code ec;
  if (inputs.size() == 1 && lists.empty() && !fs::is_directory(inputs[0], ec)) images[0].key.clear();
  std::map<std::string, std::string> path_of;
  for (const CollectionImage& img : images) {
    auto [it, fresh] = path_of.emplace(img.key, img.path);
    if (fresh) continue;
    check(absolute_normal(it->second) != absolute_normal(img.path), img.path, " is given twice");
    fail(it->second, " and ", img.path, " would both write ", (fs::path(out) / img.key).string(),
         ": give them different names or separate runs");
  }
  return images;
}

Shard Shard::parse(const std::string& text) {
  Shard s;
  const size_t slash = text.find('/');
  auto number = [&](const std::string& part, int64_t& v) {
    check(!part.empty() && part.size() <= 9 && part.find_first_not_of("0123456789") == std::string::npos,
          "--shard must be K/N with whole numbers, 0 <= K < N (K counts from 0), not '", text, "'");
    v = std::stoll(part);
  };
  check(slash != std::string::npos, "--shard must be K/N with whole numbers, 0 <= K < N (K counts from 0), not '", text, "'");
  number(text.substr(0, slash), s.index);
  number(text.substr(slash + 1), s.count);
  check(s.count >= 1 && s.index < s.count, "--shard ", text, ": K must be in 0..", s.count - 1,
        " (shards count from 0), and N at least 1");
  return s;
}

bool Shard::holds(const std::string& key) const {
  uint64_t h = 0xcbf29ce484222325ull;  // FNV-1a
  for (unsigned char c : key) h = (h ^ c) * 0x100000001b3ull;
  return static_cast<int64_t>(mix64(h) % static_cast<uint64_t>(count)) == index;
}

std::string Shard::text() const { return std::to_string(index) + "/" + std::to_string(count); }

std::string model_fingerprint(const std::string& folder) {
  std::vector<fs::path> files;
  std::error_code ec;
  for (fs::recursive_directory_iterator it(folder, ec), end; !ec && it != end; it.increment(ec)) {
    if (is_hidden(it->path())) {
      if (it->is_directory(ec)) it.disable_recursion_pending();
      continue;
    }
    if (it->is_regular_file(ec) && lower(it->path().extension().string()) != ".md") files.push_back(it->path());
  }
  check(!ec, folder, ": cannot read the model folder (", ec.message(), ")");
  std::sort(files.begin(), files.end());
  util::Sha256 all;
  constexpr uint64_t kWhole = 4 << 20, kEnd = 1 << 20;
  std::vector<char> buf(kWhole);
  for (const fs::path& f : files) {
    const uint64_t size = fs::file_size(f);
    const std::string head = fs::path(f).lexically_relative(folder).generic_string() + "\n" + std::to_string(size) + "\n";
    all.update(head.data(), head.size());
    std::ifstream in(f, std::ios::binary);
    check(in.good(), f.string(), ": cannot read the model file");
    auto take = [&](uint64_t at, uint64_t n) {
      in.seekg(static_cast<std::streamoff>(at));
      in.read(buf.data(), static_cast<std::streamsize>(n));
      check(static_cast<uint64_t>(in.gcount()) == n, f.string(), ": cannot read the model file");
      all.update(buf.data(), n);
    };
    if (size <= kWhole) {
      take(0, size);
    } else {  // a weight file: its header and its last bytes
      take(0, kEnd);
      take(size - kEnd, kEnd);
    }
  }
  return all.hex();
}

std::string result_fingerprint(const std::string& model_fp, const nlohmann::json& options, const std::string& input_sha256) {
  const std::string text = "diffcalib result 1\n" + model_fp + "\n" + options.dump() + "\n" + input_sha256 + "\n";
  util::Sha256 h;
  h.update(text.data(), text.size());
  return h.hex();
}

bool result_complete(const std::string& dir, const std::string& fingerprint, nlohmann::json* intrinsics) {
  try {
    const fs::path file = fs::path(dir) / "intrinsics.json";
    std::error_code ec;
    if (!fs::is_regular_file(file, ec) || fs::file_size(file, ec) > (16u << 20)) return false;
    std::ifstream in(file);
    nlohmann::json j = nlohmann::json::parse(in, nullptr, false);
    if (!j.is_object() || j.value("fingerprint", std::string()) != fingerprint) return false;
    const auto files = j.find("files");
    if (files == j.end() || !files->is_object() || files->empty()) return false;
    for (const auto& [name, bytes] : files->items()) {
      if (!bytes.is_number_unsigned() || name.find('/') != std::string::npos) return false;
      const fs::path p = fs::path(dir) / name;
      if (!fs::is_regular_file(p, ec) || fs::file_size(p, ec) != bytes.get<uint64_t>()) return false;
    }
    if (intrinsics) *intrinsics = std::move(j);
    return true;
  } catch (const std::exception&) {
    return false;
  }
}

SummaryLog::SummaryLog(const std::string& path) : path_(path) {
  std::error_code ec;
  if (fs::path(path).has_parent_path()) fs::create_directories(fs::path(path).parent_path(), ec);
  fd_ = ::open(path.c_str(), O_RDWR | O_CREAT | O_APPEND | O_CLOEXEC, 0644);
  check(fd_ >= 0, path, ": cannot open the summary (", std::strerror(errno), ")");
  // a line torn by a crash of the machine is ended, so that the next one reads
  const off_t end = ::lseek(fd_, 0, SEEK_END);
  char last = '\n';
  if (end > 0 && ::pread(fd_, &last, 1, end - 1) == 1 && last != '\n')
    check(::write(fd_, "\n", 1) == 1, path, ": cannot write the summary (", std::strerror(errno), ")");
}

SummaryLog::~SummaryLog() {
  if (fd_ >= 0) ::close(fd_);
}

void SummaryLog::append(const nlohmann::json& line) {
  check(fd_ >= 0, "summary: not open");
  const std::string text = line.dump(-1, ' ', false, nlohmann::json::error_handler_t::replace) + "\n";
  // one write: with O_APPEND the line lands whole, after every earlier one
  const ssize_t n = ::write(fd_, text.data(), text.size());
  check(n == static_cast<ssize_t>(text.size()), path_, ": cannot write the summary (",
        n < 0 ? std::strerror(errno) : "short write", ")");
  ::fdatasync(fd_);
}

SummaryTable read_summaries(const std::vector<std::string>& paths) {
  std::vector<std::string> files;
  for (const std::string& p : paths) {
    std::error_code ec;
    if (fs::is_directory(p, ec)) {
      std::vector<std::string> found;
      for (const fs::directory_entry& e : fs::directory_iterator(p, ec))
        if (e.path().extension() == ".jsonl" && e.is_regular_file(ec)) found.push_back(e.path().string());
      check(!ec, p, ": cannot read the folder (", ec.message(), ")");
      check(!found.empty(), p, ": holds no .jsonl summaries");
      std::sort(found.begin(), found.end());
      files.insert(files.end(), found.begin(), found.end());
    } else {
      check(fs::exists(p, ec), p, ": no such file");
      files.push_back(p);
    }
  }
  struct Seen {
    nlohmann::json latest;
    double latest_time = -1;
    double ok_seconds = 0, ok_time = -1;
  };
  std::map<std::string, Seen> by_output;
  SummaryTable t;
  for (const std::string& f : files) {
    std::ifstream in(f);
    check(in.good(), f, ": cannot read the summary (", std::strerror(errno), ")");
    std::string line;
    while (std::getline(in, line)) {
      if (line.empty()) continue;
      ++t.lines;
      const nlohmann::json j = nlohmann::json::parse(line, nullptr, false);
      if (!j.is_object() || !j.contains("output") || !j["output"].is_string() || !j.contains("status") ||
          !j["status"].is_string()) {
        ++t.unreadable;
        continue;
      }
      Seen& s = by_output[j["output"].get<std::string>()];
      const double time = j.value("time", 0.0);
      const std::string status = j["status"];
      if (status == "ok" && time >= s.ok_time) s.ok_time = time, s.ok_seconds = j.value("seconds", nlohmann::json::object()).value("total", 0.0);
      if (time >= s.latest_time) s.latest_time = time, s.latest = j;
    }
  }
  for (const auto& [output, s] : by_output) {
    const nlohmann::json& j = s.latest;
    SummaryRow r;
    r.output = output;
    r.image = j.value("image", std::string());
    const std::string status = j.value("status", std::string());
    r.status = status == "ok" || status == "skipped" ? "ok" : "failed";
    if (r.status == "ok") {
      r.fx = j.value("fx", 0.0), r.fy = j.value("fy", 0.0), r.cx = j.value("cx", 0.0), r.cy = j.value("cy", 0.0);
      r.width = j.value("width", int64_t{0}), r.height = j.value("height", int64_t{0});
      r.seconds = s.ok_seconds;
    } else {
      r.error = j.value("error", std::string());
    }
    t.rows.push_back(r);
  }
  return t;
}

std::string summary_csv(const SummaryTable& t) {
  auto field = [](const std::string& s) {
    if (s.find_first_of(",\"\n\r") == std::string::npos) return s;
    std::string q = "\"";
    for (char c : s) q += c == '"' ? std::string("\"\"") : std::string(1, c);
    return q + "\"";
  };
  auto number = [](double v) {
    char buf[32];
    std::snprintf(buf, sizeof buf, "%.10g", v);
    return std::string(buf);
  };
  std::ostringstream csv;
  csv << "image,output,status,fx,fy,cx,cy,width,height,seconds,error\n";
  for (const SummaryRow& r : t.rows) {
    csv << field(r.image) << ',' << field(r.output) << ',' << r.status << ',';
    if (r.status == "ok")
      csv << number(r.fx) << ',' << number(r.fy) << ',' << number(r.cx) << ',' << number(r.cy) << ',' << r.width << ','
          << r.height << ',' << number(r.seconds);
    else
      csv << ",,,,,,";
    csv << ',' << field(r.error) << '\n';
  }
  return csv.str();
}

}  // namespace diffcalib::calib
