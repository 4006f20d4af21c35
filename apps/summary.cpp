// `diffcalib summary PATH...`: the summary lines of a run's shards (--summary), one
// row an image, as a table and a CSV.
#include <cstdio>
#include <fstream>
#include <memory>
#include <string>
#include <vector>

#include "apps/commands.h"
#include "calib/collection.h"
#include "engine/error.h"

namespace diffcalib::app {

namespace {

struct SummaryArgs {
  std::vector<std::string> paths;
  std::string csv;
  bool quiet = false;
};

void run_summary(const SummaryArgs& a) {
  const calib::SummaryTable t = calib::read_summaries(a.paths);
  check(!t.rows.empty(), "no summary lines in ", a.paths[0], a.paths.size() > 1 ? " and the rest" : "");
  const std::string csv = calib::summary_csv(t);
  if (a.csv == "-") {
    std::fwrite(csv.data(), 1, csv.size(), stdout);
  } else if (!a.csv.empty()) {
    const std::string staged = a.csv + ".partial";
    {
      std::ofstream f(staged, std::ios::binary);
      check(f.good(), a.csv, ": cannot write the CSV");
      f << csv;
      check(f.good(), a.csv, ": cannot write the CSV");
    }
    check(std::rename(staged.c_str(), a.csv.c_str()) == 0, a.csv, ": cannot write the CSV");
  }
  int64_t ok = 0, failed = 0;
  double seconds = 0;
  for (const calib::SummaryRow& r : t.rows) {
    if (r.status == "ok") ++ok, seconds += r.seconds;
    else ++failed;
    if (a.quiet || a.csv == "-") continue;
    if (r.status == "ok")
      std::printf("%-8s %10.3f %10.3f %10.3f %10.3f %6lldx%-6lld %s\n", r.status.c_str(), r.fx, r.fy, r.cx, r.cy,
                  static_cast<long long>(r.width), static_cast<long long>(r.height), r.image.c_str());
    else
      std::printf("%-8s %s: %s\n", r.status.c_str(), r.image.c_str(), r.error.c_str());
  }
  std::fprintf(a.csv == "-" ? stderr : stdout, "%zu images: %lld ok, %lld failed (%lld lines%s)", t.rows.size(),
               static_cast<long long>(ok), static_cast<long long>(failed), static_cast<long long>(t.lines),
               t.unreadable ? (", " + std::to_string(t.unreadable) + " unreadable").c_str() : "");
  if (seconds > 0) std::fprintf(a.csv == "-" ? stderr : stdout, "; %.0f images an hour of one process's time", ok * 3600.0 / seconds);
  std::fprintf(a.csv == "-" ? stderr : stdout, "\n");
}

}  // namespace

void add_summary_command(CLI::App& app) {
  auto a = std::make_shared<SummaryArgs>();
  CLI::App* s = app.add_subcommand("summary", "gather the --summary lines of a run and its shards into one table");
  s->add_option("PATH", a->paths, "summary files (.jsonl), or folders of them")->required();
  s->add_option("--csv", a->csv, "write the table as CSV to this file ('-': stdout)");
  s->add_flag("--quiet", a->quiet, "print the totals only");
  s->callback([a] { run_summary(*a); });
}

}  // namespace diffcalib::app
