// workspace.hpp: the synthetic NICOL-like workspace renderer behind `anomnovic-train workspace`
// (docs/workspace.md): a textured table seen by the pan-tilt fisheye head camera, background
// photo by ray direction, lighting, arm-like occluders, sensor noise; the table mask from the
// triangulated table polygon; test scenes with pasted objects and COCO ground truth.
//
// Image i of a run is a function of (seed, i, parameters) only. All colour images are RGB.
#pragma once

#include <array>
#include <cstdint>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

#include "anomnovic/runtime/status.hpp"
#include "anomnovic/training/camera.hpp"
#include "anomnovic/training/object_pool.hpp"

namespace anomnovic::training {

// A texture or background photo from <data>/textures/textures.json or
// <data>/backgrounds/backgrounds.json.
struct ImageAsset {
  std::string file, kind, source, license;  // file relative to its folder; kind only for textures
  cv::Mat rgb;                              // CV_8UC3, R, G, B
};

// Reads the index and all images ("textures" or "backgrounds"); images larger than max_side
// are downscaled (INTER_AREA). Errors name the file and the entry.
runtime::Expected<std::vector<ImageAsset>> load_assets(const std::string& data_dir,
                                                       const std::string& kind, int max_side);

// Variant and split.
enum class Split { kTrain, kTest };
enum class Variant { kPlain, kDistractors };

struct WorkspaceParams {
  Split split = Split::kTrain;
  Variant variant = Variant::kPlain;
  std::uint64_t seed = 0;
  int width = 1920, height = 1440;
  int texture = 0;  // index of the table texture (the workspace); -1 = random per image
  // Test scenes: two objects' table positions are at least min_spacing * (size_a + size_b) / 2
  // apart (sizes are longest sides), e.g. 0.75: side by side, close enough to touch and to
  // occlude each other in the image, but not on top of each other. 0 (default, the shipped
  // models' test sets): no constraint; there 55 % of the objects' boxes overlap another's.
  double min_spacing = 0.0;
};

// One object placed on the table (table coordinates).
struct Placement {
  int sprite = 0;                       // index into the sprite list it came from
  double x = 0, y = 0;                  // table position of its centre (m)
  double size_m = 0.1;                  // longest side (m)
  double angle_deg = 0;                 // in-plane rotation
  std::array<double, 3> gain{1, 1, 1};  // colour jitter (RGB)
};

// An arm-like occluder: a chain of capsules (table frame, m).
struct ArmChain {
  std::vector<Eigen::Vector3d> joints;  // n + 1 points for n capsules
  std::vector<double> radius;           // n radii
  std::array<double, 3> albedo{0.8, 0.8, 0.8};
};

struct SpotLight {
  double x = 0, y = 0, sigma = 0.5, intensity = 0.3;  // Gaussian blob on the table (m)
  std::array<double, 3> colour{1, 1, 1};
};

// Everything random about one image (drawn from (seed, index) by sample_frame).
struct FrameSpec {
  int index = 0;
  std::uint64_t seed = 0;  // the per-image seed (53 bits)
  int grid_cell = 0;
  HeadPose pose;
  int texture = 0, background = 0;
  // Lighting.
  double ambient = 0.6;
  std::array<double, 3> ambient_colour{1, 1, 1};
  std::vector<SpotLight> spots;
  double grad_x = 0, grad_y = 0;       // linear illumination gradient (1/m)
  Eigen::Vector3d light_dir{0, 0, 1};  // towards the key light (shadows, arm shading)
  double shadow_strength = 0.4;
  double background_gain = 1.0;
  double brightness = 0, contrast = 1, temperature = 0, vignetting = 0.2;
  double noise_sigma = 0.01, blur_sigma_px = 0;  // blur in pixels at 1920 px width
  std::vector<ArmChain> arms;
  // Test scenes.
  int scene = -1;
  std::vector<Placement> objects;  // bottom to top
};

// Draws the frame's random parameters. Test frames come in scenes of kPosesPerScene images
// that share one object arrangement.
constexpr int kPosesPerScene = 5;
FrameSpec sample_frame(const WorkspaceParams& params, int index, int num_textures,
                       int num_backgrounds, int num_test_sprites);

// The fixed distractor layout (table coordinates), one per distractor sprite (6).
std::vector<Placement> distractor_layout(int num_distractors);

// The table mask as the paper computes it: table boundary sampled every `step_m`, clipped to
// the camera's front half-space (z_c >= 0.05 m), Delaunay-triangulated with interior points
// (cv::Subdiv2D), vertices projected with the fisheye model, triangles filled. 0/255, CV_8UC1.
cv::Mat table_mask(const FisheyeCamera& cam, const HeadRig::Extrinsics& ext,
                   const TableGeometry& table, double step_m = 0.02);

// Per-pixel reference: unproject each pixel centre, intersect z = 0, test the rectangle.
cv::Mat table_mask_per_pixel(const FisheyeCamera& cam, const HeadRig::Extrinsics& ext,
                             const TableGeometry& table);

// One COCO annotation of a rendered test frame.
struct ObjectBox {
  int sprite = 0;
  int x = 0, y = 0, w = 0, h = 0;  // tight box of the visible pixels
  long visible_pixels = 0, total_pixels = 0;
};

struct RenderedFrame {
  cv::Mat rgb;                   // CV_8UC3, R, G, B
  cv::Mat mask;                  // CV_8UC1 table mask
  std::vector<ObjectBox> boxes;  // test frames: the objects kept (>= 25 % visible)
  // Visible-pixel masks of the kept objects (same order as boxes); only if requested.
  std::vector<cv::Mat> visible_masks;
};

class WorkspaceRenderer {
 public:
  // textures, backgrounds: loaded assets; test_sprites: the "test" split (test scenes);
  // distractors: the "distractor" split (distractors variant).
  WorkspaceRenderer(const WorkspaceParams& params, const std::vector<ImageAsset>* textures,
                    const std::vector<ImageAsset>* backgrounds,
                    const std::vector<Sprite>* test_sprites,
                    const std::vector<Sprite>* distractors);

  RenderedFrame render(const FrameSpec& spec, bool keep_visible_masks = false) const;

  const FisheyeCamera& camera() const { return cam_; }
  const HeadRig& rig() const { return rig_; }
  const TableGeometry& table() const { return table_; }

 private:
  WorkspaceParams params_;
  FisheyeCamera cam_;
  HeadRig rig_;
  TableGeometry table_;
  std::vector<float> rays_;  // cached per-pixel camera rays
  const std::vector<ImageAsset>* textures_;
  const std::vector<ImageAsset>* backgrounds_;
  const std::vector<Sprite>* test_sprites_;
  const std::vector<Sprite>* distractors_;
  std::vector<Placement> distractor_layout_;
};

}  // namespace anomnovic::training
