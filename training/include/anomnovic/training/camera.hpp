// camera.hpp: the calibrated head camera of the synthetic workspace (docs/workspace.md).
//
// Frames. Table frame T: origin at the centre of the table's near edge (the robot's side), x to
// the right, y away from the robot across the table, z up; the table top is z = 0,
// x in [-0.8, 0.8] m, y in [0, 0.8] m. Camera frame C (OpenCV): x right, y down, z forward.
//
// Intrinsics: Kannala-Brandt fisheye as OpenCV's cv::fisheye model,
//   a = X/Z, b = Y/Z, r = sqrt(a^2 + b^2), theta = atan2(r, 1) (atan2(|XY|, Z) for any Z),
//   theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8),
//   u = fx theta_d / r * a + cx, v = fy theta_d / r * b + cy,
// with pixel centres at integer + 0.5 (so cx = W/2, cy = H/2 and every resolution shows the same
// view: fx is chosen so that the horizontal half-FOV maps to u = 0 and u = W).
#pragma once

#include <Eigen/Core>
#include <Eigen/Geometry>
#include <array>
#include <vector>

namespace anomnovic::training {

constexpr double kDefaultHfovDeg = 96.0;
// Moderate fisheye (mild barrel beyond the equidistant model), monotonic up to theta = 90 deg.
constexpr std::array<double, 4> kDefaultFisheyeK = {-0.0260, 0.0060, -0.0012, 0.0001};

class FisheyeCamera {
 public:
  FisheyeCamera() = default;
  // Square pixels; fx = fy = (W / 2) / theta_d(hfov / 2); cx = W / 2, cy = H / 2.
  static FisheyeCamera for_resolution(int width, int height, double hfov_deg = kDefaultHfovDeg,
                                      const std::array<double, 4>& k = kDefaultFisheyeK);

  // theta -> theta_d (the distortion polynomial) and its inverse (Newton; theta_d >= 0).
  double distort_theta(double theta) const;
  double undistort_theta(double theta_d) const;

  // Camera-frame point (any Z; theta = angle to the optical axis) -> pixel.
  Eigen::Vector2d project(const Eigen::Vector3d& xc) const;
  // Pixel -> unit ray in the camera frame (iterative undistortion).
  Eigen::Vector3d unproject(const Eigen::Vector2d& uv) const;

  // Unit camera-frame rays of all pixel centres, row-major, 3 floats per pixel.
  std::vector<float> pixel_rays() const;

  int width = 0, height = 0;
  double fx = 0, fy = 0, cx = 0, cy = 0;
  std::array<double, 4> k{};
};

// The workspace geometry: table rectangle and the pan-tilt head.
struct TableGeometry {
  double x_min = -0.8, x_max = 0.8;  // m
  double y_min = 0.0, y_max = 0.8;   // m
  bool contains(double x, double y) const {
    return x >= x_min && x <= x_max && y >= y_min && y <= y_max;
  }
};

// Head pose: pan (deg, + = to the right, about the table's z axis) and tilt (deg, + = down).
struct HeadPose {
  double pan_deg = 0, tilt_deg = 45;
};

// Pan-tilt joint 0.55 m above the table top, 0.25 m behind its near edge, centred; the camera's
// optical centre sits 0.07 m in front of the joint along the optical axis.
struct HeadRig {
  Eigen::Vector3d joint{0.0, -0.25, 0.55};
  double eye_forward = 0.07;

  // Camera-to-table rotation (columns: camera x, y, z in the table frame) and optical centre.
  struct Extrinsics {
    Eigen::Matrix3d r_tc;  // X_t = r_tc * X_c + centre
    Eigen::Vector3d centre;
    Eigen::Vector3d to_camera(const Eigen::Vector3d& xt) const {
      return r_tc.transpose() * (xt - centre);
    }
  };
  Extrinsics extrinsics(const HeadPose& pose) const;
};

// The capture grid: 7 pans x 4 tilts (cell = pan index * 4 + tilt index).
constexpr std::array<double, 7> kGridPanDeg = {-30, -20, -10, 0, 10, 20, 30};
constexpr std::array<double, 4> kGridTiltDeg = {35, 45, 55, 65};
constexpr int kGridCells = 28;
inline HeadPose grid_pose(int cell) {
  return HeadPose{kGridPanDeg[static_cast<std::size_t>(cell / 4) % 7],
                  kGridTiltDeg[static_cast<std::size_t>(cell % 4)]};
}

}  // namespace anomnovic::training
