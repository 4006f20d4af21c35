// `diffcalib eval DATASET...`: calibration accuracy (e_f, e_b; 4-DoF and 1-DoF
// solvers) and, where the dataset has ground-truth depth, reconstruction accuracy
// (Chamfer L1, F-score) over the datasets of eval/datasets.h. Writes OUT/eval.json
// and OUT/report.html and prints a table (eval/report.h).
#include <algorithm>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <optional>
#include <tuple>

#include "apps/commands.h"
#include "apps/options.h"
#include "calib/calibrator.h"
#include "calib/solver.h"
#include "engine/error.h"
#include "eval/datasets.h"
#include "eval/report.h"
#include "eval/scoring.h"

namespace diffcalib::app {

namespace fs = std::filesystem;
using nlohmann::json;

using namespace eval;

namespace {

struct EvalOptions {
  std::vector<std::string> datasets;
  std::string model, out = "diffcalib-eval", predictions, baseline_from, processing_res, precision = "fp32", device;
  int steps = 10, ensemble = 10, limit = 0, cloud_points = 20000;
  uint64_t seed = 42;
  double max_pixels = 100e6, f_threshold = 0.05, max_depth = 0;
  bool quiet = false;
};

void write_file_atomic(const fs::path& path, const std::string& text) {
  const fs::path tmp = path.string() + ".tmp";
  {
    std::ofstream f(tmp, std::ios::binary);
    f << text;
    check(static_cast<bool>(f), "cannot write ", tmp.string());
  }
  fs::rename(tmp, path);
}

// ------------------------------------------------------------------ the command

void run_eval(const EvalOptions& o) {
  check(o.precision == "fp16" || o.precision == "fp32", "--precision must be fp16 or fp32");
  std::vector<std::unique_ptr<DatasetReader>> datasets;
  for (const auto& path : o.datasets) datasets.push_back(open_dataset(path));
  std::optional<Baseline> baseline;
  if (!o.baseline_from.empty()) baseline = baseline_from(o.baseline_from);
  if (!o.predictions.empty()) check(fs::is_directory(o.predictions), o.predictions, ": no such folder");

  std::unique_ptr<calib::Calibrator> cal;
  calib::CalibrateOptions co;
  std::string model;
  if (o.predictions.empty()) {
    calib::CalibratorOptions opts;
    opts.model = o.model;
    opts.precision = o.precision == "fp16" ? DType::f16 : DType::f32;
    opts.device = o.device;
    cal = std::make_unique<calib::Calibrator>(opts);
    model = cal->model();
    co.steps = o.steps;
    co.ensemble = o.ensemble;
    co.seed = o.seed;
    std::tie(co.processing_width, co.processing_height) =
        parse_size(o.processing_res, cal->pipeline().manifest().processing_res, "--processing-res");
    cal->check_options(co);  // before anything runs
  }

  std::vector<DatasetResult> results;
  for (size_t di = 0; di < datasets.size(); ++di) {
    const DatasetReader& data = *datasets[di];
    DatasetResult dr;
    dr.name = data.name();
    dr.path = o.datasets[di];
    const size_t count = o.limit > 0 ? std::min(data.size(), static_cast<size_t>(o.limit)) : data.size();
    for (size_t i = 0; i < count; ++i) {
      const EvalSample s = data.load(i, static_cast<uint64_t>(o.max_pixels));
      HostTensor incident, depth;
      if (cal) {
        calib::Inference inf = cal->infer(s.image, co);
        incident = std::move(inf.run.incident);
        depth = std::move(inf.run.depth);
      } else {
        Prediction p = read_prediction(o.predictions, s.name);
        incident = std::move(p.incident);
        depth = std::move(p.depth);
      }
      const int64_t h = incident.shape[0], w = incident.shape[1];
      calib::SolverOptions so;
      so.aspect = (static_cast<double>(h) / s.image.height) / (static_cast<double>(w) / s.image.width);
      SampleResult r;
      r.name = s.name;
      r.truth = s.truth;
      r.solvers["4dof"] = score(calib::solve_4dof(incident, so).k.rescaled(s.image.width, s.image.height), s.truth);
      r.solvers["1dof"] = score(calib::solve_1dof(incident, so).k.rescaled(s.image.width, s.image.height), s.truth);
      if (baseline) r.solvers["baseline"] = score(baseline->camera(s.image.width, s.image.height), s.truth);
      r.cloud = score_reconstruction({o.max_depth, o.cloud_points, o.f_threshold}, s, depth, r.solvers["4dof"].k);
      if (!o.quiet) {
        std::fprintf(stderr, "[%s %zu/%zu] %s: e_f %.4f e_b %.4f (4-DoF), e_f %.4f (1-DoF)", dr.name.c_str(), i + 1, count,
                     s.name.c_str(), r.solvers["4dof"].e_f, r.solvers["4dof"].e_b, r.solvers["1dof"].e_f);
        if (r.cloud) std::fprintf(stderr, ", chamfer %.4f F %.3f", r.cloud->chamfer_l1, r.cloud->f_score);
        std::fprintf(stderr, "\n");
      }
      dr.samples.push_back(std::move(r));
    }
    results.push_back(std::move(dr));
  }

  json settings = {{"model", model.empty() ? json(nullptr) : json(model)},
                   {"predictions", o.predictions.empty() ? json(nullptr) : json(o.predictions)},
                   {"ensemble", o.ensemble}, {"steps", o.steps}, {"seed", o.seed}, {"precision", o.precision},
                   {"f_threshold", o.f_threshold}, {"max_depth", o.max_depth}};
  if (baseline)
    settings["baseline"] = {{"from", o.baseline_from}, {"cameras", baseline->cameras},
                            {"fx_over_long_side", baseline->fx_over_long_side}, {"fy_over_long_side", baseline->fy_over_long_side}};
  json report = {{"settings", settings}, {"datasets", json::array()}};
  for (const auto& d : results) report["datasets"].push_back(d.to_json());
  fs::create_directories(o.out);
  write_file_atomic(fs::path(o.out) / "report.html", html_report(settings, results));
  write_file_atomic(fs::path(o.out) / "eval.json", report.dump(2) + "\n");
  print_table(results);
  if (!o.quiet) std::fprintf(stderr, "eval: wrote %s/eval.json and %s/report.html\n", o.out.c_str(), o.out.c_str());
}

}  // namespace

void add_eval_command(CLI::App& app) {
  auto o = std::make_shared<EvalOptions>();
  CLI::App* c = app.add_subcommand("eval", "accuracy over datasets (folders with cameras.json, MonoCalib HDF5 files)");
  c->add_option("DATASET", o->datasets, "dataset folders or .h5/.hdf5 files")->required();
  c->add_option("--model", o->model, "DiffCalib model folder (default: the shipped model)");
  c->add_option("--predictions", o->predictions,
                "score earlier `calibrate --out DIR` results (DIR/<image stem>/incident.npy, depth.npy) instead of running a model");
  c->add_option("--out", o->out, "folder for eval.json and report.html (diffcalib-eval)");
  c->add_option("--baseline-from", o->baseline_from,
                "cameras.json whose mean focal (at the image centre) is scored as a trivial baseline");
  c->add_option("--steps", o->steps, "DDIM steps (10)")->check(integer_in(1, 1000));
  c->add_option("--ensemble", o->ensemble, "ensemble members (10)")->check(integer_in(1, 1000));
  c->add_option("--seed", o->seed, "seed of the initial noise (42)")->check(whole_number(UINT64_MAX));
  c->add_option("--limit", o->limit, "at most this many images per dataset")->check(integer_in(0, INT32_MAX));
  c->add_option("--processing-res", o->processing_res, "N or WxH (default: the model's diffcalib.json)");
  c->add_option("--precision", o->precision, "fp16 | fp32 (fp32)");
  c->add_option("--device", o->device, "Vulkan device index or name substring");
  c->add_option("--f-threshold", o->f_threshold, "F-score distance threshold, depth units (0.05)")
      ->check(finite_in(1e-12, 1e12));
  c->add_option("--max-depth", o->max_depth, "ignore ground-truth depth beyond this (0: no limit)")
      ->check(finite_in(0, 1e12));
  c->add_option("--cloud-points", o->cloud_points, "points per cloud for Chamfer and F-score (20000)")
      ->check(integer_in(16, 100000000));
  c->add_option("--max-pixels", o->max_pixels, "refuse larger images before decoding (100e6)")->check(finite_in(1, 1e12));
  c->add_flag("--quiet", o->quiet, "no progress on stderr");
  c->callback([o] { run_eval(*o); });
}

}  // namespace diffcalib::app
