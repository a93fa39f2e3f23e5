// workspace.cpp: see workspace.hpp and docs/workspace.md.
#include "anomnovic/training/workspace.hpp"

#include <algorithm>
#include <cmath>
#include <fstream>
#include <limits>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

namespace anomnovic::training {

using runtime::Expected;
using runtime::Status;

namespace {

constexpr double kPi = 3.14159265358979323846;
constexpr double kTextureTileM = 1.0;  // the texture's width spans 1 m of table
// Background photo by ray direction: stereographic projection about the direction 50 deg below
// the forward horizon (conformal, no pole in view); the photo's width spans 2 tan(45 deg).
constexpr double kBgCentreDepressionDeg = 50.0;
constexpr double kFrontClipM = 0.05;        // table polygon: keep z_c >= 5 cm
constexpr double kReferenceWidth = 1920.0;  // blur sigmas are given at this width

runtime::Error Error(std::string msg, Status code = Status::kInvalidArgument) {
  return runtime::make_error(code, std::move(msg));
}

std::uint64_t splitmix64(std::uint64_t x) {
  x += 0x9E3779B97F4A7C15ull;
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  return x ^ (x >> 31);
}

// Small explicit generator so frames do not depend on the standard library's distributions.
class Rng {
 public:
  explicit Rng(std::uint64_t seed) : s_(seed) {}
  std::uint64_t next() { return s_ = splitmix64(s_); }
  double u() { return static_cast<double>(next() >> 11) * (1.0 / 9007199254740992.0); }
  double u(double a, double b) { return a + (b - a) * u(); }
  int i(int lo, int hi) {  // inclusive
    return lo + static_cast<int>(next() % static_cast<std::uint64_t>(hi - lo + 1));
  }

 private:
  std::uint64_t s_;
};

ArmChain make_arm(Rng& r, double side) {
  ArmChain a;
  const Eigen::Vector3d shoulder(side * r.u(0.35, 0.55), r.u(-0.22, -0.02), r.u(0.30, 0.42));
  const Eigen::Vector3d wrist(side * r.u(-0.2, 0.7), r.u(0.1, 0.7), r.u(0.05, 0.12));
  Eigen::Vector3d elbow = 0.5 * (shoulder + wrist);
  elbow.x() += side * r.u(0.08, 0.25);
  elbow.z() += r.u(0.0, 0.15);
  Eigen::Vector3d dir = wrist - elbow;
  dir.z() = 0;
  if (dir.norm() < 1e-6) dir = Eigen::Vector3d(-side, 0, 0);
  const Eigen::Vector3d tip = wrist + 0.12 * dir.normalized() + Eigen::Vector3d(0, 0, -0.01);
  a.joints = {shoulder, elbow, wrist, tip};
  a.radius = {0.055, 0.045, 0.035};
  const double g = r.u(0.55, 0.95);
  a.albedo = {g * r.u(0.97, 1.03), g * r.u(0.97, 1.03), g * r.u(0.97, 1.03)};
  return a;
}

// The table point seen at a pixel (false if the ray misses the table plane).
bool pixel_to_table(const FisheyeCamera& cam, const HeadRig::Extrinsics& e,
                    const Eigen::Vector2d& uv, Eigen::Vector2d* xy) {
  const Eigen::Vector3d d = e.r_tc * cam.unproject(uv);
  if (d.z() > -1e-9) return false;
  const double t = -e.centre.z() / d.z();
  const Eigen::Vector3d p = e.centre + t * d;
  *xy = p.head<2>();
  return true;
}

// Ray-capsule intersection (unit rd); returns t or -1.
double capsule_hit(const Eigen::Vector3d& ro, const Eigen::Vector3d& rd, const Eigen::Vector3d& pa,
                   const Eigen::Vector3d& pb, double ra) {
  const Eigen::Vector3d ba = pb - pa, oa = ro - pa;
  const double baba = ba.dot(ba), bard = ba.dot(rd), baoa = ba.dot(oa), rdoa = rd.dot(oa),
               oaoa = oa.dot(oa);
  const double a = baba - bard * bard;
  double b = baba * rdoa - baoa * bard;
  double c = baba * oaoa - baoa * baoa - ra * ra * baba;
  double h = b * b - a * c;
  if (h < 0) return -1;
  const double t = (-b - std::sqrt(h)) / a;
  const double y = baoa + t * bard;
  if (y > 0 && y < baba) return t;
  const Eigen::Vector3d oc = (y <= 0) ? oa : Eigen::Vector3d(ro - pb);
  b = rd.dot(oc);
  c = oc.dot(oc) - ra * ra;
  h = b * b - c;
  if (h > 0) return -b - std::sqrt(h);
  return -1;
}

// Bilinear, wrapping, CV_8UC3 -> float RGB in [0, 1].
inline void sample_wrap(const cv::Mat& m, double x, double y, float* out) {
  const int w = m.cols, h = m.rows;
  const double fx = std::floor(x), fy = std::floor(y);
  const float ax = static_cast<float>(x - fx), ay = static_cast<float>(y - fy);
  int x0 = static_cast<int>(fx) % w, y0 = static_cast<int>(fy) % h;
  if (x0 < 0) x0 += w;
  if (y0 < 0) y0 += h;
  const int x1 = x0 + 1 == w ? 0 : x0 + 1, y1 = y0 + 1 == h ? 0 : y0 + 1;
  const std::uint8_t* r0 = m.ptr<std::uint8_t>(y0);
  const std::uint8_t* r1 = m.ptr<std::uint8_t>(y1);
  for (int c = 0; c < 3; ++c) {
    const float top = r0[3 * x0 + c] + ax * (r0[3 * x1 + c] - r0[3 * x0 + c]);
    const float bot = r1[3 * x0 + c] + ax * (r1[3 * x1 + c] - r1[3 * x0 + c]);
    out[c] = (top + ay * (bot - top)) * (1.0f / 255.0f);
  }
}

// Bilinear, mirrored at the borders (no streaks where the view leaves the photo).
inline double reflect(double x, int n) {
  const double period = 2.0 * (n - 1);
  if (period <= 0) return 0;
  x = std::fmod(std::abs(x), period);
  return x > n - 1 ? period - x : x;
}

inline void sample_reflect(const cv::Mat& m, double x, double y, float* out) {
  x = reflect(x, m.cols);
  y = reflect(y, m.rows);
  const int x0 = std::min(static_cast<int>(x), m.cols - 1);
  const int y0 = std::min(static_cast<int>(y), m.rows - 1);
  const int x1 = std::min(x0 + 1, m.cols - 1), y1 = std::min(y0 + 1, m.rows - 1);
  const float ax = static_cast<float>(x - x0), ay = static_cast<float>(y - y0);
  const std::uint8_t* r0 = m.ptr<std::uint8_t>(y0);
  const std::uint8_t* r1 = m.ptr<std::uint8_t>(y1);
  for (int c = 0; c < 3; ++c) {
    const float top = r0[3 * x0 + c] + ax * (r0[3 * x1 + c] - r0[3 * x0 + c]);
    const float bot = r1[3 * x0 + c] + ax * (r1[3 * x1 + c] - r1[3 * x0 + c]);
    out[c] = (top + ay * (bot - top)) * (1.0f / 255.0f);
  }
}

// A sprite warped into image space: premultiplied-free float RGB patch + float alpha, placed at
// `origin` (top-left, may lie outside the image).
struct WarpedSprite {
  cv::Mat rgb;    // CV_32FC3
  cv::Mat alpha;  // CV_32FC1 in [0, 1]
  cv::Point origin;
  double size_px = 0;
  bool valid = false;
};

}  // namespace

// ---------------------------------------------------------------------------------------------
// Assets.

Expected<std::vector<ImageAsset>> load_assets(const std::string& data_dir, const std::string& kind,
                                              int max_side) {
  const std::string dir = data_dir + "/" + kind;
  const std::string index = dir + "/" + kind + ".json";
  std::ifstream in(index);
  if (!in) return Error(index + ": cannot open (run tools/fetch_data.sh)", Status::kNotFound);
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(in);
  } catch (const std::exception& e) {
    return Error(index + ": not valid JSON: " + e.what(), Status::kParseError);
  }
  if (!j.is_object() || !j.contains(kind) || !j[kind].is_array() || j[kind].empty()) {
    return Error(index + ": expected an object with a non-empty \"" + kind + "\" array",
                 Status::kParseError);
  }
  std::vector<ImageAsset> out;
  const auto& arr = j[kind];
  for (std::size_t i = 0; i < arr.size(); ++i) {
    const auto& o = arr[i];
    const std::string where = index + ": " + kind + "[" + std::to_string(i) + "]";
    ImageAsset a;
    std::vector<std::pair<const char*, std::string*>> fields = {
        {"file", &a.file}, {"source", &a.source}, {"license", &a.license}};
    if (kind == "textures") fields.push_back({"kind", &a.kind});
    for (auto [key, dst] : fields) {
      if (!o.is_object() || !o.contains(key) || !o[key].is_string() ||
          o[key].get<std::string>().empty()) {
        return Error(where + ": missing or empty string field \"" + key + "\"",
                     Status::kParseError);
      }
      *dst = o[key].get<std::string>();
    }
    const std::string path = dir + "/" + a.file;
    cv::Mat bgr = cv::imread(path, cv::IMREAD_COLOR);
    if (bgr.empty()) return Error(path + " (" + where + "): cannot read image", Status::kIoError);
    if (std::max(bgr.cols, bgr.rows) > max_side) {
      const double s = static_cast<double>(max_side) / std::max(bgr.cols, bgr.rows);
      cv::resize(bgr, bgr, cv::Size(), s, s, cv::INTER_AREA);
    }
    cv::cvtColor(bgr, a.rgb, cv::COLOR_BGR2RGB);
    out.push_back(std::move(a));
  }
  return out;
}

// ---------------------------------------------------------------------------------------------
// Frame sampling.

FrameSpec sample_frame(const WorkspaceParams& params, int index, int num_textures,
                       int num_backgrounds, int num_test_sprites) {
  FrameSpec s;
  s.index = index;
  s.seed = splitmix64(params.seed * 0x9E3779B97F4A7C15ull ^
                      splitmix64(static_cast<std::uint64_t>(index) + 1)) &
           ((1ull << 53) - 1);
  Rng r(s.seed);
  if (params.split == Split::kTrain) {
    s.grid_cell = index % kGridCells;
  } else {
    s.scene = index / kPosesPerScene;
    Rng sr(splitmix64(params.seed ^ 0x5CE4E5CE4E5CE4E5ull) ^
           splitmix64(static_cast<std::uint64_t>(s.scene) + 1));
    const int pc = sr.i(1, 5), tc = sr.i(1, 2);
    static constexpr int kOff[kPosesPerScene][2] = {{0, 0}, {-1, 0}, {1, 0}, {0, -1}, {0, 1}};
    const int k = index % kPosesPerScene;
    s.grid_cell = (pc + kOff[k][0]) * 4 + (tc + kOff[k][1]);
    // The arrangement: positions seen from the scene's central pose.
    const FisheyeCamera cam = FisheyeCamera::for_resolution(640, 480);
    const HeadRig rig;
    const TableGeometry table;
    const auto ext = rig.extrinsics(grid_pose(pc * 4 + tc));
    const int n = sr.i(2, 12);
    for (int o = 0; o < n && num_test_sprites > 0; ++o) {
      Placement p;
      p.sprite = sr.i(0, num_test_sprites - 1);
      p.size_m = sr.u(0.06, 0.25);
      p.angle_deg = sr.u(0.0, 360.0);
      for (double& g : p.gain) g = sr.u(0.9, 1.1);
      for (int tries = 0; tries < 100; ++tries) {
        Eigen::Vector2d xy;
        const Eigen::Vector2d uv(sr.u(0.12, 0.88) * cam.width, sr.u(0.15, 0.9) * cam.height);
        if (!pixel_to_table(cam, ext, uv, &xy)) continue;
        const double margin = std::max(0.04, 0.5 * p.size_m);  // the object stays on the table
        if (xy.x() < table.x_min + margin || xy.x() > table.x_max - margin ||
            xy.y() < table.y_min + margin || xy.y() > table.y_max - margin) {
          continue;
        }
        bool crowded = false;
        for (const Placement& q : s.objects) {
          const double d = params.min_spacing * 0.5 * (p.size_m + q.size_m);
          crowded = crowded || (Eigen::Vector2d(q.x, q.y) - xy).norm() < d;
        }
        if (crowded) continue;
        p.x = xy.x();
        p.y = xy.y();
        s.objects.push_back(p);
        break;
      }
    }
  }
  s.pose = grid_pose(s.grid_cell);
  s.pose.pan_deg += r.u(-1.5, 1.5);
  s.pose.tilt_deg += r.u(-1.0, 1.0);
  s.texture = params.texture >= 0 ? params.texture : r.i(0, num_textures - 1);
  s.background = r.i(0, num_backgrounds - 1);
  s.ambient = r.u(0.45, 0.75);
  for (double& c : s.ambient_colour) c = r.u(0.96, 1.04);
  const int nspots = r.u() < 0.5 ? 1 : 2;
  for (int k = 0; k < nspots; ++k) {
    SpotLight l;
    l.x = r.u(-1.0, 1.0);
    l.y = r.u(-0.3, 1.1);
    l.sigma = r.u(0.25, 0.8);
    l.intensity = r.u(0.15, 0.55);
    for (double& c : l.colour) c = r.u(0.94, 1.06);
    s.spots.push_back(l);
  }
  s.grad_x = r.u(-0.15, 0.15);
  s.grad_y = r.u(-0.15, 0.15);
  s.light_dir = Eigen::Vector3d(r.u(-0.5, 0.5), r.u(-0.5, 0.3), 1.0).normalized();
  s.shadow_strength = r.u(0.25, 0.55);
  s.background_gain = r.u(0.6, 1.15);
  s.brightness = r.u(-0.06, 0.06);
  s.contrast = r.u(0.85, 1.15);
  s.temperature = r.u(-1.0, 1.0);
  s.vignetting = r.u(0.05, 0.35);
  s.noise_sigma = r.u(0.003, 0.02);
  s.blur_sigma_px = r.u() < 0.3 ? r.u(0.4, 1.4) : 0.0;
  const double ua = r.u();
  const int narms = ua < 0.45 ? 0 : (ua < 0.85 ? 1 : 2);
  const double side = r.u() < 0.5 ? -1.0 : 1.0;
  for (int k = 0; k < narms; ++k) s.arms.push_back(make_arm(r, k == 0 ? side : -side));
  return s;
}

std::vector<Placement> distractor_layout(int num_distractors) {
  static constexpr double kLayout[6][4] = {// x, y, size, angle
                                           {-0.55, 0.62, 0.14, 0},  {-0.18, 0.70, 0.10, 30},
                                           {0.30, 0.68, 0.12, -20}, {0.60, 0.52, 0.16, 10},
                                           {-0.62, 0.22, 0.11, 45}, {0.56, 0.18, 0.13, -35}};
  std::vector<Placement> out;
  for (int k = 0; k < std::min(num_distractors, 6); ++k) {
    Placement p;
    p.sprite = k;
    p.x = kLayout[k][0];
    p.y = kLayout[k][1];
    p.size_m = kLayout[k][2];
    p.angle_deg = kLayout[k][3];
    out.push_back(p);
  }
  return out;
}

// ---------------------------------------------------------------------------------------------
// Table mask.

cv::Mat table_mask(const FisheyeCamera& cam, const HeadRig::Extrinsics& ext,
                   const TableGeometry& table, double step_m) {
  cv::Mat mask(cam.height, cam.width, CV_8UC1, cv::Scalar(0));
  // Rectangle clipped to fwd . (P - C) >= kFrontClipM (Sutherland-Hodgman, one plane).
  const Eigen::Vector3d fwd = ext.r_tc.col(2);
  auto side = [&](const Eigen::Vector2d& p) {
    return fwd.x() * (p.x() - ext.centre.x()) + fwd.y() * (p.y() - ext.centre.y()) -
           fwd.z() * ext.centre.z() - kFrontClipM;
  };
  const std::vector<Eigen::Vector2d> rect = {{table.x_min, table.y_min},
                                             {table.x_max, table.y_min},
                                             {table.x_max, table.y_max},
                                             {table.x_min, table.y_max}};
  std::vector<Eigen::Vector2d> poly;
  for (std::size_t i = 0; i < rect.size(); ++i) {
    const Eigen::Vector2d& a = rect[i];
    const Eigen::Vector2d& b = rect[(i + 1) % rect.size()];
    const double sa = side(a), sb = side(b);
    if (sa >= 0) poly.push_back(a);
    if ((sa >= 0) != (sb >= 0)) poly.push_back(a + (b - a) * (sa / (sa - sb)));
  }
  if (poly.size() < 3) return mask;
  // Boundary samples and interior grid points.
  std::vector<Eigen::Vector2d> pts;
  for (std::size_t i = 0; i < poly.size(); ++i) {
    const Eigen::Vector2d& a = poly[i];
    const Eigen::Vector2d& b = poly[(i + 1) % poly.size()];
    const int n = std::max(1, static_cast<int>(std::ceil((b - a).norm() / step_m)));
    for (int k = 0; k < n; ++k) pts.push_back(a + (b - a) * (static_cast<double>(k) / n));
  }
  auto inside = [&](const Eigen::Vector2d& p, double margin) {
    // Convex polygon (orientation: counter-clockwise in table coordinates).
    for (std::size_t i = 0; i < poly.size(); ++i) {
      const Eigen::Vector2d e = poly[(i + 1) % poly.size()] - poly[i];
      const Eigen::Vector2d d = p - poly[i];
      if (e.x() * d.y() - e.y() * d.x() < margin * e.norm()) return false;
    }
    return true;
  };
  const double grid = 2.5 * step_m;
  for (double y = table.y_min + grid; y < table.y_max; y += grid) {
    for (double x = table.x_min + grid; x < table.x_max; x += grid) {
      if (inside({x, y}, 0.5 * step_m)) pts.push_back({x, y});
    }
  }
  // Delaunay in millimetres (Subdiv2D works in float).
  constexpr float kMm = 1000.0f;
  const cv::Rect2f bounds(static_cast<float>(table.x_min) * kMm - 10.0f,
                          static_cast<float>(table.y_min) * kMm - 10.0f,
                          static_cast<float>(table.x_max - table.x_min) * kMm + 20.0f,
                          static_cast<float>(table.y_max - table.y_min) * kMm + 20.0f);
  cv::Subdiv2D subdiv(cv::Rect(static_cast<int>(std::floor(bounds.x)),
                               static_cast<int>(std::floor(bounds.y)),
                               static_cast<int>(std::ceil(bounds.width)) + 1,
                               static_cast<int>(std::ceil(bounds.height)) + 1));
  for (const auto& p : pts) {
    subdiv.insert(cv::Point2f(static_cast<float>(p.x()) * kMm, static_cast<float>(p.y()) * kMm));
  }
  std::vector<cv::Vec6f> tris;
  subdiv.getTriangleList(tris);
  constexpr int kShift = 4;
  constexpr double kScale = 1 << kShift;
  for (const auto& t : tris) {
    cv::Point poly_px[3];
    bool ok = true;
    for (int v = 0; v < 3; ++v) {
      const cv::Point2f q(t[2 * v], t[2 * v + 1]);
      if (!bounds.contains(q)) {
        ok = false;
        break;
      }
      const Eigen::Vector3d pt(q.x / kMm, q.y / kMm, 0.0);
      const Eigen::Vector2d uv = cam.project(ext.to_camera(pt));
      poly_px[v] = cv::Point(static_cast<int>(std::lround((uv.x() - 0.5) * kScale)),
                             static_cast<int>(std::lround((uv.y() - 0.5) * kScale)));
    }
    if (ok) cv::fillConvexPoly(mask, poly_px, 3, cv::Scalar(255), cv::LINE_8, kShift);
  }
  return mask;
}

cv::Mat table_mask_per_pixel(const FisheyeCamera& cam, const HeadRig::Extrinsics& ext,
                             const TableGeometry& table) {
  cv::Mat mask(cam.height, cam.width, CV_8UC1, cv::Scalar(0));
  for (int y = 0; y < cam.height; ++y) {
    auto* m = mask.ptr<std::uint8_t>(y);
    for (int x = 0; x < cam.width; ++x) {
      Eigen::Vector2d xy;
      if (pixel_to_table(cam, ext, {x + 0.5, y + 0.5}, &xy) && table.contains(xy.x(), xy.y())) {
        m[x] = 255;
      }
    }
  }
  return mask;
}

// ---------------------------------------------------------------------------------------------
// Renderer.

WorkspaceRenderer::WorkspaceRenderer(const WorkspaceParams& params,
                                     const std::vector<ImageAsset>* textures,
                                     const std::vector<ImageAsset>* backgrounds,
                                     const std::vector<Sprite>* test_sprites,
                                     const std::vector<Sprite>* distractors)
    : params_(params),
      cam_(FisheyeCamera::for_resolution(params.width, params.height)),
      rays_(cam_.pixel_rays()),
      textures_(textures),
      backgrounds_(backgrounds),
      test_sprites_(test_sprites),
      distractors_(distractors) {
  if (params_.variant == Variant::kDistractors && distractors_) {
    distractor_layout_ = distractor_layout(static_cast<int>(distractors_->size()));
  }
}

namespace {

// The illumination field in float (evaluated per table pixel).
struct Illumination {
  struct Spot {
    float x, y, inv2s2, intensity, colour[3];
  };
  struct Shade {
    float ax, ay, bx, by, inv_len2, r0, r1;
  };
  float ambient[3] = {1, 1, 1};
  float gx = 0, gy = 0, strength = 0;
  std::vector<Spot> spots;
  std::vector<Shade> shadows;

  explicit Illumination(const FrameSpec& s) {
    for (int c = 0; c < 3; ++c) ambient[c] = static_cast<float>(s.ambient * s.ambient_colour[c]);
    gx = static_cast<float>(s.grad_x);
    gy = static_cast<float>(s.grad_y);
    strength = static_cast<float>(s.shadow_strength);
    for (const auto& sp : s.spots) {
      Spot q{static_cast<float>(sp.x),
             static_cast<float>(sp.y),
             static_cast<float>(1.0 / (2 * sp.sigma * sp.sigma)),
             static_cast<float>(sp.intensity),
             {static_cast<float>(sp.colour[0]), static_cast<float>(sp.colour[1]),
              static_cast<float>(sp.colour[2])}};
      spots.push_back(q);
    }
    // Arm shadows: each capsule axis projected onto the table along the key light; the
    // penumbra widens with the height above the table.
    const Eigen::Vector3d& L = s.light_dir;
    for (const auto& arm : s.arms) {
      for (std::size_t k = 0; k + 1 < arm.joints.size(); ++k) {
        const Eigen::Vector3d& A = arm.joints[k];
        const Eigen::Vector3d& B = arm.joints[k + 1];
        const Eigen::Vector2d a = A.head<2>() - (A.z() / L.z()) * L.head<2>();
        const Eigen::Vector2d b = B.head<2>() - (B.z() / L.z()) * L.head<2>();
        const double w = 0.015 + 0.125 * (A.z() + B.z());
        const double r = arm.radius[k];
        shadows.push_back(Shade{static_cast<float>(a.x()), static_cast<float>(a.y()),
                                static_cast<float>(b.x()), static_cast<float>(b.y()),
                                static_cast<float>(1.0 / std::max((b - a).squaredNorm(), 1e-12)),
                                static_cast<float>(r - w), static_cast<float>(r + w)});
      }
    }
  }
  // RGB factor at table point (x, y), arm shadows included.
  void at(float x, float y, float* out) const {
    const float g = std::max(0.2f, 1.0f + gx * x + gy * (y - 0.4f));
    float l[3] = {ambient[0] * g, ambient[1] * g, ambient[2] * g};
    for (const auto& sp : spots) {
      const float dx = x - sp.x, dy = y - sp.y;
      const float e = sp.intensity * std::exp(-(dx * dx + dy * dy) * sp.inv2s2);
      for (int c = 0; c < 3; ++c) l[c] += e * sp.colour[c];
    }
    float sh = 0;
    for (const auto& q : shadows) {
      const float abx = q.bx - q.ax, aby = q.by - q.ay, apx = x - q.ax, apy = y - q.ay;
      const float h = std::clamp((apx * abx + apy * aby) * q.inv_len2, 0.0f, 1.0f);
      const float dx = apx - h * abx, dy = apy - h * aby;
      const float d = std::sqrt(dx * dx + dy * dy);
      if (d >= q.r1) continue;
      const float t = std::clamp((d - q.r0) / (q.r1 - q.r0), 0.0f, 1.0f);
      sh = std::max(sh, 1.0f - t * t * (3 - 2 * t));
    }
    const float f = 1.0f - strength * sh;
    for (int c = 0; c < 3; ++c) out[c] = l[c] * f;
  }
};

WarpedSprite warp_sprite(const Sprite& sp, const Placement& p, const FisheyeCamera& cam,
                         const HeadRig::Extrinsics& ext, const Illumination& light) {
  WarpedSprite w;
  const Eigen::Vector3d pt(p.x, p.y, 0.0);
  const Eigen::Vector3d pc = ext.to_camera(pt);
  if (pc.z() < kFrontClipM) return w;
  const Eigen::Vector2d uv = cam.project(pc);
  constexpr double kD = 0.005;
  const Eigen::Vector2d ux = (cam.project(ext.to_camera(pt + Eigen::Vector3d(kD, 0, 0))) - uv) / kD;
  const Eigen::Vector2d uy = (cam.project(ext.to_camera(pt + Eigen::Vector3d(0, kD, 0))) - uv) / kD;
  const double ppm = std::sqrt(std::abs(ux.x() * uy.y() - ux.y() * uy.x()));
  w.size_px = p.size_m * ppm;
  if (w.size_px < 3.0 || sp.rgba.empty()) return w;
  cv::Mat src = sp.rgba;
  double scale = w.size_px / std::max(src.cols, src.rows);
  if (scale < 0.75) {
    cv::Mat small;
    const cv::Size sz(std::max(1, static_cast<int>(std::lround(src.cols * scale))),
                      std::max(1, static_cast<int>(std::lround(src.rows * scale))));
    cv::resize(src, small, sz, 0, 0, cv::INTER_AREA);
    scale *= static_cast<double>(src.cols) / small.cols;
    src = small;
  }
  const double a = p.angle_deg * kPi / 180.0, ca = std::cos(a) * scale, sa = std::sin(a) * scale;
  const double hw = 0.5 * (std::abs(ca) * src.cols + std::abs(sa) * src.rows) + 2;
  const double hh = 0.5 * (std::abs(sa) * src.cols + std::abs(ca) * src.rows) + 2;
  // Image pixel-index coordinates of the centre (pixel centres at integers).
  const double cx = uv.x() - 0.5, cy = uv.y() - 0.5;
  w.origin =
      cv::Point(static_cast<int>(std::floor(cx - hw)), static_cast<int>(std::floor(cy - hh)));
  const cv::Size out(static_cast<int>(std::ceil(cx + hw)) - w.origin.x + 1,
                     static_cast<int>(std::ceil(cy + hh)) - w.origin.y + 1);
  const double scx = 0.5 * (src.cols - 1), scy = 0.5 * (src.rows - 1);
  const double tx = cx - w.origin.x, ty = cy - w.origin.y;
  const cv::Matx23d m(ca, -sa, tx - (ca * scx - sa * scy), sa, ca, ty - (sa * scx + ca * scy));
  cv::Mat warped;
  cv::warpAffine(src, warped, m, out, cv::INTER_LINEAR, cv::BORDER_CONSTANT, cv::Scalar::all(0));
  float lf[3];
  light.at(static_cast<float>(p.x), static_cast<float>(p.y), lf);
  std::vector<cv::Mat> ch;
  cv::split(warped, ch);
  std::vector<cv::Mat> rgb(3);
  for (int c = 0; c < 3; ++c) {
    ch[c].convertTo(rgb[c], CV_32F, p.gain[c] * lf[c] / 255.0);
  }
  cv::merge(rgb, w.rgb);
  ch[3].convertTo(w.alpha, CV_32F, 1.0 / 255.0);
  w.valid = true;
  return w;
}

// Image-clipped rectangles of a patch: (in image, in patch).
bool clip_patch(const cv::Size& img, const cv::Point& origin, const cv::Size& patch,
                cv::Rect* in_img, cv::Rect* in_patch) {
  const cv::Rect r = cv::Rect(origin, patch) & cv::Rect(0, 0, img.width, img.height);
  if (r.empty()) return false;
  *in_img = r;
  *in_patch = cv::Rect(r.x - origin.x, r.y - origin.y, r.width, r.height);
  return true;
}

void composite(cv::Mat& img, const WarpedSprite& w, double shadow_strength) {
  // Soft contact shadow: blurred alpha, shifted down, darkens what is below.
  const double sigma = std::max(1.0, 0.10 * w.size_px);
  const int pad = static_cast<int>(std::ceil(3 * sigma + 0.06 * w.size_px)) + 1;
  cv::Mat sh;
  cv::copyMakeBorder(w.alpha, sh, pad, pad, pad, pad, cv::BORDER_CONSTANT, cv::Scalar(0));
  cv::GaussianBlur(sh, sh, cv::Size(), sigma);
  const int shift = static_cast<int>(std::lround(0.06 * w.size_px));
  cv::Rect ri, rp;
  const cv::Point so(w.origin.x - pad, w.origin.y - pad + shift);
  if (clip_patch(img.size(), so, sh.size(), &ri, &rp)) {
    const float k = static_cast<float>(0.4 + 0.6 * shadow_strength);
    for (int y = 0; y < ri.height; ++y) {
      auto* d = img.ptr<cv::Vec3f>(ri.y + y) + ri.x;
      const float* s = sh.ptr<float>(rp.y + y) + rp.x;
      for (int x = 0; x < ri.width; ++x) d[x] *= 1.0f - k * std::min(1.0f, s[x]);
    }
  }
  if (!clip_patch(img.size(), w.origin, w.alpha.size(), &ri, &rp)) return;
  for (int y = 0; y < ri.height; ++y) {
    auto* d = img.ptr<cv::Vec3f>(ri.y + y) + ri.x;
    const float* a = w.alpha.ptr<float>(rp.y + y) + rp.x;
    const auto* c = w.rgb.ptr<cv::Vec3f>(rp.y + y) + rp.x;
    for (int x = 0; x < ri.width; ++x) d[x] += a[x] * (c[x] - d[x]);
  }
}

}  // namespace

RenderedFrame WorkspaceRenderer::render(const FrameSpec& s, bool keep_visible_masks) const {
  const int W = cam_.width, H = cam_.height;
  const auto ext = rig_.extrinsics(s.pose);
  const Eigen::Matrix3f R = ext.r_tc.cast<float>();
  const Eigen::Vector3f C = ext.centre.cast<float>();
  const cv::Mat& tex = (*textures_)[static_cast<std::size_t>(s.texture)].rgb;
  const cv::Mat& bg = (*backgrounds_)[static_cast<std::size_t>(s.background)].rgb;

  const Illumination light(s);

  // 1. Table and background.
  thread_local cv::Mat img;  // reused: no page faults per frame
  img.create(H, W, CV_32FC3);
  const double ppm = tex.cols / kTextureTileM;
  const float bg_gain = static_cast<float>(s.background_gain);
  const float beta = static_cast<float>(kBgCentreDepressionDeg * kPi / 180.0);
  const float cy_ = std::cos(beta), cz_ = -std::sin(beta);  // centre direction (0, cy_, cz_)
  const float uy_ = std::sin(beta), uz_ = std::cos(beta);   // photo "up" (0, uy_, uz_)
  const float half_w = 0.5f * bg.cols, half_h = 0.5f * bg.rows;
  for (int y = 0; y < H; ++y) {
    auto* o = img.ptr<cv::Vec3f>(y);
    const float* ray = rays_.data() + static_cast<std::size_t>(y) * W * 3;
    for (int x = 0; x < W; ++x, ray += 3) {
      const Eigen::Vector3f d = R * Eigen::Vector3f(ray[0], ray[1], ray[2]);
      float* px = &o[x][0];
      if (d.z() < -1e-6f) {
        const float t = -C.z() / d.z();
        const float tx = C.x() + t * d.x(), ty = C.y() + t * d.y();
        if (table_.contains(tx, ty)) {
          float c[3], l[3];
          sample_wrap(tex, (tx - table_.x_min) * ppm, (table_.y_max - ty) * ppm, c);
          light.at(tx, ty, l);
          for (int k = 0; k < 3; ++k) px[k] = c[k] * l[k];
          continue;
        }
      }
      const float inv = 1.0f / std::max(1e-3f, 1.0f + d.y() * cy_ + d.z() * cz_);
      const float q1 = d.x() * inv, q2 = (d.y() * uy_ + d.z() * uz_) * inv;
      float c[3];
      sample_reflect(bg, half_w * (1.0f + q1) - 0.5f, half_h - half_w * q2 - 0.5f, c);
      for (int k = 0; k < 3; ++k) px[k] = c[k] * bg_gain;
    }
  }

  // 2. Arms (depth-tested capsules) into their own buffers.
  thread_local cv::Mat arm_mask, arm_rgb, arm_depth;
  arm_mask.create(H, W, CV_8UC1);
  arm_mask.setTo(0);
  if (!s.arms.empty()) {
    arm_rgb.create(H, W, CV_32FC3);
    arm_depth.create(H, W, CV_32FC1);
    arm_depth.setTo(std::numeric_limits<float>::infinity());
    for (const auto& arm : s.arms) {
      // Conservative pixel box of the chain.
      double u0 = W, v0 = H, u1 = 0, v1 = 0;
      bool behind = false;
      for (std::size_t k = 0; k + 1 < arm.joints.size(); ++k) {
        for (int t = 0; t <= 8; ++t) {
          const Eigen::Vector3d p = arm.joints[k] + (arm.joints[k + 1] - arm.joints[k]) * (t / 8.0);
          const double r = arm.radius[k] * 1.3;
          for (int q = 0; q < 7; ++q) {
            Eigen::Vector3d pq = p;
            if (q > 0) pq[(q - 1) / 2] += (q % 2 ? r : -r);
            const Eigen::Vector3d pc = ext.to_camera(pq);
            if (pc.z() < kFrontClipM) {
              behind = true;
              continue;
            }
            const Eigen::Vector2d uv = cam_.project(pc);
            u0 = std::min(u0, uv.x());
            u1 = std::max(u1, uv.x());
            v0 = std::min(v0, uv.y());
            v1 = std::max(v1, uv.y());
          }
        }
      }
      int x0 = 0, y0 = 0, x1 = W, y1 = H;
      if (!behind) {
        const double m = 0.1 * std::max(u1 - u0, v1 - v0) + 4;
        x0 = std::clamp(static_cast<int>(u0 - m), 0, W);
        x1 = std::clamp(static_cast<int>(u1 + m) + 1, 0, W);
        y0 = std::clamp(static_cast<int>(v0 - m), 0, H);
        y1 = std::clamp(static_cast<int>(v1 + m) + 1, 0, H);
      }
      const Eigen::Vector3d& L = s.light_dir;
      float lf[3];
      light.at(0.0f, 0.4f, lf);  // the arm's ambient term: the illumination mid-table
      for (int y = y0; y < y1; ++y) {
        auto* am = arm_mask.ptr<std::uint8_t>(y);
        auto* ad = arm_depth.ptr<float>(y);
        auto* ac = arm_rgb.ptr<cv::Vec3f>(y);
        for (int x = x0; x < x1; ++x) {
          const float* ray = rays_.data() + (static_cast<std::size_t>(y) * W + x) * 3;
          const Eigen::Vector3d d = ext.r_tc * Eigen::Vector3d(ray[0], ray[1], ray[2]).normalized();
          double best = std::numeric_limits<double>::infinity();
          std::size_t bk = 0;
          for (std::size_t k = 0; k + 1 < arm.joints.size(); ++k) {
            const double t =
                capsule_hit(ext.centre, d, arm.joints[k], arm.joints[k + 1], arm.radius[k]);
            if (t > 0 && t < best) {
              best = t;
              bk = k;
            }
          }
          if (!(best < ad[x])) continue;
          ad[x] = static_cast<float>(best);
          am[x] = 255;
          const Eigen::Vector3d p = ext.centre + best * d;
          const Eigen::Vector3d ab = arm.joints[bk + 1] - arm.joints[bk];
          const double h = std::clamp((p - arm.joints[bk]).dot(ab) / ab.dot(ab), 0.0, 1.0);
          const Eigen::Vector3d n = (p - arm.joints[bk] - h * ab).normalized();
          const double diffuse = std::max(0.0, n.dot(L));
          const double rim = std::pow(std::max(0.0, n.dot(-d)), 0.5);
          for (int c = 0; c < 3; ++c) {
            ac[x][c] = static_cast<float>(arm.albedo[static_cast<std::size_t>(c)] *
                                          (0.25 * lf[c] + 0.55 * diffuse + 0.15 * rim));
          }
        }
      }
    }
  }

  // 3. Objects: distractors (always), then the test objects with visibility.
  for (const auto& p : distractor_layout_) {
    const WarpedSprite w =
        warp_sprite((*distractors_)[static_cast<std::size_t>(p.sprite)], p, cam_, ext, light);
    if (w.valid) composite(img, w, s.shadow_strength);
  }
  RenderedFrame out;
  if (!s.objects.empty() && test_sprites_) {
    std::vector<WarpedSprite> ws;
    for (const auto& p : s.objects) {
      ws.push_back(
          warp_sprite((*test_sprites_)[static_cast<std::size_t>(p.sprite)], p, cam_, ext, light));
    }
    cv::Mat occupied = arm_mask.clone();
    std::vector<char> keep(ws.size(), 0);
    std::vector<ObjectBox> boxes(ws.size());
    std::vector<cv::Mat> vis_masks(ws.size());
    for (std::size_t k = ws.size(); k-- > 0;) {  // top to bottom
      const WarpedSprite& w = ws[k];
      if (!w.valid) continue;
      const cv::Mat solid = w.alpha > 0.5f;  // alpha > 127 of 255
      const long total = cv::countNonZero(solid);
      cv::Rect ri, rp;
      if (total == 0 || !clip_patch(img.size(), w.origin, w.alpha.size(), &ri, &rp)) continue;
      cv::Mat vis;
      cv::bitwise_and(solid(rp), ~occupied(ri), vis);
      const long visible = cv::countNonZero(vis);
      if (visible * 4 < total) continue;
      keep[k] = 1;
      cv::bitwise_or(occupied(ri), solid(rp), occupied(ri));
      const cv::Rect bb = cv::boundingRect(vis);
      ObjectBox& b = boxes[k];
      b.sprite = s.objects[k].sprite;
      b.x = ri.x + bb.x;
      b.y = ri.y + bb.y;
      b.w = bb.width;
      b.h = bb.height;
      b.visible_pixels = visible;
      b.total_pixels = total;
      if (keep_visible_masks) {
        vis_masks[k] = cv::Mat(H, W, CV_8UC1, cv::Scalar(0));
        vis.copyTo(vis_masks[k](ri));
      }
    }
    for (std::size_t k = 0; k < ws.size(); ++k) {
      if (!keep[k]) continue;
      composite(img, ws[k], s.shadow_strength);
      out.boxes.push_back(boxes[k]);
      if (keep_visible_masks) out.visible_masks.push_back(vis_masks[k]);
    }
  }
  if (!s.arms.empty()) arm_rgb.copyTo(img, arm_mask);

  // 4. Lens blur, then (one pass) camera response: colour temperature, contrast/brightness,
  // vignetting; sensor noise (Irwin-Hall approximation of a Gaussian, 4 uniforms); quantization.
  if (s.blur_sigma_px > 0) {
    cv::GaussianBlur(img, img, cv::Size(), s.blur_sigma_px * W / kReferenceWidth);
  }
  const float gain[3] = {static_cast<float>(1.0 + 0.08 * s.temperature), 1.0f,
                         static_cast<float>(1.0 - 0.08 * s.temperature)};
  const float con = static_cast<float>(s.contrast);
  const float off = static_cast<float>(0.5 - 0.5 * s.contrast + s.brightness);
  const float vig = static_cast<float>(s.vignetting);
  const float inv_r2 = 1.0f / static_cast<float>(0.25 * (double(W) * W + double(H) * H));
  // Sum of 4 U(0, 1) has variance 1/3: scale by sqrt(3) sigma.
  const float nscale = static_cast<float>(std::sqrt(3.0) * s.noise_sigma * 255.0 / 65536.0);
  std::uint64_t ns = splitmix64(s.seed ^ 0x6E6F697365ull);
  out.rgb.create(H, W, CV_8UC3);
  for (int y = 0; y < H; ++y) {
    const auto* o = img.ptr<cv::Vec3f>(y);
    auto* q = out.rgb.ptr<std::uint8_t>(y);
    const float dy = y + 0.5f - static_cast<float>(cam_.cy);
    for (int x = 0; x < W; ++x) {
      const float dx = x + 0.5f - static_cast<float>(cam_.cx);
      const float v = (1.0f - vig * (dx * dx + dy * dy) * inv_r2) * 255.0f;
      for (int c = 0; c < 3; ++c) {
        ns = splitmix64(ns);
        const int sum = static_cast<int>(ns & 0xFFFF) + static_cast<int>((ns >> 16) & 0xFFFF) +
                        static_cast<int>((ns >> 32) & 0xFFFF) + static_cast<int>(ns >> 48) -
                        2 * 65536;
        const float val = (o[x][c] * gain[c] * con + off) * v + nscale * static_cast<float>(sum);
        q[3 * x + c] = cv::saturate_cast<std::uint8_t>(val);
      }
    }
  }
  out.mask = table_mask(cam_, ext, table_);
  return out;
}

}  // namespace anomnovic::training
