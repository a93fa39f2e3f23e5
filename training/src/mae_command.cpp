// mae_command.cpp: `anomnovic-train mae` (see docs/training.md).
#include <CLI/CLI.hpp>
#include <cstdio>
#include <string>

#include "anomnovic/training/commands.hpp"
#include "anomnovic/training/mae_train.hpp"

namespace anomnovic::training {

namespace {

// Named model sizes. Head widths must be 32, 64 or 80 (the runtime's attention kernels).
bool apply_preset(const std::string& name, MaeConfig& m) {
  if (name == "paper") {  // AnomNOVIC: ViT-B/16, encoder shortened to 6 layers, 8 decoder layers
    m.image_size = 224, m.patch_size = 16;
    m.enc_width = 768, m.enc_depth = 6, m.enc_heads = 12;
    m.dec_width = 512, m.dec_depth = 8, m.dec_heads = 16;
  } else if (name == "s") {  // the shipped workspace model (models/workspace-mae-s)
    m.image_size = 224, m.patch_size = 16;
    m.enc_width = 192, m.enc_depth = 4, m.enc_heads = 3;
    m.dec_width = 128, m.dec_depth = 2, m.dec_heads = 2;
  } else if (name == "m") {  // preset s with a 4-block, 256-wide decoder (4 heads of 64)
    m.image_size = 224, m.patch_size = 16;
    m.enc_width = 192, m.enc_depth = 4, m.enc_heads = 3;
    m.dec_width = 256, m.dec_depth = 4, m.dec_heads = 4;
  } else if (name == "tiny") {  // smoke tests
    m.image_size = 64, m.patch_size = 16;
    m.enc_width = 64, m.enc_depth = 1, m.enc_heads = 2;
    m.dec_width = 64, m.dec_depth = 1, m.dec_heads = 2;
  } else {
    return false;
  }
  return true;
}

}  // namespace

int mae_main(int argc, char** argv) {
  CLI::App app{"Train the workspace MAE with object pasting (AnomNOVIC section 3.3)", "mae"};
  MaeTrainConfig cfg;
  std::string preset = "s";
  std::string cache = "320x240";
  app.add_option("--train", cfg.train_dirs,
                 "workspace train directories (anomnovic-train workspace --split train)")
      ->required();
  app.add_option("--data", cfg.data_dir, "data directory of tools/fetch_data.sh (object pool)")
      ->capture_default_str();
  app.add_option("--out", cfg.out_dir, "output directory (checkpoint/, model/, train_log.jsonl)")
      ->required();
  app.add_option("--preset", preset,
                 "model size: s, m (s with a 4 x 256 decoder), paper (ViT-B/16 6+8), tiny")
      ->capture_default_str();
  app.add_option("--image-size", cfg.model.image_size, "override the preset's input size");
  app.add_option("--patch-size", cfg.model.patch_size, "override the preset's patch size");
  app.add_option("--enc-width", cfg.model.enc_width);
  app.add_option("--enc-depth", cfg.model.enc_depth);
  app.add_option("--enc-heads", cfg.model.enc_heads);
  app.add_option("--dec-width", cfg.model.dec_width);
  app.add_option("--dec-depth", cfg.model.dec_depth);
  app.add_option("--dec-heads", cfg.model.dec_heads);
  app.add_option("--epochs", cfg.schedule.epochs, "epochs (one pass over the train images)")
      ->capture_default_str();
  app.add_option("--warmup-epochs", cfg.schedule.warmup_epochs)->capture_default_str();
  app.add_option("--batch", cfg.batch)->capture_default_str();
  app.add_option("--blr", cfg.schedule.base_lr, "base learning rate per 256 images")
      ->capture_default_str();
  app.add_option("--weight-decay", cfg.weight_decay)->capture_default_str();
  app.add_option("--mask-ratio-max", cfg.schedule.mask_ratio_max)->capture_default_str();
  app.add_option("--seed", cfg.seed)->capture_default_str();
  app.add_option("--threads", cfg.threads, "libtorch intra-op threads")->capture_default_str();
  app.add_option("--cache-size", cache, "train images are resized once to WxH")
      ->capture_default_str();
  app.add_option("--max-images", cfg.max_images, "use only the first N images (0: all)");
  app.add_option("--max-steps", cfg.max_steps, "stop after N steps in this run (smoke tests)");
  app.add_option("--time-limit", cfg.time_limit_min,
                 "stop at the first epoch end after this many minutes (resume later)");
  app.add_option("--init-weights", cfg.init_weights,
                 "start from this model directory's weights (same architecture; fine-tuning)");
  app.add_flag("--init-grow", cfg.init_grow,
               "--init-weights may have fewer encoder / decoder blocks (--enc-depth, "
               "--dec-depth): the new ones are appended as the identity");
  app.add_option("--crop-area-min", cfg.augment.crop_area_min,
                 "random resized crop: smallest area fraction of the frame (a test-time window "
                 "ensemble at zoom z sees windows of about 1 / z^2 of the frame)")
      ->capture_default_str()
      ->check(CLI::Range(0.01, 1.0));
  app.add_option("--paste-size-max", cfg.augment.size_max,
                 "largest long side of a pasted object, in output (MAE input) pixels")
      ->capture_default_str()
      ->check(CLI::Range(1.0, 1024.0));
  app.add_option("--boundary-px", cfg.augment.boundary_px,
                 "anomaly target: a gap of about 2N px between touching pasted objects (0: the "
                 "paper's target)")
      ->capture_default_str();
  app.add_flag("--resume", cfg.resume, "continue from OUT/checkpoint");
  // Two passes: the preset first, then explicit size overrides on top.
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e) == 0 ? 0 : 2;
  }
  MaeConfig sized;
  if (!apply_preset(preset, sized)) {
    std::fprintf(stderr, "anomnovic-train mae: unknown --preset '%s' (s, m, paper, tiny)\n",
                 preset.c_str());
    return 2;
  }
  auto take = [&](const char* opt, int& field, int preset_value) {
    if (app.count(opt) == 0) field = preset_value;
  };
  take("--image-size", cfg.model.image_size, sized.image_size);
  take("--patch-size", cfg.model.patch_size, sized.patch_size);
  take("--enc-width", cfg.model.enc_width, sized.enc_width);
  take("--enc-depth", cfg.model.enc_depth, sized.enc_depth);
  take("--enc-heads", cfg.model.enc_heads, sized.enc_heads);
  take("--dec-width", cfg.model.dec_width, sized.dec_width);
  take("--dec-depth", cfg.model.dec_depth, sized.dec_depth);
  take("--dec-heads", cfg.model.dec_heads, sized.dec_heads);
  const MaeConfig& m = cfg.model;
  for (auto [name, width, heads] :
       {std::tuple<const char*, int, int>{"enc", m.enc_width, m.enc_heads},
        {"dec", m.dec_width, m.dec_heads}}) {
    if (heads < 1 || width % heads != 0 ||
        (width / heads != 32 && width / heads != 64 && width / heads != 80)) {
      std::fprintf(stderr,
                   "anomnovic-train mae: --%s-width %d / --%s-heads %d must give a head width "
                   "of 32, 64 or 80 (the runtime's attention kernels)\n",
                   name, width, name, heads);
      return 2;
    }
  }
  if (m.patch_size < 1 || m.image_size % m.patch_size != 0) {
    std::fprintf(stderr,
                 "anomnovic-train mae: --image-size %d is not a multiple of --patch-size %d\n",
                 m.image_size, m.patch_size);
    return 2;
  }
  if (std::sscanf(cache.c_str(), "%dx%d", &cfg.cache_width, &cfg.cache_height) != 2 ||
      cfg.cache_width < 16 || cfg.cache_height < 16) {
    std::fprintf(stderr, "anomnovic-train mae: --cache-size '%s': expected WxH, each >= 16\n",
                 cache.c_str());
    return 2;
  }
  auto r = train_mae(cfg);
  if (!r) {
    std::fprintf(stderr, "anomnovic-train mae: %s\n", r.error().message.c_str());
    return 1;
  }
  std::fprintf(stderr, "model written to %s/model\n", cfg.out_dir.c_str());
  return 0;
}

}  // namespace anomnovic::training
