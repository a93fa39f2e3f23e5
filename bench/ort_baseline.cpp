// ort_baseline.cpp: see ort_baseline.hpp. Compiled with ANOMNOVIC_BENCH_WITH_ORT=1 when CMake
// was given ANOMNOVIC_ORT_INCLUDE_DIR (the directory of onnxruntime_c_api.h); stubs otherwise.
#include "ort_baseline.hpp"

#include <utility>

#ifdef ANOMNOVIC_BENCH_WITH_ORT
#include <dlfcn.h>
#include <onnxruntime_c_api.h>
#endif

namespace anomnovic::bench {

using runtime::Error;
using runtime::Expected;
using runtime::make_error;
using runtime::Result;
using runtime::Status;

#ifdef ANOMNOVIC_BENCH_WITH_ORT

namespace {

std::string shape_string(const std::vector<std::int64_t>& s) {
  std::string r = "[";
  for (std::size_t i = 0; i < s.size(); ++i) {
    if (i > 0) r += ',';
    r += std::to_string(s[i]);
  }
  return r + "]";
}

std::size_t element_count(const std::vector<std::int64_t>& s) {
  std::size_t n = 1;
  for (auto d : s) n *= static_cast<std::size_t>(d);
  return n;
}

}  // namespace

struct OrtBaseline::Impl {
  const OrtApi* api = nullptr;
  OrtEnv* env = nullptr;
  OrtSessionOptions* options = nullptr;
  OrtSession* session = nullptr;
  OrtMemoryInfo* memory = nullptr;
  OrtValue* input = nullptr;
  OrtValue* output = nullptr;
  std::string input_name, output_name;
  std::string version;
  std::string model;

  ~Impl() {
    if (api == nullptr) return;
    if (output) api->ReleaseValue(output);
    if (input) api->ReleaseValue(input);
    if (memory) api->ReleaseMemoryInfo(memory);
    if (session) api->ReleaseSession(session);
    if (options) api->ReleaseSessionOptions(options);
    if (env) api->ReleaseEnv(env);
    // The library stays loaded: unloading it under its own thread pool is not worth the risk
    // in a bench process that is about to exit.
  }

  // ONNX Runtime status -> Error (and releases the status).
  Result check(OrtStatus* s, const std::string& what) const {
    if (s == nullptr) return {};
    std::string msg = what + ": " + api->GetErrorMessage(s);
    api->ReleaseStatus(s);
    return make_error(Status::kInternal, msg);
  }

  // Name, element type and shape of input/output `index`; checks them against `want`.
  Result check_io(bool is_input, const std::vector<std::int64_t>& want, std::string* name) {
    const char* kind = is_input ? "input" : "output";
    OrtAllocator* alloc = nullptr;
    if (auto r = check(api->GetAllocatorWithDefaultOptions(&alloc), "default allocator"); !r) {
      return r;
    }
    char* n = nullptr;
    OrtStatus* st = is_input ? api->SessionGetInputName(session, 0, alloc, &n)
                             : api->SessionGetOutputName(session, 0, alloc, &n);
    if (auto r = check(st, model + ": " + kind + " name"); !r) return r;
    *name = n;
    if (OrtStatus* fs = api->AllocatorFree(alloc, n)) api->ReleaseStatus(fs);

    OrtTypeInfo* info = nullptr;
    st = is_input ? api->SessionGetInputTypeInfo(session, 0, &info)
                  : api->SessionGetOutputTypeInfo(session, 0, &info);
    if (auto r = check(st, model + ": " + kind + " type"); !r) return r;
    const OrtTensorTypeAndShapeInfo* tensor = nullptr;
    ONNXTensorElementDataType type = ONNX_TENSOR_ELEMENT_DATA_TYPE_UNDEFINED;
    std::size_t rank = 0;
    std::vector<std::int64_t> got;
    Result r = check(api->CastTypeInfoToTensorInfo(info, &tensor), model + ": " + kind);
    if (r && tensor == nullptr) {
      r = make_error(Status::kUnsupported,
                     model + ": " + kind + " '" + *name + "' is not a tensor");
    }
    if (r) r = check(api->GetTensorElementType(tensor, &type), model + ": " + kind);
    if (r) r = check(api->GetDimensionsCount(tensor, &rank), model + ": " + kind);
    if (r) {
      got.resize(rank);
      r = check(api->GetDimensions(tensor, got.data(), rank), model + ": " + kind);
    }
    api->ReleaseTypeInfo(info);
    if (!r) return r;
    if (type != ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT) {
      return make_error(Status::kDTypeMismatch, model + ": " + kind + " '" + *name +
                                                    "': element type " + std::to_string(type) +
                                                    ", expected float32");
    }
    if (got != want) {
      return make_error(Status::kShapeMismatch,
                        model + ": " + kind + " '" + *name + "': shape " + shape_string(got) +
                            ", expected " + shape_string(want) +
                            " (export with tools/export_mae_onnx.py --batch matching --batch)");
    }
    return {};
  }
};

bool OrtBaseline::built() noexcept { return true; }

Expected<std::unique_ptr<OrtBaseline>> OrtBaseline::create(const Options& o) {
  if (o.input == nullptr || o.output == nullptr) {
    return make_error(Status::kInvalidArgument, "ONNX Runtime baseline: null input or output");
  }
  void* lib = dlopen(o.library.c_str(), RTLD_NOW | RTLD_LOCAL);
  if (lib == nullptr) {
    const char* e = dlerror();
    return make_error(Status::kNotFound,
                      o.library + ": cannot load: " + (e ? e : "unknown dlopen error"));
  }
  using GetApiBase = const OrtApiBase* (*)();
  auto get_base = reinterpret_cast<GetApiBase>(dlsym(lib, "OrtGetApiBase"));
  if (get_base == nullptr) {
    return make_error(Status::kNotFound, o.library + ": no symbol OrtGetApiBase");
  }
  const OrtApiBase* base = get_base();
  auto impl = std::make_unique<Impl>();
  impl->model = o.model;
  const char* lib_version = base->GetVersionString();
  impl->version = std::string(lib_version ? lib_version : "?") + " (API " +
                  std::to_string(ORT_API_VERSION) + ")";
  impl->api = base->GetApi(ORT_API_VERSION);
  if (impl->api == nullptr) {
    return make_error(Status::kUnsupported,
                      o.library + ": ONNX Runtime " + (lib_version ? lib_version : "?") +
                          " does not serve C API version " + std::to_string(ORT_API_VERSION) +
                          " (the headers' version)");
  }
  const OrtApi* api = impl->api;
  Impl& s = *impl;
  Result r = s.check(api->CreateEnv(ORT_LOGGING_LEVEL_WARNING, "anomnovic-bench", &s.env),
                     "ONNX Runtime CreateEnv");
  if (r) r = s.check(api->CreateSessionOptions(&s.options), "CreateSessionOptions");
  if (r) r = s.check(api->SetIntraOpNumThreads(s.options, o.threads), "SetIntraOpNumThreads");
  if (r) r = s.check(api->SetInterOpNumThreads(s.options, 1), "SetInterOpNumThreads");
  if (r) r = s.check(api->SetSessionExecutionMode(s.options, ORT_SEQUENTIAL), "execution mode");
  if (r) {
    r = s.check(api->SetSessionGraphOptimizationLevel(s.options, ORT_ENABLE_ALL),
                "graph optimization level");
  }
  if (r) {
    r = s.check(api->AddSessionConfigEntry(s.options, "session.intra_op.allow_spinning",
                                           o.spin ? "1" : "0"),
                "session.intra_op.allow_spinning");
  }
  if (r) r = s.check(api->CreateSession(s.env, o.model.c_str(), s.options, &s.session), o.model);
  if (!r) return r.error();

  std::size_t n_in = 0, n_out = 0;
  r = s.check(api->SessionGetInputCount(s.session, &n_in), o.model);
  if (r) r = s.check(api->SessionGetOutputCount(s.session, &n_out), o.model);
  if (!r) return r.error();
  if (n_in != 1 || n_out != 1) {
    return make_error(Status::kUnsupported, o.model + ": " + std::to_string(n_in) + " inputs, " +
                                                std::to_string(n_out) +
                                                " outputs, expected 1 and 1");
  }
  if (r = s.check_io(true, o.input_shape, &s.input_name); !r) return r.error();
  if (r = s.check_io(false, o.output_shape, &s.output_name); !r) return r.error();

  r = s.check(api->CreateCpuMemoryInfo(OrtDeviceAllocator, OrtMemTypeDefault, &s.memory),
              "CreateCpuMemoryInfo");
  if (r) {
    // ONNX Runtime does not write its inputs; the C API takes a non-const pointer.
    r = s.check(api->CreateTensorWithDataAsOrtValue(s.memory, const_cast<float*>(o.input),
                                                    element_count(o.input_shape) * sizeof(float),
                                                    o.input_shape.data(), o.input_shape.size(),
                                                    ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT, &s.input),
                "input tensor");
  }
  if (r) {
    r = s.check(api->CreateTensorWithDataAsOrtValue(s.memory, o.output,
                                                    element_count(o.output_shape) * sizeof(float),
                                                    o.output_shape.data(), o.output_shape.size(),
                                                    ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT, &s.output),
                "output tensor");
  }
  if (!r) return r.error();
  return std::unique_ptr<OrtBaseline>(new OrtBaseline(std::move(impl)));
}

Result OrtBaseline::run() {
  Impl& s = *impl_;
  const char* in_names[] = {s.input_name.c_str()};
  const char* out_names[] = {s.output_name.c_str()};
  const OrtValue* inputs[] = {s.input};
  // The output OrtValue wraps the caller's buffer: Run writes into it in place.
  return s.check(s.api->Run(s.session, nullptr, in_names, inputs, 1, out_names, 1, &s.output),
                 s.model + ": Run");
}

#else  // !ANOMNOVIC_BENCH_WITH_ORT

struct OrtBaseline::Impl {
  std::string version;
};

bool OrtBaseline::built() noexcept { return false; }

Expected<std::unique_ptr<OrtBaseline>> OrtBaseline::create(const Options&) {
  return make_error(Status::kUnsupported,
                    "ONNX Runtime baseline: not built (configure with "
                    "-DANOMNOVIC_ORT_INCLUDE_DIR=<dir of onnxruntime_c_api.h>; "
                    "tools/fetch-onnxruntime.sh fetches it)");
}

Result OrtBaseline::run() {
  return make_error(Status::kUnsupported, "ONNX Runtime baseline: not built");
}

#endif

OrtBaseline::OrtBaseline(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
OrtBaseline::~OrtBaseline() = default;
const std::string& OrtBaseline::version() const noexcept { return impl_->version; }

}  // namespace anomnovic::bench
