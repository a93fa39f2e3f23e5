// infer_tower.cpp: `anomnovic infer tower --model DIR --image FILE [--image FILE ...]
// --out emb.npy [--json]`: the CLIP image tower (runtime/clip_tower.hpp) on whole images.
//
// Preprocessing is open_clip's squash eval transform (models.md §1.8, the DFN5B mode): each image
// is resized to image_size x image_size with PIL's bicubic filter, replicated exactly by the
// Cropper (a crop of the whole frame: dilation 1, no squaring, clip border), then normalised with
// the config's mean / std. Output: float32 [N, embed_dim] of L2-normalised embeddings.
#include <algorithm>
#include <cstdio>
#include <nlohmann/json.hpp>

#include "anomnovic/component/cli.hpp"
#include "anomnovic/component/crops.hpp"
#include "anomnovic/component/image_io.hpp"
#include "anomnovic/runtime/clip_tower.hpp"
#include "anomnovic/runtime/npy.hpp"

namespace anomnovic::component {
namespace {

struct InferTowerArgs {
  std::string model;
  std::vector<std::string> images;
  std::string out;
  bool json = false;
  RuntimeOptions rt;
};

int fail(const std::string& message) {
  std::fprintf(stderr, "anomnovic infer tower: %s\n", message.c_str());
  return 1;
}

int infer_tower(const InferTowerArgs& a) {
  auto rt = resolve_runtime(a.rt);
  if (!rt) {
    std::fprintf(stderr, "anomnovic infer tower: %s\n", rt.error().message.c_str());
    return 2;
  }
  std::vector<RgbImage> images;
  int max_w = 1, max_h = 1;
  for (const std::string& path : a.images) {
    auto image = read_rgb(path);
    if (!image) return fail(image.error().message);
    max_w = std::max(max_w, image->width);
    max_h = std::max(max_h, image->height);
    images.push_back(std::move(*image));
  }
  const int n = static_cast<int>(images.size());
  runtime::ClipTowerOptions to;
  to.isa = rt->isa;
  to.placement = rt->placement;
  to.max_batch = n;
  auto model = runtime::ClipTower::load(a.model, *rt->pool, to);
  if (!model) return fail(model.error().message);
  runtime::ClipTower& tower = **model;
  const runtime::ClipTowerConfig& c = tower.config();

  CropConfig cc;
  cc.dilation = 1.0f;
  cc.square = false;
  cc.border = CropBorder::kClip;
  cc.mean = c.input_mean;
  cc.std = c.input_std;
  cc.max_frame_width = max_w;
  cc.max_frame_height = max_h;
  auto cropper = Cropper::configure(cc, 1, c.image_size);
  if (!cropper) return fail(cropper.error().message);
  for (int i = 0; i < n; ++i) {
    const RgbImage& im = images[static_cast<std::size_t>(i)];
    Box whole;
    whole.w = static_cast<float>(im.width);
    whole.h = static_cast<float>(im.height);
    float* dst = tower.input() + tower.input_floats_per_item() * static_cast<std::size_t>(i);
    if (cropper->run(im.pixels.data(), im.width, im.height, &whole, 1, dst) != 1) {
      return fail(a.images[static_cast<std::size_t>(i)] + ": preprocessing failed");
    }
  }
  tower.run(n);
  const std::int64_t shape[2] = {n, c.embed_dim};
  if (auto r = runtime::write_npy_f32(a.out, shape, tower.output()); !r) {
    return fail(r.error().message);
  }
  if (a.json) {
    nlohmann::ordered_json j;
    j["model"] = a.model;
    j["embed_dim"] = c.embed_dim;
    j["isa"] = kernels::to_string(rt->isa);
    j["out"] = a.out;
    j["images"] = nlohmann::json::array();
    for (int i = 0; i < n; ++i) {
      const float* e = tower.output() + static_cast<std::size_t>(c.embed_dim) * i;
      j["images"].push_back({{"file", a.images[static_cast<std::size_t>(i)]},
                             {"embedding", std::vector<float>(e, e + c.embed_dim)}});
    }
    std::printf("%s\n", j.dump().c_str());
  }
  std::fprintf(stderr, "wrote %s: float32 [%d, %d] (isa %s, %d threads)\n", a.out.c_str(), n,
               c.embed_dim, kernels::to_string(rt->isa), rt->pool->size());
  return 0;
}

}  // namespace

void add_infer_tower_command(CLI::App* infer, int* exit_code) {
  auto args = std::make_shared<InferTowerArgs>();
  CLI::App* tower = infer->add_subcommand(
      "tower",
      "CLIP image tower: image(s) -> L2-normalised embeddings, float32 [N, embed_dim] .npy");
  tower->add_option("--model", args->model, "Model directory (config.json + visual.safetensors)")
      ->required();
  tower->add_option("--image", args->images, "Input image(s) (PNG, JPEG, ...); repeatable")
      ->required();
  tower->add_option("--out", args->out, "Output .npy file")->required();
  tower->add_flag("--json", args->json, "Also print the embeddings as JSON on stdout");
  add_runtime_options(tower, &args->rt);
  tower->callback([args, exit_code] { *exit_code = infer_tower(*args); });
}

}  // namespace anomnovic::component
