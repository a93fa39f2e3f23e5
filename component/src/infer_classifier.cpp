// infer_classifier.cpp: `anomnovic infer classifier --model DIR --image FILE [--classes FILE]
// [--vocab FILE] [--beam K] [--mode p|r|greedy] [--json]`: the whole image as one crop through
// the Classifier (classifier.hpp): squash-resized to the tower's input (PIL bicubic, antialiased,
// as `infer tower`), tower embedding, NOVIC beam search; prints the top nouns (all finite beams,
// at most 10) with probabilities.
//
// Output: a table (rank, noun, prob, score) on stdout, or with --json
// {"model", "image", "prompted", "mode", "beam", "results": [{"noun", "index", "prob", "score"}]}
// where index is the noun's 0-based index in the class list (prompted) or the model noun list.
#include <algorithm>
#include <cstdio>
#include <nlohmann/json.hpp>

#include "anomnovic/component/classifier.hpp"
#include "anomnovic/component/cli.hpp"
#include "anomnovic/component/image_io.hpp"

namespace anomnovic::component {
namespace {

struct InferClassifierArgs {
  std::string model;
  std::string image;
  std::string classes;
  std::string vocab;
  std::string mode = "p";
  int beam = 10;
  bool json = false;
  RuntimeOptions rt;
};

int fail(const std::string& message) {
  std::fprintf(stderr, "anomnovic infer classifier: %s\n", message.c_str());
  return 1;
}

int infer_classifier(const InferClassifierArgs& a) {
  ClassifierOptions o;
  if (!parse_classifier_mode(a.mode, &o.mode)) {
    return fail("--mode: expected p, r or greedy, got '" + a.mode + "'");
  }
  if (a.beam < 1) return fail("--beam: expected >= 1, got " + std::to_string(a.beam));
  auto rt = resolve_runtime(a.rt);
  if (!rt) return fail(rt.error().message);
  auto image = read_rgb(a.image);
  if (!image) return fail(image.error().message);
  o.beam = a.beam;
  o.top_k = std::min(kMaxTopNouns, o.mode == ClassifierMode::kGreedy ? 1 : a.beam);
  o.max_crops = 1;
  o.pool = rt->pool.get();
  o.isa = rt->isa;
  o.placement = rt->placement;
  o.vocab_path = a.vocab;
  o.max_frame_width = image->width;
  o.max_frame_height = image->height;
  // The whole image, squashed (no dilation, no squaring): open_clip's eval transform.
  o.crop.dilation = 1.0f;
  o.crop.square = false;
  o.crop.border = CropBorder::kClip;
  if (!a.classes.empty()) {
    auto list = load_class_list(a.classes);
    if (!list) return fail(list.error().message);
    o.classes = std::move(*list);
  }
  auto c = Classifier::configure(a.model, o);
  if (!c) return fail(c.error().message);
  Box whole;
  whole.w = static_cast<float>(image->width);
  whole.h = static_cast<float>(image->height);
  const ImageView view{image->width, image->height, PixelFormat::kRgb8,
                       static_cast<std::size_t>(image->width) * 3, image->pixels.data()};
  CropClass r;
  if ((*c)->classify(view, &whole, 1, &r) != 1) return fail(a.image + ": classification failed");
  if (a.json) {
    nlohmann::ordered_json j;
    j["model"] = a.model;
    j["image"] = a.image;
    j["prompted"] = (*c)->prompted();
    j["mode"] = a.mode;
    j["beam"] = o.mode == ClassifierMode::kGreedy ? 1 : a.beam;
    j["results"] = nlohmann::ordered_json::array();
    for (int i = 0; i < r.count; ++i) {
      const NounResult& n = r.top[static_cast<std::size_t>(i)];
      j["results"].push_back({{"noun", n.noun},
                              {"index", n.index},
                              {"prob", static_cast<double>(n.prob)},
                              {"score", static_cast<double>(n.score)}});
    }
    std::printf("%s\n", j.dump().c_str());
  } else {
    std::printf("%-5s %-32s %-14s %s\n", "rank", "noun", "prob", "score");
    for (int i = 0; i < r.count; ++i) {
      const NounResult& n = r.top[static_cast<std::size_t>(i)];
      std::printf("%-5d %-32s %-14.6e %.6f\n", i + 1, n.noun, static_cast<double>(n.prob),
                  static_cast<double>(n.score));
    }
  }
  return 0;
}

}  // namespace

void add_infer_classifier_command(CLI::App* infer, int* exit_code) {
  auto args = std::make_shared<InferClassifierArgs>();
  CLI::App* cmd = infer->add_subcommand(
      "classifier",
      "NOVIC classifier: the whole image as one crop -> top nouns with probabilities");
  cmd->add_option("--model", args->model,
                  "Classifier model directory (decoder directory + tower/, docs/novic.md)")
      ->required();
  cmd->add_option("--image", args->image, "Input image (PNG, JPEG, ...)")->required();
  cmd->add_option("--classes", args->classes,
                  "Prompted mode: class names, one per line (default: the model's noun list)");
  cmd->add_option("--vocab", args->vocab,
                  "CLIP BPE merges file for --classes (default: the model's tokenizer, "
                  "config.json \"tokenizer\", else DIR/bpe_simple_vocab_16e6.txt.gz)");
  cmd->add_option("--mode", args->mode, "p (default), r or greedy");
  cmd->add_option("--beam", args->beam, "Beam width K (default 10; greedy uses 1)");
  cmd->add_flag("--json", args->json, "Print the results as JSON on stdout");
  add_runtime_options(cmd, &args->rt);
  cmd->callback([args, exit_code] { *exit_code = infer_classifier(*args); });
}

}  // namespace anomnovic::component
