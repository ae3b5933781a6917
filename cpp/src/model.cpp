#include "hsurf/model.hpp"

#include <algorithm>
#include <array>
#include <cctype>
#include <cstring>
#include <fstream>
#include <onnxruntime_cxx_api.h>
#include <string>
#include <vector>

#include "hsurf/errors.hpp"
#include "hsurf/ort_runtime.hpp"
#include "hsurf/parallel.hpp"

namespace hsurf {

struct Model::Session {
  Ort::Session session{nullptr};
};

namespace {

constexpr const char* kInput = "patches";
constexpr const char* kOutput = "normals";
constexpr const char* kPointOutput = "point_normals";

// Where external data files of a model are looked for: nowhere (see make_options).
constexpr const char* kNoExternalDataFolder = "/nonexistent/hsurf-models-hold-no-external-data";

Ort::SessionOptions make_options(const ModelOptions& options) {
  if (options.threads < 1 || options.threads > kMaxThreads)
    throw InputError("threads must be between 1 and " + std::to_string(kMaxThreads) + ", not " +
                     std::to_string(options.threads));
  Ort::SessionOptions so;
  so.SetIntraOpNumThreads(options.threads);
  so.SetInterOpNumThreads(1);
  so.SetExecutionMode(ORT_SEQUENTIAL);
  so.SetGraphOptimizationLevel(GraphOptimizationLevel::ORT_ENABLE_ALL);
  // Spinning intra-op threads would steal the cores patch extraction runs on between calls.
  so.AddConfigEntry("session.intra_op.allow_spinning", "0");
  // No CPU arena: its power-of-two growth can double peak memory; plain allocations keep the
  // footprint of a batch what it needs, so memory budgets hold.
  so.DisableCpuMemArena();
  // A model is one file: weights kept in external data files would be looked for relative
  // to the working directory (the session is built from bytes), so they are looked for in a
  // folder that does not exist, and such a model is refused with a message that says so.
  so.AddConfigEntry("session.model_external_initializers_file_folder_path",
                    kNoExternalDataFolder);
  if (options.device == "cuda") {
    const auto providers = available_providers();
    if (std::find(providers.begin(), providers.end(), "CUDAExecutionProvider") == providers.end())
      throw RuntimeLoadError(
          "device='cuda' needs an ONNX Runtime with the CUDA execution provider (pip install "
          "onnxruntime-gpu); this one has only the CPU provider");
    OrtCUDAProviderOptions cuda{};
    so.AppendExecutionProvider_CUDA(cuda);
  } else if (options.device != "cpu") {
    throw InputError("device must be 'cpu' or 'cuda', not '" + options.device + "'");
  }
  return so;
}

// A count from the model's metadata: decimal digits (no '+', spaces or other text); a
// negative or more than 9-digit value is out of range.
int metadata_int(const std::string& key, const std::string& text) {
  const bool negative = !text.empty() && text[0] == '-';
  const std::string body = negative ? text.substr(1) : text;
  const bool digits = !body.empty() && std::all_of(body.begin(), body.end(), [](char c) {
    return c >= '0' && c <= '9';
  });
  if (!digits) throw ModelError("metadata '" + key + "' = '" + text + "' is not an integer");
  if (negative || body.size() > 9)
    throw ModelError("metadata '" + key + "' = " + text + " is out of range");
  return std::stoi(body);
}

std::string describe_shape(const std::vector<int64_t>& shape) {
  std::string s = "[";
  for (size_t i = 0; i < shape.size(); ++i) {
    if (i) s += ", ";
    s += shape[i] < 0 ? std::string("?") : std::to_string(shape[i]);
  }
  return s + "]";
}

}  // namespace

Model::Model(std::unique_ptr<Session> session, const ModelOptions& options)
    : session_(std::move(session)), options_(options) {}

Model::~Model() = default;

std::shared_ptr<Model> Model::from_file(const std::string& path, const ModelOptions& options) {
  std::ifstream file(path, std::ios::binary);
  if (!file) throw ModelError("model file not found or unreadable: " + path);
  std::string bytes((std::istreambuf_iterator<char>(file)), std::istreambuf_iterator<char>());
  try {
    return from_bytes(bytes, options);
  } catch (const ModelError& e) {
    throw ModelError(path + ": " + e.what());
  }
}

std::shared_ptr<Model> Model::from_bytes(const std::string& bytes, const ModelOptions& options) {
  if (bytes.empty()) throw ModelError("the model is empty (0 bytes)");
  Ort::Env& env = runtime_env();  // first: throws RuntimeLoadError before any other API call
  auto session = std::make_unique<Session>();
  Ort::SessionOptions so = make_options(options);
  try {
    session->session = Ort::Session(env, bytes.data(), bytes.size(), so);
  } catch (const Ort::Exception& e) {
    std::string message = e.what();
    std::transform(message.begin(), message.end(), message.begin(),
                   [](unsigned char c) { return static_cast<char>(std::tolower(c)); });
    // ONNX Runtime's words for it: the folder above in a path, or shape inference's.
    const bool external = message.find(kNoExternalDataFolder) != std::string::npos ||
                          message.find("external tensor") != std::string::npos ||
                          message.find("external data") != std::string::npos;
    if (external)
      throw ModelError(
          "the model keeps weights in external data files, which hsurf does not load: an "
          "hsurf model is one .onnx file (save it with onnx.save(model, path, "
          "save_as_external_data=False))");
    throw ModelError(std::string("not a loadable ONNX model (truncated or not ONNX?): ") +
                     e.what());
  }
  std::shared_ptr<Model> model(new Model(std::move(session), options));
  model->check_contract();
  return model;
}

void Model::check_contract() {
  Ort::Session& s = session_->session;
  Ort::AllocatorWithDefaultOptions alloc;
  try {
    Ort::ModelMetadata meta = s.GetModelMetadata();
    for (auto& key : meta.GetCustomMetadataMapKeysAllocated(alloc)) {
      const std::string k = key.get();
      metadata_[k] = meta.LookupCustomMetadataMapAllocated(k.c_str(), alloc).get();
    }
  } catch (const Ort::Exception& e) {
    throw ModelError(std::string("cannot read the model's metadata: ") + e.what());
  }
  auto format = metadata_.find("hsurf.format");
  if (format == metadata_.end())
    throw ModelError("not an hsurf model: metadata key 'hsurf.format' is missing");
  if (format->second != "1")
    throw ModelError("hsurf model format '" + format->second +
                     "' is not supported (this version reads format 1)");
  auto ps = metadata_.find("hsurf.patch_size");
  if (ps == metadata_.end())
    throw ModelError("hsurf model lacks the metadata key 'hsurf.patch_size'");
  patch_size_ = metadata_int("hsurf.patch_size", ps->second);
  if (patch_size_ < 2 || patch_size_ > 100000)
    throw ModelError("metadata 'hsurf.patch_size' = " + ps->second + " is out of range");
  auto bpp = metadata_.find("hsurf.bytes_per_patch");
  if (bpp != metadata_.end()) {  // sizes batches: a value the engine cannot use is an error
    long long value = -1;
    try {
      size_t used = 0;
      value = std::stoll(bpp->second, &used);
      if (used != bpp->second.size()) value = -1;
    } catch (const std::exception&) {
    }
    if (value < 0 || value > (int64_t{1} << 40))
      throw ModelError("metadata 'hsurf.bytes_per_patch' = '" + bpp->second +
                       "' is not a byte count between 0 and 2^40");
  }

  bool has_input = false;
  for (size_t i = 0; i < s.GetInputCount(); ++i) {
    const std::string name = s.GetInputNameAllocated(i, alloc).get();
    auto info = s.GetInputTypeInfo(i);
    if (info.GetONNXType() != ONNX_TYPE_TENSOR)
      throw ModelError("model input '" + name + "' is not a tensor");
    auto tensor = info.GetTensorTypeAndShapeInfo();
    if (name != kInput)
      throw ModelError("model has an input '" + name + "'; the contract allows only 'patches'");
    has_input = true;
    const auto shape = tensor.GetShape();
    if (tensor.GetElementType() != ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT)
      throw ModelError("model input 'patches' must be float32");
    if (shape.size() != 3 || (shape[1] >= 0 && shape[1] != patch_size_) ||
        (shape[2] >= 0 && shape[2] != 3) || shape[0] >= 0)
      throw ModelError("model input 'patches' has shape " + describe_shape(shape) +
                       "; the contract needs [batch, " + std::to_string(patch_size_) +
                       ", 3] with a dynamic batch");
  }
  if (!has_input) throw ModelError("model has no input named 'patches'");

  bool has_output = false;
  for (size_t i = 0; i < s.GetOutputCount(); ++i) {
    const std::string name = s.GetOutputNameAllocated(i, alloc).get();
    if (name != kOutput) continue;
    has_output = true;
    auto info = s.GetOutputTypeInfo(i);
    if (info.GetONNXType() != ONNX_TYPE_TENSOR)
      throw ModelError("model output 'normals' is not a tensor");
    auto tensor = info.GetTensorTypeAndShapeInfo();
    const auto shape = tensor.GetShape();
    if (tensor.GetElementType() != ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT)
      throw ModelError("model output 'normals' must be float32");
    if (shape.size() != 2 || (shape[1] >= 0 && shape[1] != 3))
      throw ModelError("model output 'normals' has shape " + describe_shape(shape) +
                       "; the contract needs [batch, 3]");
  }
  if (!has_output) throw ModelError("model has no output named 'normals'");

  auto pn = metadata_.find("hsurf.point_normals");
  bool has_points = false;
  for (size_t i = 0; i < s.GetOutputCount(); ++i) {
    if (std::string(s.GetOutputNameAllocated(i, alloc).get()) != kPointOutput) continue;
    has_points = true;
    if (pn == metadata_.end())
      throw ModelError("model has an output 'point_normals' but no 'hsurf.point_normals' metadata");
    point_normals_ = metadata_int("hsurf.point_normals", pn->second);
    if (point_normals_ < 1 || point_normals_ > patch_size_)
      throw ModelError("metadata 'hsurf.point_normals' must be in [1, patch size]");
    auto info = s.GetOutputTypeInfo(i);  // must outlive the shape view below
    if (info.GetONNXType() != ONNX_TYPE_TENSOR)
      throw ModelError("model output 'point_normals' is not a tensor");
    auto tensor = info.GetTensorTypeAndShapeInfo();
    const auto shape = tensor.GetShape();
    if (tensor.GetElementType() != ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT || shape.size() != 3 ||
        (shape[1] >= 0 && shape[1] != point_normals_) || (shape[2] >= 0 && shape[2] != 3))
      throw ModelError("model output 'point_normals' has shape " + describe_shape(shape) +
                       "; the contract needs float32 [batch, " + std::to_string(point_normals_) +
                       ", 3]");
  }
  if (pn != metadata_.end() && !has_points)
    throw ModelError("metadata 'hsurf.point_normals' is set but the model has no output "
                     "'point_normals'");
}

void Model::run(const float* patches, int64_t count, float* normals, RunControl* control) const {
  run_with_points_impl(patches, count, normals, nullptr, control);
}

void Model::run_with_points(const float* patches, int64_t count, float* normals,
                            float* point_normals, RunControl* control) const {
  if (point_normals_ <= 0) throw InputError("this model has no patch-to-patch head");
  run_with_points_impl(patches, count, normals, point_normals, control);
}

void Model::run_with_points_impl(const float* patches, int64_t count, float* normals,
                                 float* point_normals, RunControl* control) const {
  if (count <= 0) return;
  const std::array<int64_t, 3> shape{count, patch_size_, 3};
  auto memory = Ort::MemoryInfo::CreateCpu(OrtArenaAllocator, OrtMemTypeDefault);
  Ort::Value input = Ort::Value::CreateTensor<float>(
      memory, const_cast<float*>(patches), static_cast<size_t>(count) * patch_size_ * 3,
      shape.data(), shape.size());
  const char* in_names[] = {kInput};
  const char* out_names[] = {kOutput, kPointOutput};
  const size_t n_out = point_normals ? 2 : 1;
  Ort::RunOptions run_options;
  if (control) {
    control->check();
    control->set_active_run(run_options);
  }
  std::vector<Ort::Value> outputs;
  try {
    outputs = session_->session.Run(run_options, in_names, &input, 1, out_names, n_out);
  } catch (const Ort::Exception& e) {
    if (control) control->set_active_run(nullptr);
    if (control && control->cancelled()) throw Cancelled();
    throw InferenceError(std::string("ONNX Runtime failed while running the model: ") + e.what());
  }
  if (control) control->set_active_run(nullptr);
  auto info = outputs[0].GetTensorTypeAndShapeInfo();
  const auto out_shape = info.GetShape();
  if (out_shape.size() != 2 || out_shape[0] != count || out_shape[1] != 3)
    throw InferenceError("the model returned 'normals' of shape " + describe_shape(out_shape) +
                         " for a batch of " + std::to_string(count));
  std::memcpy(normals, outputs[0].GetTensorData<float>(), sizeof(float) * count * 3);
  if (point_normals) {
    const auto pshape = outputs[1].GetTensorTypeAndShapeInfo().GetShape();
    if (pshape.size() != 3 || pshape[0] != count || pshape[1] != point_normals_ || pshape[2] != 3)
      throw InferenceError("the model returned 'point_normals' of shape " +
                           describe_shape(pshape));
    std::memcpy(point_normals, outputs[1].GetTensorData<float>(),
                sizeof(float) * count * point_normals_ * 3);
  }
}

}  // namespace hsurf
