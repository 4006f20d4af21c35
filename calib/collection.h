// Calibrating photo collections (docs/collections.md): which images a run takes and
// where each one's folder goes, how a run is split into shards, what makes a result
// complete enough to skip on --resume, and the summary lines a run appends.
#pragma once
#include <nlohmann/json.hpp>

#include <cstdint>
#include <string>
#include <vector>

namespace diffcalib::calib {

// One image of a run: its path as given, and its folder under --out ('/'-separated,
// relative, without the file's extension; empty for a run of one plain file, which
// writes into --out itself).
struct CollectionImage {
  std::string path;
  std::string key;
  std::string folder(const std::string& out) const;  // where its files go
};

// The images of `inputs` (files, and folders searched recursively for image files)
// and of each list file (one path a line, "-" for stdin; relative paths are taken from
// the working directory), in a stable order: the plain files and lists as given, each
// folder's images sorted by key. Keys: a plain file's stem; a folder's image's path
// relative to that folder; a listed image's path relative to the deepest folder that
// holds every image of its list; a lone plain file's is empty. Anything under `out`
// is left out of folder searches.
// Throws, before any work, on a missing input, an empty collection, or two images
// that would share one folder.
std::vector<CollectionImage> gather_images(const std::vector<std::string>& inputs, const std::vector<std::string>& lists,
                                           const std::string& out);

// Whether a file name has an extension of the image formats `calibrate` reads.
bool is_image_name(const std::string& name);

// --shard K/N: shard K (0-based) of N takes the images whose key hashes to K, so N
// processes split a run with no coordinator, and a new image joins one shard only.
struct Shard {
  int64_t index = 0, count = 1;
  static Shard parse(const std::string& text);  // "K/N"; throws on anything else
  bool holds(const std::string& key) const;
  std::string text() const;
};

// What a result depends on besides the options: the model's files (sizes, and the
// bytes of config files and of each weight file's ends), as 64 hex digits.
std::string model_fingerprint(const std::string& folder);
// The fingerprint intrinsics.json records ("fingerprint"): SHA-256 over the model's
// fingerprint, the options that change a result (as canonical JSON) and the input's
// SHA-256.
std::string result_fingerprint(const std::string& model_fingerprint, const nlohmann::json& options,
                               const std::string& input_sha256);

// Whether `dir` holds a complete result with this fingerprint: intrinsics.json reads,
// records the fingerprint, and every file it lists ("files") has the recorded size.
// Where it does and `intrinsics` is given, that intrinsics.json goes there.
bool result_complete(const std::string& dir, const std::string& fingerprint, nlohmann::json* intrinsics = nullptr);

// --summary FILE.jsonl: one JSON object a line, appended with one write each and
// flushed to disk, so that a line is whole or absent whatever stops the process
// (a line torn by a power cut is ended before the next one starts).
class SummaryLog {
 public:
  explicit SummaryLog(const std::string& path);
  ~SummaryLog();
  SummaryLog(const SummaryLog&) = delete;
  SummaryLog& operator=(const SummaryLog&) = delete;
  void append(const nlohmann::json& line);

 private:
  std::string path_;
  int fd_ = -1;
};

// The lines of summary files (or of every *.jsonl in a folder), one row an image
// (keyed by its output folder): its latest result, where a "skipped" line (a
// complete earlier result) counts as that result. Lines that do not parse are
// counted, not fatal.
struct SummaryRow {
  std::string image, output, status;  // status: ok | failed
  double fx = 0, fy = 0, cx = 0, cy = 0;
  int64_t width = 0, height = 0;
  double seconds = 0;                 // of the run that made the result (0: unknown)
  std::string error;
};
struct SummaryTable {
  std::vector<SummaryRow> rows;       // sorted by output folder
  int64_t lines = 0, unreadable = 0;
};
SummaryTable read_summaries(const std::vector<std::string>& paths);
std::string summary_csv(const SummaryTable& t);

}  // namespace diffcalib::calib
