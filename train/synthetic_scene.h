#pragma once
// The embedded default dataset: a procedurally textured room with objects
// in its middle and furniture along its walls, seen by a hand-held camera
// that meanders across the back of it, rendered by a CPU ray caster with exact z-depth
// and camera-to-world poses. Needs no files; deterministic by seed.
//
// It is made to be learnable by self-supervision: non-periodic texture at
// every scale (a photometric match is unique), objects 1-3 m in front of
// walls 5-7 m away (parallax between neighbouring frames), and a walk whose
// frame-to-frame motion is a few centimetres and under a degree or so,
// mostly sideways to the view (translation large against the depth).
//
// Coordinates follow the camera convention: x right, y down, z forward; the
// world uses the same axes (floor at larger y).
#include <Eigen/Core>
#include <cstdint>
#include <opencv2/core.hpp>
#include <vector>

#include "train/dataset.h"

namespace clg::data {

class SyntheticScene {
 public:
  struct Box {
    Eigen::Vector3d lo, hi;
    int material;
  };
  struct Hit {
    double t = 0;  // along the (unnormalised) ray direction
    Eigen::Vector3d point, normal;
    int material = -1;
  };

  // Half the room's width and depth; the objects in its middle stay within
  // kCentreRadius of it. The camera meanders within +-kWalkHalfWidth (x)
  // and kWalkCentreZ +- kWalkHalfDepth (z), across the back of the room.
  static constexpr double kRoomHalf = 4.0, kCentreRadius = 1.3;
  static constexpr double kWalkHalfWidth = 1.7, kWalkCentreZ = -2.5, kWalkHalfDepth = 1.0;

  explicit SyntheticScene(uint64_t seed);

  const Eigen::Vector3d& room_lo() const { return room_lo_; }
  const Eigen::Vector3d& room_hi() const { return room_hi_; }
  const std::vector<Box>& furniture() const { return boxes_; }
  void add_box(const Box& b) { boxes_.push_back(b); }
  void clear_furniture() { boxes_.clear(); }

  // Nearest surface along o + t d (t > 0); the ray starts inside the room.
  Hit intersect(const Eigen::Vector3d& o, const Eigen::Vector3d& d) const;
  // Albedo times a view-independent (Lambertian) shading, RGB in [0, 1];
  // footprint (metres of surface per pixel) band-limits the texture.
  Eigen::Vector3f shade(const Hit& h, double footprint = 0.0) const;

  // Renders RGB8 (CV_8UC3, RGB) and z-depth in metres (CV_32F) for pixel
  // coordinates u = 0..W-1 (no +0.5 offset, as spec 1.1). Colour is averaged
  // over supersample^2 rays around the pixel; depth is that of the centre ray.
  void render(const Eigen::Matrix4d& cam_to_world, const Eigen::Matrix3d& K, int height, int width, int supersample,
              int threads, cv::Mat* rgb, cv::Mat* depth) const;

  // A hand-held walk across the back of the room, facing its middle, with
  // slow yaw, pitch, height and roll wobble; seed picks the wobbles'
  // phases, so another seed is another walk through the same room.
  std::vector<Eigen::Matrix4d> camera_path(int frames, uint64_t seed) const;

  static Eigen::Matrix3d default_intrinsics(int height, int width);

 private:
  Eigen::Vector3f albedo(int material, const Eigen::Vector3d& p, const Eigen::Vector3d& n, double footprint) const;

  Eigen::Vector3d room_lo_, room_hi_;
  std::vector<Box> boxes_;
  struct Material {
    int style;                  // 0 marbled, 1 patchy, 2 speckled
    Eigen::Vector3f c0, c1, c2;  // dark, light, accent
    double scale;
    uint32_t salt;
  };
  std::vector<Material> materials_;
  struct Light {
    Eigen::Vector3d position;
    Eigen::Vector3f colour;
  };
  Light lights_[2];
};

// The synthetic room as a Sequence (frames in memory, GT depth and poses).
Sequence make_synthetic_sequence(const SyntheticOptions& o);

}  // namespace clg::data
