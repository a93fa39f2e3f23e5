// mae_shifts.hpp: test-time window ensemble of the workspace MAE: sub-patch shifts (finer
// masks) and, optionally, a zoomed map covered by overlapping windows (larger objects).
//
// The MAE predicts every output channel patch by patch, so its table and anomaly masks are
// blocky at the 16-pixel patch scale and two objects that share a patch fuse into one mask
// component. Running it on k x k copies of the input, each shifted by (i, j) * patch / k pixels
// (i, j in [0, k)), and averaging the un-shifted outputs moves the mask edges to patch / k
// pixels. With zoom z > 1 the frame is squash-resized to an R x R map, R = round(S * z), and
// the MAE (S x S input) runs on n x n overlapping windows of it (n = ceil((R - S) / S) + 1,
// origins evenly spaced from 0 to R - S), each with the k x k shifts: objects cover z times more
// patches. All copies run as one batch (batch()).
//
//   auto m = load_mae_with_shifts(dir, pool, options, 2, 1.41);  // model sized for the batch
//   m->shifts.run(*m->model, normalized_chw_RxR);      // per frame: no alloc/lock/throw
//   loc.run(m->shifts.output(), normalized_chw_RxR, w, h, boxes);  // Localizer of map_size() R
//
// Copy with window origin (ox, oy) (a window origin minus the shift (i, j) * step) is
// J(x, y) = I(clamp(ox + x), clamp(oy + y)) (edge pixels replicated outside the map), so its
// output at (x, y) belongs to map pixel (ox + x, oy + y). The ensemble output at a map pixel
// averages, over the copies that cover it: the RGB reconstruction directly, and the table and
// anomaly channels as probabilities (sigmoid), written back as logits (clamped to +-16) so that
// output() reads like a single MAE output. k = 1 with z = 1 is the plain MAE (output() is the
// model's own output).
#pragma once

#include <memory>
#include <string>
#include <vector>

#include "anomnovic/runtime/mae.hpp"
#include "anomnovic/runtime/status.hpp"

namespace anomnovic::component {

class MaeShifts {
 public:
  // per_axis k: a divisor of patch_size; zoom in [1, 4]. The model must be loaded with
  // max_batch >= batch().
  static runtime::Expected<MaeShifts> configure(const runtime::MaeConfig& config, int per_axis,
                                                double zoom = 1.0);

  int per_axis() const noexcept { return k_; }
  int map_size() const noexcept { return r_; }
  int batch() const noexcept { return static_cast<int>(origins_.size()); }  // MAE batch of run()

  // in: [3][R][R] normalised map (a separate buffer, or model.input() when R = S). Fills
  // model.input() with the copies, runs the model at batch() and averages into output(). No heap
  // allocation, lock or throw.
  void run(runtime::MaeModel& model, const float* in) noexcept;

  // [out_channels][R][R]: the ensemble output of the last run().
  const float* output() const noexcept { return out_ptr_; }

 private:
  struct Origin {
    int x, y;
  };
  MaeShifts() = default;
  int k_ = 1;
  int s_ = 0;  // MAE input side
  int r_ = 0;  // map side
  int in_ch_ = 3;
  int out_ch_ = 5;
  std::vector<Origin> origins_;   // one per batch item
  std::vector<float> acc_;        // [out_ch][R][R]
  std::vector<float> inv_count_;  // [R][R] 1 / number of copies covering each pixel
  const float* out_ptr_ = nullptr;
};

// An MAE loaded with the batch its ensemble needs (options.max_batch is overridden).
struct MaeWithShifts {
  std::unique_ptr<runtime::MaeModel> model;
  MaeShifts shifts;
};
// Reads dir/config.json, configures the ensemble, then loads dir with max_batch =
// shifts.batch(). Errors are those of parse_mae_config, MaeShifts::configure or MaeModel::load.
runtime::Expected<MaeWithShifts> load_mae_with_shifts(const std::string& dir,
                                                      runtime::WorkerPool& pool,
                                                      runtime::MaeOptions options, int per_axis,
                                                      double zoom);

}  // namespace anomnovic::component
