// mae_train.cpp: see mae_train.hpp.
#include "anomnovic/training/mae_train.hpp"

#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <numeric>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "anomnovic/training/checkpoint.hpp"
#include "anomnovic/training/progress.hpp"

namespace anomnovic::training {

namespace fs = std::filesystem;
using runtime::Expected;
using runtime::make_error;
using runtime::Result;
using runtime::Status;

LossTerms mae_loss(const torch::Tensor& out, const torch::Tensor& target_rgb,
                   const torch::Tensor& table, const torch::Tensor& anomaly, const LossWeights& w) {
  TORCH_CHECK(out.dim() == 4 && out.size(1) == 5, "mae_loss: out must be [B, 5, S, S], got ",
              out.sizes());
  const torch::Tensor rgb = out.slice(1, 0, 3);
  const torch::Tensor table_logit = out.slice(1, 3, 4);
  const torch::Tensor anomaly_logit = out.slice(1, 4, 5);
  LossTerms t;
  const torch::Tensor wr = table * (1.0 + (w.recon_anomaly - 1.0) * anomaly);  // [B,1,S,S]
  t.recon = (wr * (rgb - target_rgb).square()).mean();
  t.table = torch::binary_cross_entropy_with_logits(table_logit, table);
  const torch::Tensor wa = 1.0 + (w.anomaly_positive - 1.0) * anomaly;
  t.anomaly = torch::binary_cross_entropy_with_logits(anomaly_logit, anomaly, wa);
  t.total = w.w_r * t.recon + w.w_t * t.table + t.anomaly;
  return t;
}

double learning_rate(const Schedule& s, int batch, double epoch) {
  const double lr = s.base_lr * batch / 256.0;
  if (epoch < s.warmup_epochs) return lr * epoch / s.warmup_epochs;
  const double span = std::max(1, s.epochs - s.warmup_epochs);
  return s.min_lr +
         (lr - s.min_lr) * 0.5 * (1.0 + std::cos(M_PI * (epoch - s.warmup_epochs) / span));
}

int first_unmasked_epoch(const Schedule& s) {
  return s.epochs - static_cast<int>(std::lround(s.epochs * s.unmasked_final_fraction));
}

double mask_ratio(const Schedule& s, int epoch, double u) {
  if (epoch >= first_unmasked_epoch(s)) return 0.0;
  return u * s.mask_ratio_max;
}

Expected<TrainImages> load_train_images(const std::vector<std::string>& dirs, int w, int h,
                                        int max_images) {
  TrainImages out;
  for (const auto& dir : dirs) {
    const fs::path img_dir = fs::path(dir) / "images", mask_dir = fs::path(dir) / "table_masks";
    std::error_code ec;
    if (!fs::is_directory(img_dir, ec) || !fs::is_directory(mask_dir, ec)) {
      return make_error(Status::kNotFound, dir +
                                               ": expected images/ and table_masks/ (an "
                                               "`anomnovic-train workspace --split train` output)");
    }
    std::vector<fs::path> files;
    for (const auto& e : fs::directory_iterator(img_dir)) {
      if (e.is_regular_file() && e.path().extension() == ".png") files.push_back(e.path());
    }
    std::sort(files.begin(), files.end());
    if (files.empty()) return make_error(Status::kNotFound, img_dir.string() + ": no .png images");
    for (const auto& f : files) {
      if (max_images > 0 && static_cast<int>(out.images.size()) >= max_images) break;
      cv::Mat img = cv::imread(f.string(), cv::IMREAD_COLOR);
      if (img.empty()) return make_error(Status::kIoError, f.string() + ": cannot read image");
      const fs::path mf = mask_dir / f.filename();
      cv::Mat mask = cv::imread(mf.string(), cv::IMREAD_GRAYSCALE);
      if (mask.empty()) {
        return make_error(Status::kIoError, mf.string() + ": cannot read table mask");
      }
      if (mask.size() != img.size()) {
        return make_error(Status::kShapeMismatch,
                          mf.string() + ": mask is " + std::to_string(mask.cols) + "x" +
                              std::to_string(mask.rows) + ", image is " + std::to_string(img.cols) +
                              "x" + std::to_string(img.rows));
      }
      cv::cvtColor(img, img, cv::COLOR_BGR2RGB);
      cv::resize(img, img, cv::Size(w, h), 0, 0, cv::INTER_AREA);
      cv::resize(mask, mask, cv::Size(w, h), 0, 0, cv::INTER_AREA);
      cv::threshold(mask, mask, 127, 255, cv::THRESH_BINARY);
      out.images.push_back(img);
      out.masks.push_back(mask);
    }
  }
  return out;
}

Batch to_batch(const std::vector<Sample>& samples, const MaeConfig& m) {
  const int64_t b = static_cast<int64_t>(samples.size()), s = m.image_size;
  Batch out;
  auto opts = torch::TensorOptions().dtype(torch::kFloat);
  out.input = torch::empty({b, 3, s, s}, opts);
  out.target = torch::empty({b, 3, s, s}, opts);
  out.table = torch::empty({b, 1, s, s}, opts);
  out.anomaly = torch::empty({b, 1, s, s}, opts);
  float* in = out.input.data_ptr<float>();
  float* tg = out.target.data_ptr<float>();
  float* tb = out.table.data_ptr<float>();
  float* an = out.anomaly.data_ptr<float>();
  const int64_t plane = s * s;
  for (int64_t i = 0; i < b; ++i) {
    const Sample& smp = samples[static_cast<std::size_t>(i)];
    CV_Assert(smp.input.rows == s && smp.input.cols == s);
    for (int y = 0; y < s; ++y) {
      const auto* pi = smp.input.ptr<cv::Vec3b>(y);
      const auto* pt = smp.target.ptr<cv::Vec3b>(y);
      const auto* pm = smp.table.ptr<std::uint8_t>(y);
      const auto* pa = smp.anomaly.ptr<std::uint8_t>(y);
      for (int x = 0; x < s; ++x) {
        const int64_t o = y * s + x;
        for (int c = 0; c < 3; ++c) {
          in[(i * 3 + c) * plane + o] = (pi[x][c] / 255.0f - m.input_mean[c]) / m.input_std[c];
          tg[(i * 3 + c) * plane + o] = (pt[x][c] / 255.0f - m.input_mean[c]) / m.input_std[c];
        }
        tb[i * plane + o] = pm[x] ? 1.0f : 0.0f;
        an[i * plane + o] = pa[x] ? 1.0f : 0.0f;
      }
    }
  }
  return out;
}

namespace {

nlohmann::json model_json(const MaeConfig& m) {
  return {{"image_size", m.image_size}, {"patch_size", m.patch_size}, {"enc_width", m.enc_width},
          {"enc_depth", m.enc_depth},   {"enc_heads", m.enc_heads},   {"dec_width", m.dec_width},
          {"dec_depth", m.dec_depth},   {"dec_heads", m.dec_heads},   {"mlp_ratio", m.mlp_ratio}};
}

struct State {
  int epochs_done = 0;
  long steps = 0;
  double train_seconds = 0;
  // [{"from_epoch": e, "epochs": total}, ...]: the schedule each run used, from its first epoch.
  nlohmann::json schedule_history = nlohmann::json::array();
};

Result save_checkpoint(TorchMae& model, torch::optim::Optimizer& opt, const State& st,
                       const MaeTrainConfig& cfg) {
  const nlohmann::json j = {{"epochs_done", st.epochs_done},
                            {"steps", st.steps},
                            {"train_seconds", st.train_seconds},
                            {"seed", cfg.seed},
                            {"batch", cfg.batch},
                            {"epochs", cfg.schedule.epochs},
                            {"schedule_history", st.schedule_history},
                            {"model", model_json(cfg.model)}};
  return write_checkpoint_dir(cfg.out_dir, j, [&](const fs::path& dir) {
    torch::serialize::OutputArchive ma;
    model.save(ma);
    ma.save_to((dir / "model.pt").string());
    torch::serialize::OutputArchive oa;
    opt.save(oa);
    oa.save_to((dir / "optimizer.pt").string());
  });
}

Expected<State> load_checkpoint(TorchMae& model, torch::optim::Optimizer& opt,
                                const MaeTrainConfig& cfg) {
  auto loaded = read_checkpoint_state(
      cfg.out_dir, {{"model", model_json(cfg.model)}, {"seed", cfg.seed}, {"batch", cfg.batch}});
  if (!loaded) return loaded.error();
  const nlohmann::json& j = loaded.value();
  // --epochs may change on resume (e.g. to fit a time budget): the schedule of the remaining
  // epochs is computed for the new total; state.json keeps the history.
  if (j.value("epochs", 0) != cfg.schedule.epochs) {
    std::fprintf(stderr,
                 "note: checkpoint was trained for a %d-epoch schedule; continuing with %d\n",
                 j.value("epochs", 0), cfg.schedule.epochs);
  }
  const fs::path dir = fs::path(cfg.out_dir) / "checkpoint";
  try {
    torch::serialize::InputArchive ma;
    ma.load_from((dir / "model.pt").string());
    model.load(ma);
    torch::serialize::InputArchive oa;
    oa.load_from((dir / "optimizer.pt").string());
    opt.load(oa);
  } catch (const std::exception& e) {
    return make_error(Status::kParseError, dir.string() + ": cannot load checkpoint: " + e.what());
  }
  State st;
  st.epochs_done = j.value("epochs_done", 0);
  st.steps = j.value("steps", 0L);
  st.train_seconds = j.value("train_seconds", 0.0);
  st.schedule_history = j.value("schedule_history", nlohmann::json::array());
  return st;
}

}  // namespace

Result write_sample_sheet(const std::vector<Sample>& samples, const std::string& path) {
  const int n = std::min<int>(8, static_cast<int>(samples.size()));
  if (n == 0) return {};
  const int s = samples[0].input.rows;
  cv::Mat sheet(4 * s, n * s, CV_8UC3, cv::Scalar::all(0));
  for (int i = 0; i < n; ++i) {
    const Sample& smp = samples[static_cast<std::size_t>(i)];
    cv::Mat t3, a3;
    cv::cvtColor(smp.table, t3, cv::COLOR_GRAY2RGB);
    cv::cvtColor(smp.anomaly, a3, cv::COLOR_GRAY2RGB);
    smp.input.copyTo(sheet(cv::Rect(i * s, 0, s, s)));
    smp.target.copyTo(sheet(cv::Rect(i * s, s, s, s)));
    t3.copyTo(sheet(cv::Rect(i * s, 2 * s, s, s)));
    a3.copyTo(sheet(cv::Rect(i * s, 3 * s, s, s)));
  }
  cv::cvtColor(sheet, sheet, cv::COLOR_RGB2BGR);
  if (!cv::imwrite(path, sheet)) return make_error(Status::kIoError, path + ": cannot write");
  return {};
}

Result train_mae(const MaeTrainConfig& cfg_in) {
  MaeTrainConfig cfg = cfg_in;
  cfg.augment.out_size = cfg.model.image_size;
  if (auto msg = validate(cfg.augment); !msg.empty()) {
    return make_error(Status::kInvalidArgument, msg);
  }
  if (cfg.batch < 1 || cfg.schedule.epochs < 1 || cfg.schedule.warmup_epochs < 0) {
    return make_error(Status::kInvalidArgument, "train: batch and epochs must be >= 1");
  }
  if (cfg.train_dirs.empty()) {
    return make_error(Status::kInvalidArgument, "train: no --train directory given");
  }
  torch::set_num_threads(cfg.threads);
  torch::AutoGradMode grad_on(true);  // also when the caller holds a NoGradGuard

  std::fprintf(stderr, "loading train images ...\n");
  auto imgs = load_train_images(cfg.train_dirs, cfg.cache_width, cfg.cache_height, cfg.max_images);
  if (!imgs) return imgs.error();
  auto pool = load_object_pool(cfg.data_dir, "train");
  if (!pool) return pool.error();
  const int n_images = static_cast<int>(imgs.value().images.size());
  const int steps_per_epoch = std::max(1, n_images / cfg.batch);
  std::fprintf(stderr, "%d train images (%dx%d), %zu pasting objects, %d steps per epoch\n",
               n_images, cfg.cache_width, cfg.cache_height, pool.value().size(), steps_per_epoch);

  auto model = std::make_shared<TorchMae>(cfg.model, cfg.seed, MaeInit::kMae);
  if (!cfg.init_weights.empty()) {
    if (auto r = load_mae_weights(*model, cfg.init_weights, cfg.init_grow); !r) {
      return make_error(r.error().code, "--init-weights: " + r.error().message);
    }
    std::fprintf(stderr, "weights from %s%s\n", cfg.init_weights.c_str(),
                 cfg.init_grow ? " (new blocks start as the identity)" : "");
  }
  model->train();
  // MAE's optim_factory.add_weight_decay: no decay for biases and 1-D tensors (norms).
  std::vector<torch::Tensor> decay, no_decay;
  for (const auto& p : model->named_parameters()) {
    if (!p.value().requires_grad()) continue;
    const std::string& name = p.key();
    const bool is_bias = name.size() >= 5 && name.compare(name.size() - 5, 5, ".bias") == 0;
    (p.value().dim() <= 1 || is_bias ? no_decay : decay).push_back(p.value());
  }
  std::vector<torch::optim::OptimizerParamGroup> groups;
  groups.emplace_back(
      decay,
      std::make_unique<torch::optim::AdamWOptions>(
          torch::optim::AdamWOptions(0.0).betas({0.9, 0.95}).weight_decay(cfg.weight_decay)));
  groups.emplace_back(no_decay,
                      std::make_unique<torch::optim::AdamWOptions>(
                          torch::optim::AdamWOptions(0.0).betas({0.9, 0.95}).weight_decay(0.0)));
  torch::optim::AdamW opt(std::move(groups));

  std::error_code ec;
  fs::create_directories(cfg.out_dir, ec);
  if (ec) return make_error(Status::kIoError, cfg.out_dir + ": " + ec.message());
  State st;
  if (cfg.resume) {
    auto loaded = load_checkpoint(*model, opt, cfg);
    if (!loaded) return loaded.error();
    st = loaded.value();
    std::fprintf(stderr, "resumed from %s/checkpoint: %d epochs done, %ld steps\n",
                 cfg.out_dir.c_str(), st.epochs_done, st.steps);
  }
  if (st.schedule_history.empty() ||
      st.schedule_history.back().value("epochs", 0) != cfg.schedule.epochs) {
    st.schedule_history.push_back({{"from_epoch", st.epochs_done + 1},
                                   {"epochs", cfg.schedule.epochs},
                                   {"warmup_epochs", cfg.schedule.warmup_epochs},
                                   {"base_lr", cfg.schedule.base_lr}});
  }
  if (st.epochs_done >= cfg.schedule.epochs) {
    std::fprintf(stderr, "already trained %d of %d epochs\n", st.epochs_done, cfg.schedule.epochs);
    return export_mae(*model, cfg.model, (fs::path(cfg.out_dir) / "model").string());
  }

  // A fixed validation batch (first images, fixed augmentation, no masking).
  std::vector<Sample> val_samples;
  {
    std::mt19937_64 vr(mix(cfg.seed, 0xA11));
    for (int i = 0; i < std::min(cfg.batch, n_images); ++i) {
      val_samples.push_back(make_sample(imgs.value().images[i], imgs.value().masks[i], pool.value(),
                                        cfg.augment, vr));
    }
  }
  const Batch val = to_batch(val_samples, cfg.model);
  if (auto r = write_sample_sheet(val_samples, (fs::path(cfg.out_dir) / "samples.png").string());
      !r) {
    return r;
  }

  const bool tty = isatty(fileno(stderr));
  const auto run_start = std::chrono::steady_clock::now();
  long run_steps = 0;
  std::ofstream log((fs::path(cfg.out_dir) / "train_log.jsonl").string(), std::ios::app);
  for (int epoch = st.epochs_done; epoch < cfg.schedule.epochs; ++epoch) {
    const auto epoch_start = std::chrono::steady_clock::now();
    std::mt19937_64 rng(mix(cfg.seed, static_cast<std::uint64_t>(epoch) + 1));
    at::Generator mask_gen = at::detail::createCPUGenerator(mix(cfg.seed, 1000003 + epoch));
    std::vector<int> order(static_cast<std::size_t>(n_images));
    std::iota(order.begin(), order.end(), 0);
    std::shuffle(order.begin(), order.end(), rng);
    double sum[4] = {0, 0, 0, 0};
    auto last_print = std::chrono::steady_clock::now() - std::chrono::seconds(100);
    for (int step = 0; step < steps_per_epoch; ++step) {
      std::vector<Sample> samples;
      samples.reserve(static_cast<std::size_t>(cfg.batch));
      for (int k = 0; k < cfg.batch; ++k) {
        const int idx = order[static_cast<std::size_t>(step * cfg.batch + k)];
        samples.push_back(make_sample(imgs.value().images[idx], imgs.value().masks[idx],
                                      pool.value(), cfg.augment, rng));
      }
      const Batch b = to_batch(samples, cfg.model);
      const double ratio =
          mask_ratio(cfg.schedule, epoch, std::uniform_real_distribution<double>(0, 1)(rng));
      const double lr = learning_rate(cfg.schedule, cfg.batch,
                                      epoch + static_cast<double>(step) / steps_per_epoch);
      for (auto& g : opt.param_groups())
        static_cast<torch::optim::AdamWOptions&>(g.options()).lr(lr);
      opt.zero_grad();
      const torch::Tensor out = model->forward_masked(b.input, ratio, mask_gen);
      LossTerms l = mae_loss(out, b.target, b.table, b.anomaly, cfg.loss);
      l.total.backward();
      opt.step();
      ++st.steps;
      ++run_steps;
      sum[0] += l.total.item<double>();
      sum[1] += l.recon.item<double>();
      sum[2] += l.table.item<double>();
      sum[3] += l.anomaly.item<double>();
      const auto now = std::chrono::steady_clock::now();
      const double run_s = std::chrono::duration<double>(now - run_start).count();
      const double rate = run_steps * cfg.batch / std::max(1e-9, run_s);
      const long left = static_cast<long>(cfg.schedule.epochs - epoch - 1) * steps_per_epoch +
                        (steps_per_epoch - step - 1);
      if (tty || now - last_print > std::chrono::seconds(15) || step + 1 == steps_per_epoch) {
        last_print = now;
        const int n = step + 1;
        std::fprintf(stderr,
                     "%s[epoch %d/%d] step %d/%d loss %.4f (r %.4f t %.4f a %.4f) lr %.2e mask "
                     "%.2f | %.1f img/s | ETA %s%s",
                     tty ? "\r" : "", epoch + 1, cfg.schedule.epochs, n, steps_per_epoch,
                     sum[0] / n, sum[1] / n, sum[2] / n, sum[3] / n, lr, ratio, rate,
                     fmt_duration(left * cfg.batch / std::max(rate, 1e-9)).c_str(),
                     tty ? "   " : "\n");
      }
      if (cfg.max_steps > 0 && run_steps >= cfg.max_steps) break;
    }
    const double epoch_s =
        std::chrono::duration<double>(std::chrono::steady_clock::now() - epoch_start).count();
    st.train_seconds += epoch_s;
    const bool partial =
        cfg.max_steps > 0 && run_steps >= cfg.max_steps && run_steps % steps_per_epoch != 0;
    double val_loss[4];
    {
      torch::NoGradGuard ng;
      model->eval();
      LossTerms v =
          mae_loss(model->forward(val.input), val.target, val.table, val.anomaly, cfg.loss);
      model->train();
      val_loss[0] = v.total.item<double>();
      val_loss[1] = v.recon.item<double>();
      val_loss[2] = v.table.item<double>();
      val_loss[3] = v.anomaly.item<double>();
    }
    if (tty) std::fputc('\n', stderr);
    std::fprintf(stderr, "  epoch %d: val loss %.4f (r %.4f t %.4f a %.4f), %.0f s\n", epoch + 1,
                 val_loss[0], val_loss[1], val_loss[2], val_loss[3], epoch_s);
    if (partial) break;  // a step-limited smoke run: no checkpoint of a partial epoch
    st.epochs_done = epoch + 1;
    const int n = steps_per_epoch;
    log << nlohmann::json({{"epoch", epoch + 1},
                           {"steps", st.steps},
                           {"loss", sum[0] / n},
                           {"recon", sum[1] / n},
                           {"table", sum[2] / n},
                           {"anomaly", sum[3] / n},
                           {"val_loss", val_loss[0]},
                           {"val_recon", val_loss[1]},
                           {"val_table", val_loss[2]},
                           {"val_anomaly", val_loss[3]},
                           {"seconds", epoch_s}})
               .dump()
        << "\n"
        << std::flush;
    if (auto r = save_checkpoint(*model, opt, st, cfg); !r) return r;
    if (auto r = export_mae(*model, cfg.model, (fs::path(cfg.out_dir) / "model").string()); !r) {
      return r;
    }
    const double run_min =
        std::chrono::duration<double>(std::chrono::steady_clock::now() - run_start).count() / 60;
    if (cfg.time_limit_min > 0 && run_min >= cfg.time_limit_min) {
      std::fprintf(stderr, "time limit reached after %d epochs; resume with --resume\n",
                   st.epochs_done);
      break;
    }
    if (cfg.max_steps > 0 && run_steps >= cfg.max_steps) break;
  }
  return export_mae(*model, cfg.model, (fs::path(cfg.out_dir) / "model").string());
}

}  // namespace anomnovic::training
