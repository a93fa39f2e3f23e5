// augment.cpp: see augment.hpp.
#include "anomnovic/training/augment.hpp"

#include <algorithm>
#include <cmath>
#include <opencv2/imgproc.hpp>
#include <string>

#include "anomnovic/training/progress.hpp"

namespace anomnovic::training {
namespace {

bool chance(std::mt19937_64& rng, double p) { return uniform(rng, 0.0, 1.0) < p; }

cv::Matx33d crop_matrix(int w, int h, const AugmentConfig& cfg, std::mt19937_64& rng) {
  const double area = uniform(rng, cfg.crop_area_min, 1.0);
  const double log_r = std::log(cfg.crop_aspect);
  const double r = std::exp(uniform(rng, -log_r, log_r));
  const double cw = std::min<double>(w, w * std::sqrt(area * r));
  const double ch = std::min<double>(h, h * std::sqrt(area / r));
  const double x0 = uniform(rng, 0.0, w - cw + 1e-9);
  const double y0 = uniform(rng, 0.0, h - ch + 1e-9);
  const double s = cfg.out_size;
  return {s / cw, 0, -x0 * s / cw, 0, s / ch, -y0 * s / ch, 0, 0, 1};
}

cv::Matx33d rotation_about_centre(double deg, double side) {
  const cv::Mat r = cv::getRotationMatrix2D(cv::Point2f(side / 2, side / 2), deg, 1.0);
  return {r.at<double>(0, 0),
          r.at<double>(0, 1),
          r.at<double>(0, 2),
          r.at<double>(1, 0),
          r.at<double>(1, 1),
          r.at<double>(1, 2),
          0,
          0,
          1};
}

cv::Matx33d perspective(double side, double scale, std::mt19937_64& rng) {
  // torchvision RandomPerspective: each corner moves inwards by up to scale * side / 2.
  const double d = scale * side / 2;
  const cv::Point2f src[4] = {
      {0, 0}, {float(side), 0}, {float(side), float(side)}, {0, float(side)}};
  const float dx[4] = {1, -1, -1, 1}, dy[4] = {1, 1, -1, -1};
  cv::Point2f dst[4];
  for (int i = 0; i < 4; ++i) {
    dst[i] = {src[i].x + dx[i] * float(uniform(rng, 0, d)),
              src[i].y + dy[i] * float(uniform(rng, 0, d))};
  }
  const cv::Mat p = cv::getPerspectiveTransform(src, dst);
  cv::Matx33d m;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) m(i, j) = p.at<double>(i, j);
  return m;
}

}  // namespace

void jitter_colour(cv::Mat& img, double b, double c, double s, double hue_turns) {
  img *= b;
  cv::min(img, 255.0, img);
  cv::Mat grey;
  cv::cvtColor(img, grey, cv::COLOR_RGB2GRAY);
  const double mean = cv::mean(grey)[0];
  img = (img - cv::Scalar::all(mean)) * c + cv::Scalar::all(mean);
  cv::max(img, 0.0, img);
  cv::min(img, 255.0, img);
  cv::cvtColor(img, grey, cv::COLOR_RGB2GRAY);
  cv::Mat grey3;
  cv::cvtColor(grey, grey3, cv::COLOR_GRAY2RGB);
  img = img * s + grey3 * (1.0 - s);
  cv::max(img, 0.0, img);
  cv::min(img, 255.0, img);
  if (hue_turns != 0.0) {
    cv::Mat hsv;
    img /= 255.0;
    cv::cvtColor(img, hsv, cv::COLOR_RGB2HSV);  // H in degrees for float input
    std::vector<cv::Mat> ch;
    cv::split(hsv, ch);
    ch[0] += hue_turns * 360.0;
    for (int y = 0; y < ch[0].rows; ++y) {
      auto* p = ch[0].ptr<float>(y);
      for (int x = 0; x < ch[0].cols; ++x) {
        p[x] = std::fmod(p[x] + 360.0f, 360.0f);
      }
    }
    cv::merge(ch, hsv);
    cv::cvtColor(hsv, img, cv::COLOR_HSV2RGB);
    img *= 255.0;
  }
}

std::string validate(const AugmentConfig& c) {
  auto bad = [](const char* field, double v, const char* expected) {
    return std::string("augment: ") + field + " = " + std::to_string(v) + ", expected " + expected;
  };
  if (c.out_size < 16) return bad("out_size", c.out_size, ">= 16");
  if (!(c.crop_area_min > 0 && c.crop_area_min <= 1)) {
    return bad("crop_area_min", c.crop_area_min, "in (0, 1]");
  }
  if (!(c.crop_aspect >= 1)) return bad("crop_aspect", c.crop_aspect, ">= 1");
  if (c.paste_min < 0 || c.paste_max < c.paste_min) {
    return bad("paste_max", c.paste_max, ">= paste_min >= 0");
  }
  if (!(c.size_min >= 1 && c.size_max >= c.size_min)) {
    return bad("size_max", c.size_max, ">= size_min >= 1");
  }
  if (!(c.stretch_min > 0 && c.stretch_max >= c.stretch_min)) {
    return bad("stretch_max", c.stretch_max, ">= stretch_min > 0");
  }
  for (auto [f, v] : {std::pair<const char*, double>{"p_rotate", c.p_rotate},
                      {"p_perspective", c.p_perspective},
                      {"p_full_turn", c.p_full_turn},
                      {"p_shadow", c.p_shadow}}) {
    if (!(v >= 0 && v <= 1)) return bad(f, v, "in [0, 1]");
  }
  for (auto [f, v] : {std::pair<const char*, double>{"brightness", c.brightness},
                      {"contrast", c.contrast},
                      {"saturation", c.saturation},
                      {"object_jitter", c.object_jitter}}) {
    if (!(v >= 0 && v < 1)) return bad(f, v, "in [0, 1)");
  }
  if (!(c.hue >= 0 && c.hue <= 0.5)) return bad("hue", c.hue, "in [0, 0.5]");
  if (!(c.boundary_px >= 0 && c.boundary_px <= 8)) {
    return bad("boundary_px", c.boundary_px, "in [0, 8]");
  }
  return {};
}

int paste_sprite(cv::Mat& dst, cv::Mat& mask, const cv::Mat& clip, const cv::Mat& sprite_rgba,
                 cv::Point2f centre, cv::Size2f size, double angle_deg) {
  CV_Assert(dst.type() == CV_8UC3 && mask.type() == CV_8UC1 && clip.type() == CV_8UC1 &&
            sprite_rgba.type() == CV_8UC4 && mask.size() == dst.size() &&
            clip.size() == dst.size());
  if (size.width < 1 || size.height < 1) return 0;
  // Shrink with area averaging first (the sprites are 128-256 px, the pastes a few dozen).
  cv::Mat spr;
  const cv::Size target(std::max(1, int(std::lround(size.width))),
                        std::max(1, int(std::lround(size.height))));
  cv::resize(sprite_rgba, spr, target, 0, 0,
             target.width < sprite_rgba.cols ? cv::INTER_AREA : cv::INTER_LINEAR);
  // Rotation about the sprite centre, then translation to `centre`.
  const cv::Point2f sc(spr.cols / 2.0f, spr.rows / 2.0f);
  cv::Mat m = cv::getRotationMatrix2D(sc, angle_deg, 1.0);
  m.at<double>(0, 2) += centre.x - sc.x;
  m.at<double>(1, 2) += centre.y - sc.y;
  // Bounding box of the transformed sprite, clipped to dst.
  std::vector<cv::Point2f> corners = {
      {0, 0}, {float(spr.cols), 0}, {float(spr.cols), float(spr.rows)}, {0, float(spr.rows)}};
  cv::transform(corners, corners, m);
  cv::Rect box = cv::boundingRect(corners) & cv::Rect(0, 0, dst.cols, dst.rows);
  if (box.empty()) return 0;
  m.at<double>(0, 2) -= box.x;
  m.at<double>(1, 2) -= box.y;
  cv::Mat patch;
  cv::warpAffine(spr, patch, m, box.size(), cv::INTER_LINEAR, cv::BORDER_CONSTANT,
                 cv::Scalar::all(0));
  int count = 0;
  for (int y = 0; y < box.height; ++y) {
    const auto* p = patch.ptr<cv::Vec4b>(y);
    const auto* c = clip.ptr<std::uint8_t>(box.y + y) + box.x;
    auto* d = dst.ptr<cv::Vec3b>(box.y + y) + box.x;
    auto* mk = mask.ptr<std::uint8_t>(box.y + y) + box.x;
    for (int x = 0; x < box.width; ++x) {
      const int a = p[x][3] * c[x];  // 0 .. 255 * 255
      if (a == 0) continue;
      for (int k = 0; k < 3; ++k) {
        d[x][k] = cv::saturate_cast<std::uint8_t>((d[x][k] * (65025 - a) + p[x][k] * a) / 65025.0);
      }
      if (2 * a > 65025) {
        if (!mk[x]) ++count;
        mk[x] = 255;
      }
    }
  }
  return count;
}

void separate_touching(const cv::Mat& owner, int d, cv::Mat& anomaly) {
  CV_Assert(owner.type() == CV_16UC1 && anomaly.type() == CV_8UC1 &&
            owner.size() == anomaly.size() && d >= 0);
  // Over the (2d + 1)^2 window (clipped to the image) a pixel of sprite k sees another sprite iff
  // the window's largest owner is above k or its smallest nonzero owner is below k.
  const cv::Mat window = cv::getStructuringElement(cv::MORPH_RECT, cv::Size(2 * d + 1, 2 * d + 1));
  cv::Mat nonzero = owner.clone();
  nonzero.setTo(cv::Scalar(65535), owner == 0);
  cv::Mat hi, lo;
  cv::dilate(owner, hi, window);
  cv::erode(nonzero, lo, window);
  anomaly.setTo(cv::Scalar(0), (owner != 0) & ((hi != owner) | (lo != owner)));
}

Sample make_sample(const cv::Mat& image, const cv::Mat& table_mask,
                   const std::vector<Sprite>& sprites, const AugmentConfig& cfg,
                   std::mt19937_64& rng) {
  CV_Assert(image.type() == CV_8UC3 && table_mask.type() == CV_8UC1 &&
            image.size() == table_mask.size());
  const int s = cfg.out_size;
  cv::Matx33d h = crop_matrix(image.cols, image.rows, cfg, rng);
  if (chance(rng, cfg.p_rotate)) {
    h = rotation_about_centre(uniform(rng, -cfg.max_rotate_deg, cfg.max_rotate_deg), s) * h;
  }
  if (chance(rng, cfg.p_perspective)) h = perspective(s, cfg.perspective_scale, rng) * h;

  Sample out;
  cv::Mat warped;
  cv::warpPerspective(image, warped, cv::Mat(h), cv::Size(s, s), cv::INTER_LINEAR,
                      cv::BORDER_CONSTANT, cv::Scalar::all(0));
  cv::warpPerspective(table_mask, out.table, cv::Mat(h), cv::Size(s, s), cv::INTER_LINEAR,
                      cv::BORDER_CONSTANT, cv::Scalar::all(0));
  cv::threshold(out.table, out.table, 127, 255, cv::THRESH_BINARY);

  cv::Mat f;
  warped.convertTo(f, CV_32FC3);
  jitter_colour(f, uniform(rng, 1 - cfg.brightness, 1 + cfg.brightness),
                uniform(rng, 1 - cfg.contrast, 1 + cfg.contrast),
                uniform(rng, 1 - cfg.saturation, 1 + cfg.saturation),
                uniform(rng, -cfg.hue, cfg.hue));
  f.convertTo(out.target, CV_8UC3);
  out.input = out.target.clone();
  out.anomaly = cv::Mat::zeros(s, s, CV_8UC1);

  std::vector<cv::Point> table_px;
  if (!sprites.empty() && cfg.paste_max > 0) cv::findNonZero(out.table, table_px);
  if (table_px.empty()) return out;
  const int n = std::uniform_int_distribution<int>(cfg.paste_min, cfg.paste_max)(rng);
  std::uniform_int_distribution<std::size_t> pick(0, sprites.size() - 1);
  std::uniform_int_distribution<std::size_t> where(0, table_px.size() - 1);
  const double log_lo = std::log(cfg.size_min), log_hi = std::log(cfg.size_max);
  // With boundary_px: which sprite is on top at each pixel (0: none), from each sprite's own mask.
  cv::Mat owner, own;
  if (cfg.boundary_px > 0) owner = cv::Mat::zeros(s, s, CV_16UC1);
  for (int i = 0; i < n; ++i) {
    const Sprite& sp = sprites[pick(rng)];
    cv::Mat rgb, alpha;
    {
      std::vector<cv::Mat> ch;
      cv::split(sp.rgba, ch);
      alpha = ch[3];
      ch.pop_back();
      cv::merge(ch, rgb);
    }
    cv::Mat rf;
    rgb.convertTo(rf, CV_32FC3);
    const double j = cfg.object_jitter;
    jitter_colour(rf, uniform(rng, 1 - j, 1 + j), uniform(rng, 1 - j, 1 + j),
                  uniform(rng, 1 - j, 1 + j), uniform(rng, -cfg.hue, cfg.hue));
    rf.convertTo(rgb, CV_8UC3);
    cv::Mat rgba;
    cv::merge(std::vector<cv::Mat>{rgb, alpha}, rgba);

    const double long_side = std::exp(uniform(rng, log_lo, log_hi));
    const double stretch = uniform(rng, cfg.stretch_min, cfg.stretch_max);
    const double aspect = double(sp.rgba.rows) / sp.rgba.cols * stretch;  // h / w
    cv::Size2f size = aspect >= 1 ? cv::Size2f(float(long_side / aspect), float(long_side))
                                  : cv::Size2f(float(long_side), float(long_side * aspect));
    const double angle = chance(rng, cfg.p_full_turn)
                             ? uniform(rng, -180.0, 180.0)
                             : uniform(rng, -cfg.max_rotate_deg, cfg.max_rotate_deg);
    const cv::Point c = table_px[where(rng)];
    const cv::Point2f centre(c.x + 0.5f, c.y + 0.5f);
    if (chance(rng, cfg.p_shadow)) {
      // A soft, offset, darkening footprint; clipped to the table, never in the anomaly mask.
      // The sprite's alpha as a grey footprint, pasted offset onto an empty canvas.
      cv::Mat footprint;
      cv::merge(std::vector<cv::Mat>{alpha, alpha, alpha, alpha}, footprint);
      const float off = float(0.06 * long_side);
      cv::Mat canvas = cv::Mat::zeros(s, s, CV_8UC3), unused_mask = cv::Mat::zeros(s, s, CV_8UC1);
      paste_sprite(canvas, unused_mask, out.table, footprint, {centre.x + off, centre.y + off},
                   size * 1.1f, angle);
      cv::Mat shadow;
      cv::cvtColor(canvas, shadow, cv::COLOR_RGB2GRAY);
      const int k = 2 * std::max(1, int(0.08 * long_side)) + 1;
      cv::GaussianBlur(shadow, shadow, cv::Size(k, k), 0);
      const double strength = uniform(rng, 0.15, 0.45);
      for (int y = 0; y < s; ++y) {
        const auto* sh = shadow.ptr<std::uint8_t>(y);
        const auto* tb = out.table.ptr<std::uint8_t>(y);
        auto* d = out.input.ptr<cv::Vec3b>(y);
        for (int x = 0; x < s; ++x) {
          if (!sh[x] || !tb[x]) continue;
          const double g = 1.0 - strength * sh[x] / 255.0;
          for (int q = 0; q < 3; ++q) d[x][q] = cv::saturate_cast<std::uint8_t>(d[x][q] * g);
        }
      }
    }
    if (owner.empty()) {
      if (paste_sprite(out.input, out.anomaly, out.table, rgba, centre, size, angle) > 0) {
        ++out.pasted;
      }
      continue;
    }
    own = cv::Mat::zeros(s, s, CV_8UC1);
    // Counted as without the gap: the sprite adds a pixel to the anomaly target.
    if (paste_sprite(out.input, own, out.table, rgba, centre, size, angle) > 0 &&
        cv::countNonZero(own & ~out.anomaly) > 0) {
      ++out.pasted;
    }
    owner.setTo(cv::Scalar(i + 1), own);
    out.anomaly.setTo(cv::Scalar(255), own);
  }
  if (!owner.empty()) separate_touching(owner, cfg.boundary_px, out.anomaly);
  return out;
}

}  // namespace anomnovic::training
