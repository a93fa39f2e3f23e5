// novic_golden.hpp: the NOVIC decoder golden checks against shared/fixtures/novic-decoder,
// parameterised by model directory so that the fixture's own decoder directory
// (test_novic_decoder) and a directory written by tools/convert_novic_checkpoint.py
// (test_novic_convert) are held to the same upstream outputs.
#pragma once

#include <gtest/gtest.h>

#include <memory>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "anomnovic/runtime/novic_decoder.hpp"
#include "anomnovic/runtime/npy.hpp"
#include "anomnovic/runtime/worker_pool.hpp"

namespace anomnovic::novic_golden {

// Tolerances (fixtures/README.md): the upstream float32 model agrees with an independent
// float64 implementation to 1.2e-6 on layer outputs and 3.3e-6 on logits of magnitude 16; our
// float32 kernels sum in a different order, so allow atol 1e-4 + rtol 1e-5 on activations
// and logits, and 1e-4 on log-prob sums (scores); tokens and beam order exactly.
constexpr double kAtol = 1e-4;
constexpr double kRtol = 1e-5;
constexpr double kScoreTol = 1e-4;

struct Fixture {
  runtime::NovicDecoderConfig cfg;
  runtime::NovicVocab vocab;
  std::unique_ptr<runtime::SafeTensors> st;
  nlohmann::json outputs;
  runtime::NpyArray embeds;
};

// Sizes and vocabulary from config_json, weights from the safetensors file, the upstream
// outputs (outputs.json, embeds.npy) from fixture_dir. Failures are reported as test failures.
Fixture load_fixture(const std::string& config_json, const std::string& weights,
                     const std::string& fixture_dir);

std::unique_ptr<runtime::WorkerPool> make_pool(int threads);

// The largest beam width of the fixture's runs (10 for NOVIC's default).
int max_run_k(const Fixture& f);

// Sized for all the fixture's embeddings and its widest run unless given; null on failure.
std::unique_ptr<runtime::NovicDecoder> make_decoder(const Fixture& f, runtime::WorkerPool& pool,
                                                    int max_crops = 0, int max_beams = 0);

struct RunSpec {
  std::string name;
  int k;
  runtime::GuideMode guide;
  float temperature;
  bool prompted;
  std::string guide_key;  // outputs.json key of the prompted guide list ("guide5")
};

// Parses a GenerationConfig name `{greedy|beam}_k{K}_vnone_g{n|p|r}_t{T}_a0[+prompt{N}]`;
// false for what this runtime does not implement ('all', a vocab prior, length normalisation).
bool parse_run_name(const std::string& name, RunSpec* spec);

// Token sequences of a guide list: the model vocabulary (key "") or outputs.json[key] looked up
// in it.
std::vector<std::vector<int>> guide_tokens(const Fixture& f, const std::string& key);

// One run of outputs.json: finite scores (kScoreTol), probs, tokens exactly, guided beams' trie
// leaf names against upstream preds, the -inf beam count.
void check_run(const Fixture& f, runtime::NovicDecoder& dec, const RunSpec& spec);

// check_run for every run this runtime implements, skipping upstream's all-NaN run; returns
// the names checked.
std::vector<std::string> check_all_runs(const Fixture& f, runtime::NovicDecoder& dec);

}  // namespace anomnovic::novic_golden
