// classifier_command.cpp: `anomnovic-train classifier` and `anomnovic-train classifier-eval`
// (docs/training.md "Classifier").
#include <CLI/CLI.hpp>
#include <cstdio>
#include <string>

#include "anomnovic/training/classifier_train.hpp"
#include "anomnovic/training/commands.hpp"

namespace anomnovic::training {

int classifier_main(int argc, char** argv) {
  CLI::App app{"Train the demo NOVIC classifier (tower + decoder) on augmented object crops",
               "classifier"};
  ClassifierTrainConfig c;
  app.add_option("--data", c.data_dir, "data directory of tools/fetch_data.sh (objects/)")
      ->capture_default_str();
  app.add_option("--out", c.out_dir, "output directory (checkpoint/, model/, train_log.jsonl)")
      ->required();
  app.add_option("--nouns", c.nouns_file,
                 "guide noun list, one per line (tools/make_noun_list.py); the object names are "
                 "always included");
  app.add_option("--image-size", c.image_size)->capture_default_str();
  app.add_option("--patch-size", c.patch_size)->capture_default_str();
  app.add_option("--width", c.width, "tower width")->capture_default_str();
  app.add_option("--layers", c.layers, "tower layers")->capture_default_str();
  app.add_option("--head-width", c.head_width, "tower head width (32, 64, 80)")
      ->capture_default_str();
  app.add_option("--embed-dim", c.embed_dim, "tower embedding = decoder input width")
      ->capture_default_str();
  app.add_option("--dec-hidden", c.dec_hidden)->capture_default_str();
  app.add_option("--dec-heads", c.dec_heads)->capture_default_str();
  app.add_option("--dec-layers", c.dec_layers)->capture_default_str();
  app.add_option("--dec-feedfwd", c.dec_feedfwd)->capture_default_str();
  app.add_option("--prefix-len", c.prefix_len, "P prefix vectors")->capture_default_str();
  app.add_option("--bpe-merges", c.bpe_merges, "most BPE merges to learn")->capture_default_str();
  app.add_option("--max-tokens", c.max_tokens, "longest guide noun in BPE tokens")
      ->capture_default_str();
  app.add_option("--epochs", c.epochs)->capture_default_str();
  app.add_option("--samples-per-epoch", c.samples_per_epoch, "augmented crops per epoch")
      ->capture_default_str();
  app.add_option("--batch", c.batch)->capture_default_str();
  app.add_option("--lr", c.lr)->capture_default_str();
  app.add_option("--weight-decay", c.weight_decay)->capture_default_str();
  app.add_option("--warmup-epochs", c.warmup_epochs)->capture_default_str();
  app.add_option("--seed", c.seed)->capture_default_str();
  app.add_option("--threads", c.threads, "libtorch intra-op threads")->capture_default_str();
  app.add_option("--max-steps", c.max_steps, "stop after N steps in this run (smoke tests)");
  app.add_option("--time-limit", c.time_limit_min,
                 "stop at the first epoch end after this many minutes (resume later)");
  app.add_flag("--resume", c.resume, "continue from OUT/checkpoint");
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e) == 0 ? 0 : 2;
  }
  if (auto r = train_classifier(c); !r) {
    std::fprintf(stderr, "anomnovic-train classifier: %s\n", r.error().message.c_str());
    return 1;
  }
  return 0;
}

int classifier_eval_main(int argc, char** argv) {
  CLI::App app{"Top-1 / top-5 of a trained classifier through the runtime Classifier",
               "classifier-eval"};
  ClassifierEvalConfig c;
  app.add_option("--model", c.model_dir, "classifier directory (OUT/model)")->required();
  app.add_option("--data", c.data_dir)->capture_default_str();
  app.add_option("--out", c.out_json, "JSON report");
  app.add_option("--beam", c.beam)->capture_default_str();
  app.add_option("--augment-per-image", c.augment_per_image,
                 "fresh augmentations per training image")
      ->capture_default_str();
  app.add_option("--seed", c.seed)->capture_default_str();
  app.add_option("--threads", c.threads)->capture_default_str();
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e) == 0 ? 0 : 2;
  }
  if (c.beam < 5) {
    std::fprintf(stderr, "anomnovic-train classifier-eval: --beam: expected >= 5, got %d\n",
                 c.beam);
    return 2;
  }
  if (auto r = eval_classifier(c); !r) {
    std::fprintf(stderr, "anomnovic-train classifier-eval: %s\n", r.error().message.c_str());
    return 1;
  }
  return 0;
}

}  // namespace anomnovic::training
