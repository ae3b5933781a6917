// Python bindings of the hsurf core (module hsurf._engine). Thin: argument conversion, GIL
// handling and exception mapping only; validation with friendly messages lives in the Python
// package, and the core checks every size again.
#include <pybind11/functional.h>
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <chrono>
#include <exception>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <thread>

#include "hsurf/cloud.hpp"
#include "hsurf/engine.hpp"
#include "hsurf/errors.hpp"
#include "hsurf/knn.hpp"
#include "hsurf/model.hpp"
#include "hsurf/ort_runtime.hpp"
#include "hsurf/parallel.hpp"
#include "hsurf/patches.hpp"
#include "hsurf/smoothing.hpp"

namespace py = pybind11;
using namespace hsurf;

namespace {

// A Python str of UTF-8 `text`, with U+FFFD for bytes that are not UTF-8.
py::str lenient_str(const std::string& text) {
  PyObject* decoded =
      PyUnicode_DecodeUTF8(text.data(), static_cast<Py_ssize_t>(text.size()), "replace");
  if (!decoded) throw py::error_already_set();
  return py::reinterpret_steal<py::str>(decoded);
}

// A Cloud plus its lazily built KD-tree, shared by Python objects that use it.
class IndexedCloud {
 public:
  IndexedCloud(Cloud cloud, int threads) : cloud_(std::move(cloud)), threads_(threads) {}
  const Cloud& cloud() const { return cloud_; }
  const KnnIndex& index() {
    std::call_once(built_, [this] { index_ = std::make_unique<KnnIndex>(cloud_, threads_); });
    return *index_;
  }

 private:
  Cloud cloud_;
  int threads_;
  std::once_flag built_;
  std::unique_ptr<KnnIndex> index_;
};

Cloud cloud_from_array(const py::array& points) {
  if (points.ndim() != 2 || points.shape(1) != 3)
    throw InputError("points must have shape (N, 3)");
  CoordinateView view;
  if (points.dtype().equal(py::dtype::of<float>()))  // native byte order only
    view.type = ScalarType::Float32;
  else if (points.dtype().equal(py::dtype::of<double>()))
    view.type = ScalarType::Float64;
  else
    throw InputError("points must be float32 or float64 in native byte order");
  view.data = points.data();
  view.rows = points.shape(0);
  view.row_stride = points.strides(0);
  view.col_stride = points.strides(1);
  return Cloud::from_view(view);
}

using Queries = py::array_t<int64_t, py::array::c_style | py::array::forcecast>;

int checked_threads(int threads) {
  if (threads < 1 || threads > kMaxThreads)
    throw InputError("threads must be between 1 and " + std::to_string(kMaxThreads) + ", not " +
                     std::to_string(threads));
  return threads;
}

// `queries` as a contiguous 1-D int64 array of indices in [0, n): integer dtypes only (no bool,
// no float), every value checked, so the core never sees an index it cannot use.
Queries checked_queries(const py::handle& queries, int64_t n) {
  if (!py::isinstance<py::array>(queries))
    throw InputError("queries must be a numpy array of integers");
  const auto array = py::reinterpret_borrow<py::array>(queries);
  if (array.ndim() != 1)
    throw InputError("queries must be one-dimensional, got " + std::to_string(array.ndim()) +
                     " dimensions");
  const char kind = array.dtype().kind();
  if (kind != 'i' && kind != 'u')
    throw InputError(std::string("queries must be integers, got dtype kind '") + kind + "'");
  if (kind == 'u' && array.itemsize() == 8) {  // values above INT64_MAX would wrap to negative
    const auto wide = py::array_t<uint64_t, py::array::forcecast>::ensure(array);
    if (!wide) throw InputError("queries cannot be read as uint64");
    auto view = wide.unchecked<1>();
    for (py::ssize_t i = 0; i < view.shape(0); ++i)
      if (view(i) >= static_cast<uint64_t>(n))
        throw InputError("query index " + std::to_string(view(i)) + " is out of range [0, " +
                         std::to_string(n) + ")");
  }
  const auto result = Queries::ensure(array);  // copies only when not contiguous int64 already
  if (!result) throw InputError("queries cannot be converted to int64");
  const int64_t* q = result.data();
  for (py::ssize_t i = 0; i < result.size(); ++i)
    if (q[i] < 0 || q[i] >= n)
      throw InputError("query index " + std::to_string(q[i]) + " is out of range [0, " +
                       std::to_string(n) + ")");
  return result;
}

std::optional<Queries> optional_queries(const py::object& queries, int64_t n) {
  if (queries.is_none()) return std::nullopt;
  return checked_queries(queries, n);
}

void check_count(int64_t value, const char* name, int64_t minimum, int64_t n) {
  if (value < minimum || value > n)
    throw InputError(std::string(name) + " = " + std::to_string(value) + " must be between " +
                     std::to_string(minimum) + " and the number of points (" +
                     std::to_string(n) + ")");
}

SmoothingFit smoothing_fit(const std::string& name) {
  if (name == "linear") return SmoothingFit::Linear;
  if (name == "constant") return SmoothingFit::Constant;
  throw InputError("smoothing fit must be 'linear' or 'constant', not '" + name + "'");
}

IndexedCloud& checked_cloud(const std::shared_ptr<IndexedCloud>& cloud) {
  if (!cloud) throw InputError("cloud must be an hsurf._engine.Cloud, not None");
  return *cloud;
}

// Runs `job` on a worker thread with the GIL released, waking every 50 ms on the calling thread
// to deliver Ctrl-C (as KeyboardInterrupt, after cancelling the job) and progress callbacks.
void run_interruptible(const std::function<void(RunControl&)>& job, int64_t total,
                       const std::function<void(int64_t, int64_t)>* progress) {
  RunControl control;
  std::exception_ptr error;
  std::thread worker([&] {
    try {
      job(control);
    } catch (...) {
      error = std::current_exception();
    }
    control.finish();
  });
  auto stop = [&] {
    control.cancel();
    py::gil_scoped_release release;
    worker.join();
  };
  int64_t reported = -1;
  while (true) {
    bool finished;
    {
      py::gil_scoped_release release;
      finished = control.wait_finished(std::chrono::milliseconds(50));
    }
    if (PyErr_CheckSignals() != 0) {
      stop();
      throw py::error_already_set();
    }
    if (progress && *progress && control.done() != reported) {
      reported = control.done();
      try {
        (*progress)(reported, total);
      } catch (...) {
        stop();
        throw;
      }
    }
    if (finished) break;
  }
  {
    py::gil_scoped_release release;
    worker.join();
  }
  if (error) std::rethrow_exception(error);
}

using Progress = std::function<void(int64_t, int64_t)>;
using Estimator = std::function<void(const KnnIndex&, const int64_t*, int64_t, float*,
                                     RunControl&)>;

// Normals (count, 3) of `queries` (None: every point), computed by `estimate(index, queries,
// count, out, control)` through run_interruptible; the KD-tree is built on the worker thread.
py::array_t<float> estimate_normals(IndexedCloud& c, const py::object& queries,
                                    const std::optional<Progress>& progress,
                                    const Estimator& estimate) {
  const std::optional<Queries> q = optional_queries(queries, c.cloud().size());
  const int64_t count = q ? q->size() : c.cloud().size();
  py::array_t<float> out({count, int64_t{3}});
  const int64_t* pq = q ? q->data() : nullptr;
  float* dst = out.mutable_data();
  Progress cb = progress ? *progress : nullptr;
  run_interruptible([&](RunControl& control) { estimate(c.index(), pq, count, dst, control); },
                    count, &cb);
  return out;
}

}  // namespace

PYBIND11_MODULE(_engine, m) {
  m.doc() = "hsurf native core: kNN, PCA patches and ONNX Runtime inference";

  // Core exceptions become the classes of hsurf.errors (pure Python, so they can be documented,
  // pickled and caught without importing the extension).
  py::register_exception_translator([](std::exception_ptr p) {
    // Messages may quote model bytes that are not UTF-8 (metadata, paths): decoded leniently.
    auto raise = [](const char* name, const char* what) {
      py::object cls = py::module_::import("hsurf.errors").attr(name);
      PyErr_SetObject(cls.ptr(), lenient_str(what).ptr());
    };
    try {
      if (p) std::rethrow_exception(p);
    } catch (const InputError& e) {
      raise("InputError", e.what());
    } catch (const ModelError& e) {
      raise("ModelError", e.what());
    } catch (const RuntimeLoadError& e) {
      raise("RuntimeNotAvailable", e.what());
    } catch (const InferenceError& e) {
      raise("InferenceError", e.what());
    } catch (const Cancelled&) {
      PyErr_SetString(PyExc_KeyboardInterrupt, "cancelled");
    }
  });

  m.def("load_runtime", &load_runtime, py::arg("library_path"),
        "Load the ONNX Runtime shared library; returns its version.");
  m.def("runtime_loaded", &runtime_loaded);
  m.def("runtime_version", &runtime_version);
  m.def("header_api_version", &header_api_version);
  m.def("available_providers", &available_providers);

  py::class_<IndexedCloud, std::shared_ptr<IndexedCloud>>(m, "Cloud")
      .def(py::init([](const py::array& points, int threads) {
             return std::make_shared<IndexedCloud>(cloud_from_array(points),
                                                   checked_threads(threads));
           }),
           py::arg("points"), py::arg("threads") = 1)
      .def_property_readonly("size", [](const IndexedCloud& c) { return c.cloud().size(); })
      .def_property_readonly("origin", [](const IndexedCloud& c) { return c.cloud().origin(); })
      .def(
          "knn",
          [](IndexedCloud& c, const py::object& queries, int k, int threads) {
            const int64_t n = c.cloud().size();
            check_count(k, "k", 1, n);
            checked_threads(threads);
            const Queries q = checked_queries(queries, n);
            const int64_t count = q.size();
            py::array_t<int64_t> idx({count, static_cast<int64_t>(k)});
            py::array_t<float> d2({count, static_cast<int64_t>(k)});
            const int64_t* pq = q.data();
            int64_t* pi = idx.mutable_data();
            float* pd = d2.mutable_data();
            {
              py::gil_scoped_release release;
              c.index().query(pq, count, k, pi, pd, threads);
            }
            return py::make_tuple(idx, d2);
          },
          py::arg("queries"), py::arg("k"), py::arg("threads") = 1)
      .def(
          "patches",
          [](IndexedCloud& c, const py::object& queries, int patch_size, bool return_neighbors,
             int threads) {
            const int64_t n = c.cloud().size();
            check_count(patch_size, "patch_size", 2, n);
            checked_threads(threads);
            const Queries q = checked_queries(queries, n);
            const int64_t count = q.size();
            const int64_t p = patch_size;
            py::array_t<float> pts({count, p, int64_t{3}});
            py::array_t<float> rot({count, int64_t{3}, int64_t{3}});
            py::array_t<float> scale(count);
            py::array_t<int64_t> nbr(return_neighbors ? std::vector<int64_t>{count, p}
                                                      : std::vector<int64_t>{0, 0});
            PatchOutput out{pts.mutable_data(), rot.mutable_data(), scale.mutable_data(),
                            return_neighbors ? nbr.mutable_data() : nullptr};
            const int64_t* pq = q.data();
            {
              py::gil_scoped_release release;
              extract_patches(c.index(), pq, count, patch_size, out, threads);
            }
            if (return_neighbors) return py::tuple(py::make_tuple(pts, rot, scale, nbr));
            return py::tuple(py::make_tuple(pts, rot, scale));
          },
          py::arg("queries"), py::arg("patch_size"), py::arg("return_neighbors") = false,
          py::arg("threads") = 1)
      .def(
          "smooth_normals",
          [](IndexedCloud& c, const py::array_t<float, py::array::c_style>& normals,
             const py::object& queries, int neighbors, float angle_scale, int threads,
             const std::string& fit, int min_neighbors) {
            const int64_t n = c.cloud().size();
            if (normals.ndim() != 2 || normals.shape(0) != n || normals.shape(1) != 3)
              throw InputError("normals must have shape (" + std::to_string(n) + ", 3)");
            checked_threads(threads);
            const SmoothingOptions options{neighbors, angle_scale, smoothing_fit(fit),
                                           min_neighbors};
            const std::optional<Queries> q = optional_queries(queries, n);
            const int64_t count = q ? q->size() : n;
            py::array_t<float> out({count, int64_t{3}});
            const float* src = normals.data();
            const int64_t* pq = q ? q->data() : nullptr;
            float* dst = out.mutable_data();
            run_interruptible(
                [&](RunControl& control) {
                  smooth_normals(c.index(), src, pq, count, options, dst, threads, &control);
                },
                count, nullptr);
            return out;
          },
          py::arg("normals"), py::arg("queries") = py::none(), py::arg("neighbors") = 64,
          py::arg("angle_scale") = 0.1f, py::arg("threads") = 1, py::arg("fit") = "linear",
          py::arg("min_neighbors") = 0)
      .def(
          "local_noise",
          [](IndexedCloud& c, const py::object& queries, int threads) {
            const int64_t n = c.cloud().size();
            checked_threads(threads);
            const std::optional<Queries> q = optional_queries(queries, n);
            const int64_t count = q ? q->size() : n;
            py::array_t<float> out(count);
            const int64_t* pq = q ? q->data() : nullptr;
            float* dst = out.mutable_data();
            run_interruptible(
                [&](RunControl& control) {
                  local_noise(c.index(), pq, count, dst, threads, &control);
                },
                count, nullptr);
            return out;
          },
          py::arg("queries") = py::none(), py::arg("threads") = 1);

  py::class_<Model, std::shared_ptr<Model>>(m, "Model")
      .def_static(
          "from_file",
          [](const std::string& path, int threads, const std::string& device) {
            py::gil_scoped_release release;
            return Model::from_file(path, ModelOptions{threads, device});
          },
          py::arg("path"), py::arg("threads") = 1, py::arg("device") = "cpu")
      .def_static(
          "from_bytes",
          [](const py::bytes& data, int threads, const std::string& device) {
            std::string bytes = data;
            py::gil_scoped_release release;
            return Model::from_bytes(bytes, ModelOptions{threads, device});
          },
          py::arg("data"), py::arg("threads") = 1, py::arg("device") = "cpu")
      .def_property_readonly("patch_size", &Model::patch_size)
      .def_property_readonly("point_normals", &Model::point_normals)
      .def_property_readonly("metadata",
                             [](const Model& m) {
                               py::dict out;
                               for (const auto& [key, value] : m.metadata())
                                 out[lenient_str(key)] = lenient_str(value);
                               return out;
                             })
      .def_property_readonly("threads", [](const Model& m) { return m.options().threads; })
      .def_property_readonly("device", [](const Model& m) { return m.options().device; })
      .def(
          "run",
          [](const Model& model, const py::array_t<float, py::array::c_style>& patches) {
            if (patches.ndim() != 3 || patches.shape(1) != model.patch_size() ||
                patches.shape(2) != 3)
              throw InputError("patches must have shape (B, " +
                               std::to_string(model.patch_size()) + ", 3)");
            const int64_t count = patches.shape(0);
            py::array_t<float> out({count, int64_t{3}});
            const float* src = patches.data();
            float* dst = out.mutable_data();
            run_interruptible(
                [&](RunControl& control) { model.run(src, count, dst, &control); }, count,
                nullptr);
            return out;
          },
          py::arg("patches"), "Raw network normals (B, 3) in the patch frame.");

  py::class_<Engine, std::shared_ptr<Engine>>(m, "Engine")
      .def(py::init([](std::shared_ptr<Model> model, int threads, int64_t batch_size,
                       int64_t memory_budget) {
             return std::make_shared<Engine>(
                 model, EngineOptions{checked_threads(threads), batch_size, memory_budget});
           }),
           py::arg("model"), py::arg("threads") = 1, py::arg("batch_size") = 0,
           py::arg("memory_budget") = int64_t{1} << 30)
      .def_property_readonly("batch_size", &Engine::batch_size)
      .def_property_readonly("model", [](const Engine& e) { return &e.model(); },
                             py::return_value_policy::reference_internal)
      .def(
          "estimate",
          [](const Engine& engine, std::shared_ptr<IndexedCloud> cloud,
             const py::object& queries, std::optional<Progress> progress) {
            return estimate_normals(
                checked_cloud(cloud), queries, progress,
                [&](const KnnIndex& index, const int64_t* pq, int64_t count, float* dst,
                    RunControl& control) { engine.estimate(index, pq, count, dst, control); });
          },
          py::arg("cloud"), py::arg("queries") = py::none(), py::arg("progress") = py::none())
      .def(
          "estimate_fast",
          [](const Engine& engine, std::shared_ptr<IndexedCloud> cloud,
             const py::object& queries, std::optional<Progress> progress, int coverage,
             double reach_fraction, int smoothing, float smoothing_angle_scale,
             const std::string& smoothing_fit_name, int smoothing_min) {
            IndexedCloud& c = checked_cloud(cloud);
            const int m = engine.model().point_normals();
            if (m > 0 && (coverage < 1 || coverage > m))
              throw InputError("coverage = " + std::to_string(coverage) + " must be between 1 " +
                               "and the model's point_normals (" + std::to_string(m) + ")");
            FastOptions fast;
            fast.coverage = coverage;
            fast.reach_fraction = reach_fraction;
            fast.smoothing = smoothing;
            fast.smoothing_angle_scale = smoothing_angle_scale;
            fast.smoothing_fit = smoothing_fit(smoothing_fit_name);
            fast.smoothing_min = smoothing_min;
            return estimate_normals(
                c, queries, progress,
                [&](const KnnIndex& index, const int64_t* pq, int64_t count, float* dst,
                    RunControl& control) {
                  engine.estimate_fast(index, pq, count, dst, fast, control);
                });
          },
          py::arg("cloud"), py::arg("queries") = py::none(), py::arg("progress") = py::none(),
          py::arg("coverage") = 1, py::arg("reach_fraction") = 1.0, py::arg("smoothing") = 0,
          py::arg("smoothing_angle_scale") = 0.1f, py::arg("smoothing_fit") = "linear",
          py::arg("smoothing_min") = 0);
}
