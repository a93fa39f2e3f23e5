// mae_train.hpp: training the workspace MAE (AnomNOVIC §3.3) with libtorch: the loss, the
// learning-rate and mask-ratio schedules, and the resumable training loop behind
// `anomnovic-train mae` (docs/training.md).
#pragma once

#include <torch/torch.h>

#include <cstdint>
#include <string>
#include <vector>

#include "anomnovic/runtime/status.hpp"
#include "anomnovic/training/augment.hpp"
#include "anomnovic/training/torch_mae.hpp"

namespace anomnovic::training {

struct LossWeights {
  double w_r = 10.0;  // L = w_r L_r + w_t L_t + L_a
  double w_t = 2.0;
  double recon_anomaly = 6.0;      // L_r: anomalous table pixels count this many times
  double anomaly_positive = 11.0;  // L_a: BCE weight of anomalous pixels
};

struct LossTerms {
  torch::Tensor total, recon, table, anomaly;  // scalars
};

// out: [B, 5, S, S] (RGB reconstruction in normalised space, table logit, anomaly logit);
// target_rgb: [B, 3, S, S] normalised; table, anomaly: [B, 1, S, S] in {0, 1}. Means are over
// all pixels of the image (not only masked patches):
//   L_r = mean_{b,c,y,x} table * (1 + (recon_anomaly - 1) * anomaly) * (rgb - target)^2
//   L_t = mean BCE(sigmoid(table logit), table)
//   L_a = mean (1 + (anomaly_positive - 1) * anomaly) * BCE(sigmoid(anomaly logit), anomaly)
LossTerms mae_loss(const torch::Tensor& out, const torch::Tensor& target_rgb,
                   const torch::Tensor& table, const torch::Tensor& anomaly,
                   const LossWeights& w = {});

struct Schedule {
  double base_lr = 6e-4;  // per 256 images (MAE: lr = blr * batch / 256)
  double min_lr = 0.0;
  int epochs = 100;
  int warmup_epochs = 5;
  double mask_ratio_max = 0.3;           // mask ratio ~ U(0, max) per batch ...
  double unmasked_final_fraction = 0.2;  // ... and 0 for the last 20 % of the epochs
};

// MAE's util/lr_sched.adjust_learning_rate at fractional epoch `epoch` (step / steps_per_epoch
// added): linear warm-up from 0, then half-cosine decay to min_lr at `epochs`.
double learning_rate(const Schedule& s, int batch, double epoch);
// The mask ratio of a batch in (integer) epoch `epoch`, given u ~ U(0, 1).
double mask_ratio(const Schedule& s, int epoch, double u);
// First epoch trained without masking: epochs - round(epochs * unmasked_final_fraction).
int first_unmasked_epoch(const Schedule& s);

struct MaeTrainConfig {
  MaeConfig model;
  Schedule schedule;
  LossWeights loss;
  AugmentConfig augment;                // augment.out_size is set to model.image_size
  std::vector<std::string> train_dirs;  // anomnovic-train workspace --split train outputs
  std::string data_dir = "data";        // the object pool (objects.json, split "train")
  std::string out_dir;
  int batch = 32;
  double weight_decay = 0.05;
  std::uint64_t seed = 1;
  int threads = 2;
  int cache_width = 320, cache_height = 240;  // images are resized once at load (area)
  int max_images = 0;                         // 0: every image of train_dirs
  long max_steps = 0;         // stop after this many optimiser steps in this run (0: no limit)
  double time_limit_min = 0;  // stop at an epoch end after this many minutes (0: no limit)
  bool resume = false;
  // A model directory (config.json + model.safetensors of the same architecture) whose weights
  // start a new run (fine-tuning) instead of the random initialisation; a resumed run's
  // checkpoint replaces them. Empty: random.
  std::string init_weights;
  // init_weights may have fewer encoder / decoder blocks than the model: the new blocks start
  // as the identity (load_mae_weights's grow).
  bool init_grow = false;
};

// Up to 8 samples as one PNG: rows input, target, table target, anomaly target (written to
// out_dir/samples.png at the start of training, to check the augmentation by eye).
runtime::Result write_sample_sheet(const std::vector<Sample>& samples, const std::string& path);

// Trains (or resumes from out_dir/checkpoint), writing per epoch: out_dir/checkpoint/
// (model.pt, optimizer.pt, state.json, atomically replaced), out_dir/model/ (config.json +
// model.safetensors, what the runtime loads) and a line of out_dir/train_log.jsonl. Progress
// (loss terms, lr, mask ratio, images/s, ETA) goes to stderr.
runtime::Result train_mae(const MaeTrainConfig& cfg);

// Images (RGB, resized to w x h with area averaging) and table masks (0/255) of a workspace
// train directory (images/NNNNNN.png, table_masks/NNNNNN.png). Errors name the file.
struct TrainImages {
  std::vector<cv::Mat> images, masks;
};
runtime::Expected<TrainImages> load_train_images(const std::vector<std::string>& dirs, int w, int h,
                                                 int max_images);

// A batch of samples -> (input normalised [B,3,S,S], target normalised, table [B,1,S,S],
// anomaly [B,1,S,S]) float32 tensors.
struct Batch {
  torch::Tensor input, target, table, anomaly;
};
Batch to_batch(const std::vector<Sample>& samples, const MaeConfig& m);

}  // namespace anomnovic::training
