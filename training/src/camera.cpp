// camera.cpp: see camera.hpp.
#include "anomnovic/training/camera.hpp"

#include <cmath>

namespace anomnovic::training {

namespace {
constexpr double kPi = 3.14159265358979323846;
}

FisheyeCamera FisheyeCamera::for_resolution(int width, int height, double hfov_deg,
                                            const std::array<double, 4>& k) {
  FisheyeCamera c;
  c.width = width;
  c.height = height;
  c.k = k;
  const double half = 0.5 * hfov_deg * kPi / 180.0;
  c.fx = c.fy = 0.5 * width / c.distort_theta(half);
  c.cx = 0.5 * width;
  c.cy = 0.5 * height;
  return c;
}

double FisheyeCamera::distort_theta(double t) const {
  const double t2 = t * t;
  return t * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))));
}

double FisheyeCamera::undistort_theta(double td) const {
  double t = td;
  for (int it = 0; it < 20; ++it) {
    const double t2 = t * t;
    const double f = distort_theta(t) - td;
    const double df = 1.0 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])));
    const double step = f / df;
    t -= step;
    if (std::abs(step) < 1e-14) break;
  }
  return t;
}

Eigen::Vector2d FisheyeCamera::project(const Eigen::Vector3d& xc) const {
  const double r = std::hypot(xc.x(), xc.y());
  if (r < 1e-15) return {cx, cy};
  const double theta = std::atan2(r, xc.z());
  const double s = distort_theta(theta) / r;
  return {fx * s * xc.x() + cx, fy * s * xc.y() + cy};
}

Eigen::Vector3d FisheyeCamera::unproject(const Eigen::Vector2d& uv) const {
  const double mx = (uv.x() - cx) / fx, my = (uv.y() - cy) / fy;
  const double td = std::hypot(mx, my);
  if (td < 1e-15) return {0, 0, 1};
  const double theta = undistort_theta(td);
  const double s = std::sin(theta) / td;
  return {s * mx, s * my, std::cos(theta)};
}

std::vector<float> FisheyeCamera::pixel_rays() const {
  std::vector<float> rays(static_cast<std::size_t>(width) * height * 3);
  std::size_t i = 0;
  for (int y = 0; y < height; ++y) {
    for (int x = 0; x < width; ++x) {
      const Eigen::Vector3d d = unproject({x + 0.5, y + 0.5});
      rays[i++] = static_cast<float>(d.x());
      rays[i++] = static_cast<float>(d.y());
      rays[i++] = static_cast<float>(d.z());
    }
  }
  return rays;
}

HeadRig::Extrinsics HeadRig::extrinsics(const HeadPose& pose) const {
  const double p = pose.pan_deg * kPi / 180.0, t = pose.tilt_deg * kPi / 180.0;
  const Eigen::Vector3d fwd(std::sin(p) * std::cos(t), std::cos(p) * std::cos(t), -std::sin(t));
  const Eigen::Vector3d right(std::cos(p), -std::sin(p), 0.0);
  const Eigen::Vector3d down = fwd.cross(right);
  Extrinsics e;
  e.r_tc.col(0) = right;
  e.r_tc.col(1) = down;
  e.r_tc.col(2) = fwd;
  e.centre = joint + eye_forward * fwd;
  return e;
}

}  // namespace anomnovic::training
