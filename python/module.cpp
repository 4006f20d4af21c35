// diffcalib._diffcalib: the engine's Calibrator for Python (python/diffcalib/__init__.py
// wraps it). The GIL is released while the engine works; maps come back as NumPy
// views of the result's own memory.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/optional.h>
#include <nanobind/stl/string.h>
#include <nanobind/stl/vector.h>

#include <cmath>
#include <filesystem>
#include <memory>
#include <mutex>
#include <new>
#include <optional>

#include "calib/calibrator.h"
#include "calib/collection.h"
#include "calib/solver.h"
#include "engine/error.h"
#include "engine/runtime.h"
#include "engine/util/sha256.h"

namespace nb = nanobind;
using namespace nb::literals;
using namespace diffcalib;

namespace {

// A finished calibration, shared by the Result object and the arrays that view it.
struct Result {
  std::shared_ptr<const calib::Calibration> c;
};

using MapArray = nb::ndarray<nb::numpy, const float>;

// An array that owns a vector of its own (moved to the heap, freed with the array).
template <typename T>
nb::ndarray<nb::numpy, T> owned(std::vector<T>&& v, std::vector<size_t> shape) {
  auto* heap = new std::vector<T>(std::move(v));
  nb::capsule owner(heap, [](void* p) noexcept { delete static_cast<std::vector<T>*>(p); });
  return nb::ndarray<nb::numpy, T>(heap->data(), shape.size(), shape.data(), owner);
}

MapArray view(const HostTensor& t, std::vector<size_t> shape) { return MapArray(t.data.data(), shape.size(), shape.data()); }

struct RunArgs {
  int steps = 10, ensemble = 10;
  uint64_t seed = 42;
  bool one_dof = false, reference_quirks = false;
  int64_t width = 0, height = 0;  // processing size; 0: the model's
  int batch = 0;
};

calib::CalibrateOptions options_of(const RunArgs& a) {
  calib::CalibrateOptions o;
  o.steps = a.steps, o.ensemble = a.ensemble, o.seed = a.seed;
  o.solver = a.one_dof ? calib::SolverKind::one_dof : calib::SolverKind::four_dof;
  o.reference_quirks = a.reference_quirks;
  o.processing_width = a.width, o.processing_height = a.height;
  o.max_batch = a.batch;
  return o;
}

class Calibrator {
 public:
  Calibrator(const std::string& model, const std::string& device, bool fp16, uint64_t max_device_memory) {
    nb::gil_scoped_release release;
    calib::CalibratorOptions o;
    o.model = model, o.device = device, o.precision = fp16 ? DType::f16 : DType::f32;
    o.max_device_memory = max_device_memory;
    cal_ = std::make_unique<calib::Calibrator>(o);
  }

  Result calibrate_file(const std::string& path, const RunArgs& a, nb::object progress) {
    return run(a, progress, [&](const calib::CalibrateOptions& o, const diffusion::ProgressFn& p) {
      calib::Calibration c = cal_->calibrate_file(path, o, p);
      c.fingerprint = cal_->fingerprint(o, util::sha256_of_file(path));  // as the command line records it
      return c;
    });
  }

  // rgb: [H, W, 3] float32 in [0, 1], C order (the wrapper converts uint8 and checks).
  Result calibrate_rgb(nb::ndarray<const float, nb::shape<-1, -1, 3>, nb::c_contig, nb::device::cpu> rgb,
                       const RunArgs& a, nb::object progress) {
    const int64_t H = static_cast<int64_t>(rgb.shape(0)), W = static_cast<int64_t>(rgb.shape(1));
    check_parameter(H > 0 && W > 0, "image", "is empty (", W, "x", H, ")");
    io::LoadedImage img;
    img.width = W, img.height = H;
    img.rgb = HostTensor({3, H, W});
    const float* src = rgb.data();
    const int64_t plane = W * H;
    for (int64_t p = 0; p < plane; ++p)
      for (int64_t c = 0; c < 3; ++c) {
        const float v = src[p * 3 + c];
        check_parameter(std::isfinite(v) && v >= 0.0f && v <= 1.0f, "image",
                        "values must be finite and in [0, 1] (float) or uint8; pixel ", p % W, ",", p / W, " holds ", v);
        img.rgb.data[static_cast<size_t>(c * plane + p)] = v;
      }
    return run(a, progress, [&](const calib::CalibrateOptions& o, const diffusion::ProgressFn& p) {
      return cal_->calibrate(img, o, p);
    });
  }

  // What --resume compares: the fingerprint of this model, precision and options
  // on the file's bytes.
  std::string fingerprint(const std::string& path, const RunArgs& a) {
    nb::gil_scoped_release release;
    std::lock_guard<std::mutex> lock(busy_);
    return cal_->fingerprint(options_of(a), util::sha256_of_file(path));
  }

  std::string model() const { return cal_->model(); }
  std::string device() const { return cal_->pipeline().runtime().context().info().name; }

 private:
  template <typename Fn>
  Result run(const RunArgs& a, nb::object progress, Fn&& fn) {
    std::optional<nb::python_error> raised;  // by the callback: re-raised as it was
    diffusion::ProgressFn p;
    if (!progress.is_none()) {
      p = [&](const diffusion::Progress& pr) {
        nb::gil_scoped_acquire acquire;
        try {
          nb::object r = progress(diffusion::stage_name(pr.stage), pr.done, pr.total);
          return !(r.is(nb::bool_(false)));
        } catch (nb::python_error& e) {
          raised.emplace(std::move(e));
          return false;
        }
      };
    }
    std::shared_ptr<calib::Calibration> c;
    try {
      nb::gil_scoped_release release;
      std::lock_guard<std::mutex> lock(busy_);  // one run at a time on one Calibrator
      c = std::make_shared<calib::Calibration>(fn(options_of(a), p));
    } catch (const Cancelled&) {
      if (raised) throw *raised;
      throw;
    }
    return Result{std::move(c)};
  }

  std::unique_ptr<calib::Calibrator> cal_;
  std::mutex busy_;
};

nb::dict solve(nb::ndarray<const float, nb::shape<-1, -1, 3>, nb::c_contig, nb::device::cpu> map, int64_t image_width,
               int64_t image_height, bool one_dof, bool reference_quirks) {
  const int64_t H = static_cast<int64_t>(map.shape(0)), W = static_cast<int64_t>(map.shape(1));
  check_parameter(H >= 2 && W >= 2, "incident", "must be at least 2x2, not ", W, "x", H);
  HostTensor t({H, W, 3});
  std::copy(map.data(), map.data() + H * W * 3, t.data.begin());
  for (float v : t.data) check_parameter(std::isfinite(v), "incident", "holds a value that is not finite");
  const int64_t iw = image_width > 0 ? image_width : W, ih = image_height > 0 ? image_height : H;
  calib::Solution s;
  {
    nb::gil_scoped_release release;
    const double aspect = (static_cast<double>(H) / ih) / (static_cast<double>(W) / iw);
    const calib::SolverOptions so = calib::solver_options(reference_quirks, aspect);
    s = one_dof ? calib::solve_1dof(t, so) : calib::solve_4dof(t, so);
  }
  const calib::Intrinsics k = s.k.rescaled(iw, ih);
  const std::string impossible = calib::impossible_camera(k);
  check_parameter(impossible.empty(), "incident", "describes no pinhole camera: ", impossible);
  nb::dict d;
  d["fx"] = k.fx, d["fy"] = k.fy, d["cx"] = k.cx, d["cy"] = k.cy, d["width"] = k.width, d["height"] = k.height;
  d["inlier_ratio_x"] = s.inlier_ratio_x, d["inlier_ratio_y"] = s.inlier_ratio_y;
  d["warnings"] = calib::camera_warnings(k);
  return d;
}

nb::list devices() {
  std::vector<vk::DeviceInfo> list;
  {
    nb::gil_scoped_release release;
    list = vk::Context::list_devices();
  }
  nb::list out;
  for (const vk::DeviceInfo& d : list) {
    nb::dict e;
    e["index"] = d.index, e["name"] = d.name, e["driver"] = d.driver;
    const char* type = d.type == VK_PHYSICAL_DEVICE_TYPE_DISCRETE_GPU     ? "discrete-gpu"
                       : d.type == VK_PHYSICAL_DEVICE_TYPE_INTEGRATED_GPU ? "integrated-gpu"
                       : d.type == VK_PHYSICAL_DEVICE_TYPE_VIRTUAL_GPU    ? "virtual-gpu"
                       : d.type == VK_PHYSICAL_DEVICE_TYPE_CPU            ? "cpu"
                                                                          : "other";
    e["type"] = type;
    e["vulkan"] = std::to_string(VK_API_VERSION_MAJOR(d.api_version)) + "." + std::to_string(VK_API_VERSION_MINOR(d.api_version));
    e["device_local_bytes"] = d.device_local_bytes;
    e["matrix_units"] = !d.matrix_shapes.empty();
    out.append(e);
  }
  return out;
}

}  // namespace

NB_MODULE(_diffcalib, m) {
  m.doc() = "The diffcalib engine (use the diffcalib package, which wraps this module).";
  m.attr("__version__") = DIFFCALIB_VERSION;
  static nb::exception<Cancelled> cancelled(m, "Cancelled");
  cancelled.attr("__doc__") = "A calibration stopped because its progress callback returned False.";
  nb::register_exception_translator([](const std::exception_ptr& p, void*) {
    try {
      std::rethrow_exception(p);
    } catch (const Cancelled& e) {
      PyErr_SetString(cancelled.ptr(), e.what());
    } catch (const DeviceError& e) {
      PyErr_SetString(PyExc_RuntimeError, e.what());
    } catch (const Error& e) {  // the caller's input: an image, a model folder, an option
      PyErr_SetString(PyExc_ValueError, e.what());
    } catch (const std::filesystem::filesystem_error& e) {
      PyErr_SetString(PyExc_OSError, e.what());
    }
  });

  nb::class_<RunArgs>(m, "RunArgs")
      .def(nb::init<>())
      .def_rw("steps", &RunArgs::steps)
      .def_rw("ensemble", &RunArgs::ensemble)
      .def_rw("seed", &RunArgs::seed)
      .def_rw("one_dof", &RunArgs::one_dof)
      .def_rw("reference_quirks", &RunArgs::reference_quirks)
      .def_rw("width", &RunArgs::width)
      .def_rw("height", &RunArgs::height)
      .def_rw("batch", &RunArgs::batch);

  nb::class_<Result>(m, "Result")
      .def_prop_ro("fx", [](const Result& r) { return r.c->k.fx; })
      .def_prop_ro("fy", [](const Result& r) { return r.c->k.fy; })
      .def_prop_ro("cx", [](const Result& r) { return r.c->k.cx; })
      .def_prop_ro("cy", [](const Result& r) { return r.c->k.cy; })
      .def_prop_ro("width", [](const Result& r) { return r.c->k.width; })
      .def_prop_ro("height", [](const Result& r) { return r.c->k.height; })
      .def_prop_ro("fx_std", [](const Result& r) { return r.c->fx_std; })
      .def_prop_ro("fy_std", [](const Result& r) { return r.c->fy_std; })
      .def_prop_ro("inlier_ratio_x", [](const Result& r) { return r.c->solution.inlier_ratio_x; })
      .def_prop_ro("inlier_ratio_y", [](const Result& r) { return r.c->solution.inlier_ratio_y; })
      .def_prop_ro("warnings", [](const Result& r) { return r.c->warnings; })
      .def_prop_ro("source", [](const Result& r) { return r.c->source; })
      .def_prop_ro(
          "incident",
          [](const Result& r) {
            const HostTensor& t = r.c->run.incident;
            return view(t, {static_cast<size_t>(t.shape[0]), static_cast<size_t>(t.shape[1]), 3});
          },
          nb::rv_policy::reference_internal)
      .def_prop_ro(
          "depth",
          [](const Result& r) {
            const HostTensor& t = r.c->run.depth;
            return view(t, {static_cast<size_t>(t.shape[0]), static_cast<size_t>(t.shape[1])});
          },
          nb::rv_policy::reference_internal)
      .def("points",
           [](const Result& r) {
             calib::PointCloud pc = r.c->points();
             const size_t n = pc.size();
             return nb::make_tuple(owned(std::move(pc.xyz), {n, 3}), owned(std::move(pc.rgb), {n, 3}));
           })
      .def("intrinsics_json", [](const Result& r) { return r.c->intrinsics_json().dump(); })
      .def_prop_ro("fingerprint", [](const Result& r) { return r.c->fingerprint; })
      .def("write", [](const Result& r, const std::string& dir) {
        std::string written;
        {
          nb::gil_scoped_release release;
          written = r.c->write(dir).dump();
        }
        return written;
      });

  nb::class_<Calibrator>(m, "Calibrator")
      .def(nb::init<const std::string&, const std::string&, bool, uint64_t>(), "model"_a, "device"_a, "fp16"_a,
           "max_device_memory"_a)
      .def("calibrate_file", &Calibrator::calibrate_file, "path"_a, "args"_a, "progress"_a.none())
      .def("calibrate_rgb", &Calibrator::calibrate_rgb, "rgb"_a, "args"_a, "progress"_a.none())
      .def("fingerprint", &Calibrator::fingerprint, "path"_a, "args"_a)
      .def_prop_ro("model", &Calibrator::model)
      .def_prop_ro("device", &Calibrator::device);

  m.def("solve", &solve, "incident"_a, "image_width"_a, "image_height"_a, "one_dof"_a, "reference_quirks"_a);
  m.def("devices", &devices);
  m.def("result_complete", [](const std::string& dir, const std::string& fp) { return calib::result_complete(dir, fp); });
  m.def(
      "gather_images",
      [](const std::vector<std::string>& inputs, const std::vector<std::string>& lists, const std::string& out) {
        nb::list images;
        for (const calib::CollectionImage& img : calib::gather_images(inputs, lists, out))
          images.append(nb::make_tuple(img.path, img.folder(out)));
        return images;
      },
      "inputs"_a, "lists"_a, "out"_a);
  // the command line's --summary lines, for the Ray driver
  nb::class_<calib::SummaryLog>(m, "SummaryLog")
      .def(nb::init<const std::string&>(), "path"_a)
      .def("append", [](calib::SummaryLog& log, const std::string& line) { log.append(nlohmann::json::parse(line)); },
           "line"_a);
  m.def(
      "shard_holds",
      [](const std::string& shard, const std::string& key) { return calib::Shard::parse(shard).holds(key); }, "shard"_a,
      "key"_a);
  m.def("default_model_folder", [] { return calib::default_model_folder(); });
}
