// augment.hpp: the MAE's training augmentation (AnomNOVIC §3.3): geometric and colour
// augmentation of an empty workspace image and its table mask, then object pasting.
//
// One sample, in this order (all randomness from the caller's generator, so a sample is a
// function of the generator state only):
//  1. Geometry, one homography from the source image to the out_size x out_size output:
//     random resized crop (area fraction in [crop_area_min, 1], aspect of the crop within
//     crop_aspect of the source's, squashed to the square output like the runtime's
//     preprocessing), then with probability p_rotate a rotation by U(-max_rotate_deg,
//     +max_rotate_deg) about the centre, then with probability p_perspective a random
//     perspective (each corner moved by up to perspective_scale / 2 of the side, as
//     torchvision's RandomPerspective). Image: bilinear; mask: bilinear then > 127; outside
//     the source: 0 in both.
//  2. Colour jitter of the whole image (brightness, contrast, saturation factors in
//     [1 - j, 1 + j], hue shift in [-hue, +hue] turns), applied identically to input and target.
//  3. Object pasting: n ~ U{paste_min .. paste_max} sprites drawn with replacement from the pool;
//     each with its own colour jitter, a long side log-uniform in [size_min, size_max] output
//     pixels, an aspect stretch h/w in [stretch_min, stretch_max], rotation (uniform over the
//     full turn with probability p_full_turn, else within +-max_rotate_deg), optional soft
//     shadow, centred on a random table pixel. Every pasted value (sprite and shadow) is
//     multiplied by the table mask, so pasting never writes outside the table mask.
// Targets: the reconstruction target is the image after steps 1-2 (no pasted objects, no
// shadows), the table target the warped table mask (irrespective of the pasted objects), the
// anomaly target the pixels where a pasted sprite's alpha (after the table clip) is > 0.5.
// With boundary_px = d > 0 (ours, not in the paper) the anomaly target is 0 on every pixel of a
// sprite (the topmost there) that has a pixel of another sprite within d pixels (Chebyshev
// distance): touching and overlapping objects are separated by a gap of about 2d pixels, which
// the localization's connected components can then split.
#pragma once

#include <cstdint>
#include <opencv2/core.hpp>
#include <random>
#include <vector>

#include "anomnovic/training/object_pool.hpp"

namespace anomnovic::training {

struct AugmentConfig {
  int out_size = 224;
  double crop_area_min = 0.5;
  double crop_aspect = 1.25;  // crop aspect / source aspect within [1/x, x]
  double p_rotate = 0.3, max_rotate_deg = 30.0;
  double p_perspective = 0.3, perspective_scale = 0.2;
  double brightness = 0.3, contrast = 0.3, saturation = 0.3, hue = 0.03;
  int paste_min = 2, paste_max = 25;
  double size_min = 6.0, size_max = 64.0;  // long side of a pasted sprite, output pixels
  double stretch_min = 0.8, stretch_max = 1.6;
  double p_full_turn = 0.5;
  double object_jitter = 0.2;  // per-object brightness/contrast/saturation
  double p_shadow = 0.5;
  int boundary_px = 0;  // gap between touching sprites in the anomaly target (0: the paper's)
};

struct Sample {
  cv::Mat input;    // CV_8UC3 RGB, out_size^2: augmented image with pasted objects
  cv::Mat target;   // CV_8UC3 RGB: the same without pasted objects and shadows
  cv::Mat table;    // CV_8UC1 0/255: table target
  cv::Mat anomaly;  // CV_8UC1 0/255: pasted-object pixels (always inside `table`)
  int pasted = 0;   // objects that left at least one anomalous pixel
};

// Validates the config (ranges); returns an empty string if fine, else a message naming the
// field.
std::string validate(const AugmentConfig& cfg);

// image: CV_8UC3 RGB; table_mask: CV_8UC1 same size (0 / nonzero). sprites may be empty (no
// pasting). Throws cv::Exception on type/size mismatch (training code, not the frame path).
Sample make_sample(const cv::Mat& image, const cv::Mat& table_mask,
                   const std::vector<Sprite>& sprites, const AugmentConfig& cfg,
                   std::mt19937_64& rng);

// In-place brightness * b, contrast about the mean grey, saturation about the pixel's grey,
// hue shift (turns). img: CV_32FC3 RGB in [0, 255].
void jitter_colour(cv::Mat& img, double b, double c, double s, double hue_turns);

// Pastes one RGBA sprite (R,G,B,A) into `dst` (CV_8UC3 RGB) with alpha multiplied by
// `clip` (CV_8UC1 0/255), centred at `centre`, scaled to `size` (w, h) and rotated by
// `angle_deg`; ORs the pixels with effective alpha > 0.5 into `mask`. Returns the number of
// such pixels.
int paste_sprite(cv::Mat& dst, cv::Mat& mask, const cv::Mat& clip, const cv::Mat& sprite_rgba,
                 cv::Point2f centre, cv::Size2f size, double angle_deg);

// boundary_px's gap: sets anomaly (CV_8UC1) to 0 on every pixel whose owner (CV_16UC1: the
// sprite on top, 1-based; 0 = none) is nonzero and that has a pixel of another nonzero owner
// within Chebyshev distance d.
void separate_touching(const cv::Mat& owner, int d, cv::Mat& anomaly);

}  // namespace anomnovic::training
