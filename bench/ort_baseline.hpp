// ort_baseline.hpp: ONNX Runtime's CPU library as a baseline engine for `anomnovic bench mae`
// (docs/onnxruntime.md).
//
// The library is loaded with dlopen() at run time (no link-time dependency) and driven through
// its C API, OrtGetApiBase()->GetApi(ORT_API_VERSION) with the version of the headers the bench
// was compiled against (ANOMNOVIC_ORT_INCLUDE_DIR; tools/fetch-onnxruntime.sh fetches API 29
// headers and a 1.31.1 library, which serves API 29). Without those headers the bench compiles
// this file to stubs: built() is false and create() fails with kUnsupported.
//
// Session: CPU execution provider, intra-op threads = `threads`, inter-op threads 1, sequential
// execution, graph optimisation level "all", intra-op spinning as `spin` (ONNX Runtime's
// default is on).
//
// The model must have one float32 input and one float32 output whose shapes equal
// input_shape / output_shape exactly (tools/export_mae_onnx.py writes a fixed batch). The
// input and output tensors wrap the caller's buffers, which must outlive the OrtBaseline;
// run() reads `input` and writes `output` in place.
#pragma once

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "anomnovic/runtime/status.hpp"

namespace anomnovic::bench {

class OrtBaseline {
 public:
  struct Options {
    std::string library;  // path of libonnxruntime.so(.1)
    std::string model;    // path of the .onnx file
    int threads = 1;
    bool spin = true;
    std::vector<std::int64_t> input_shape;
    std::vector<std::int64_t> output_shape;
    const float* input = nullptr;  // prod(input_shape) floats
    float* output = nullptr;       // prod(output_shape) floats
  };

  // True when the bench was compiled with the ONNX Runtime headers.
  static bool built() noexcept;

  // Loads the library, checks the API version, creates the session and checks the model's
  // input/output names, types and shapes. Errors name the library or model file and say
  // what was expected and what was found.
  static runtime::Expected<std::unique_ptr<OrtBaseline>> create(const Options& options);

  // One forward: input -> output. An error carries ONNX Runtime's message.
  runtime::Result run();

  // "1.31.1 (API 29)".
  const std::string& version() const noexcept;

  ~OrtBaseline();
  OrtBaseline(const OrtBaseline&) = delete;
  OrtBaseline& operator=(const OrtBaseline&) = delete;

  struct Impl;

 private:
  explicit OrtBaseline(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace anomnovic::bench
