#include "train/synthetic_scene.h"

#include <Eigen/Geometry>
#include <algorithm>
#include <cmath>
#include <thread>

#include "train/augment.h"

namespace clg::data {

namespace {

inline uint32_t hash3(int32_t x, int32_t y, uint32_t salt) {
  uint32_t h = static_cast<uint32_t>(x) * 0x8DA6B343u ^ static_cast<uint32_t>(y) * 0xD8163841u ^ salt * 0xCB1AB31Fu;
  h ^= h >> 16;
  h *= 0x7FEB352Du;
  h ^= h >> 15;
  h *= 0x846CA68Bu;
  h ^= h >> 16;
  return h;
}

inline float lattice(int32_t x, int32_t y, uint32_t salt) {
  return static_cast<float>(hash3(x, y, salt) >> 8) * (1.0f / 16777216.0f);
}

// 2-D value noise in [0, 1] with a smoothstep blend.
float value_noise(double u, double v, uint32_t salt) {
  const double fu = std::floor(u), fv = std::floor(v);
  const int32_t iu = static_cast<int32_t>(fu), iv = static_cast<int32_t>(fv);
  const float a = static_cast<float>(u - fu), b = static_cast<float>(v - fv);
  const float su = a * a * (3.0f - 2.0f * a), sv = b * b * (3.0f - 2.0f * b);
  const float n00 = lattice(iu, iv, salt), n10 = lattice(iu + 1, iv, salt);
  const float n01 = lattice(iu, iv + 1, salt), n11 = lattice(iu + 1, iv + 1, salt);
  return (n00 + (n10 - n00) * su) + ((n01 + (n11 - n01) * su) - (n00 + (n10 - n00) * su)) * sv;
}

// Octaves down to centimetre cells: the photometric loss needs texture at the
// scale of a pixel (about 1 cm at 3 m for a 320-wide image). Octaves finer
// than about two pixels of the footprint fade to their mean, a cheap
// prefilter that keeps single-ray pixels from aliasing.
float fbm(double u, double v, uint32_t salt, int octaves, double freq, double footprint) {
  float sum = 0.0f, amp = 0.5f, norm = 0.0f;
  u *= freq;
  v *= freq;
  for (int o = 0; o < octaves; ++o) {
    const float fade = static_cast<float>(std::clamp(2.5 - 4.0 * freq * footprint, 0.0, 1.0));
    if (fade > 0.0f) sum += amp * (0.5f + fade * (value_noise(u, v, salt + static_cast<uint32_t>(o) * 101u) - 0.5f));
    else sum += amp * 0.5f;
    norm += amp;
    amp *= 0.55f;
    freq *= 2.03;
    u = u * 2.03 + 17.1;
    v = v * 2.03 - 5.3;
  }
  return sum / norm;
}

Eigen::Vector3f mix(const Eigen::Vector3f& a, const Eigen::Vector3f& b, float t) { return a + (b - a) * t; }

}  // namespace

SyntheticScene::SyntheticScene(uint64_t seed) {
  Rng rng(mix_seed(seed, 0x5CE7E));
  room_lo_ = Eigen::Vector3d(-3.2, -1.5, -3.8);
  room_hi_ = Eigen::Vector3d(3.2, 1.3, 3.8);
  light_ = Eigen::Vector3d(rng.uniform(-0.8, 0.8), room_lo_.y() + 0.35, rng.uniform(-0.8, 0.8));

  auto color = [&](double lo, double hi) {
    return Eigen::Vector3f(static_cast<float>(rng.uniform(lo, hi)), static_cast<float>(rng.uniform(lo, hi)),
                           static_cast<float>(rng.uniform(lo, hi)));
  };
  // Room faces: 0 floor, 1 ceiling, 2 wall -x, 3 wall +x, 4 wall -z, 5 wall +z.
  const int room_patterns[6] = {1, 0, 2, 4, 0, 2};
  for (int i = 0; i < 6; ++i) {
    Material m;
    m.pattern = room_patterns[i];
    m.c0 = color(0.1, 0.5);
    m.c1 = color(0.5, 0.95);
    m.scale = rng.uniform(0.8, 1.4);
    m.salt = static_cast<uint32_t>(rng.next());
    materials_.push_back(m);
  }

  // Furniture against the walls, outside the band the camera walks in, plus a
  // low table in the middle of the loop.
  const double clear = 2.1;
  int tries = 0;
  while (boxes_.size() < 7 && tries++ < 500) {
    const double w = rng.uniform(0.5, 1.6), d = rng.uniform(0.35, 0.85), h = rng.uniform(0.45, 2.1);
    const int wall = static_cast<int>(rng.below(4));
    Box b;
    const bool hanging = rng.uniform() < 0.2;
    const double bottom = hanging ? room_hi_.y() - rng.uniform(1.2, 1.8) : room_hi_.y();
    const double hh = hanging ? std::min(h, 0.5) : h;
    b.hi.y() = bottom;
    b.lo.y() = bottom - hh;
    if (wall < 2) {
      const double z = rng.uniform(room_lo_.z() + w / 2 + 0.05, room_hi_.z() - w / 2 - 0.05);
      b.lo.z() = z - w / 2;
      b.hi.z() = z + w / 2;
      if (wall == 0) {
        b.lo.x() = room_lo_.x();
        b.hi.x() = room_lo_.x() + d;
      } else {
        b.lo.x() = room_hi_.x() - d;
        b.hi.x() = room_hi_.x();
      }
    } else {
      const double x = rng.uniform(room_lo_.x() + w / 2 + 0.05, room_hi_.x() - w / 2 - 0.05);
      b.lo.x() = x - w / 2;
      b.hi.x() = x + w / 2;
      if (wall == 2) {
        b.lo.z() = room_lo_.z();
        b.hi.z() = room_lo_.z() + d;
      } else {
        b.lo.z() = room_hi_.z() - d;
        b.hi.z() = room_hi_.z();
      }
    }
    // Distance in the floor plane from the room centre to the box.
    const double dx = std::max({b.lo.x(), -b.hi.x(), 0.0});
    const double dz = std::max({b.lo.z(), -b.hi.z(), 0.0});
    if (std::hypot(dx, dz) < clear) continue;
    b.material = static_cast<int>(materials_.size());
    boxes_.push_back(b);
    Material m;
    m.pattern = static_cast<int>(rng.below(5));
    m.c0 = color(0.1, 0.6);
    m.c1 = color(0.35, 1.0);
    m.scale = rng.uniform(1.0, 2.5);
    m.salt = static_cast<uint32_t>(rng.next());
    materials_.push_back(m);
  }
  {
    Box t;
    const double s = rng.uniform(0.25, 0.4);
    t.lo = Eigen::Vector3d(-s, room_hi_.y() - rng.uniform(0.6, 0.9), -s);
    t.hi = Eigen::Vector3d(s, room_hi_.y(), s);
    t.material = static_cast<int>(materials_.size());
    boxes_.push_back(t);
    Material m;
    m.pattern = 3;
    m.c0 = color(0.2, 0.45);
    m.c1 = color(0.5, 0.8);
    m.scale = 2.0;
    m.salt = static_cast<uint32_t>(rng.next());
    materials_.push_back(m);
  }
}

SyntheticScene::Hit SyntheticScene::intersect(const Eigen::Vector3d& o, const Eigen::Vector3d& d) const {
  Hit h;
  h.t = 1e30;
  int axis = 0;
  for (int a = 0; a < 3; ++a) {
    if (d[a] == 0.0) continue;
    const double t = ((d[a] > 0 ? room_hi_[a] : room_lo_[a]) - o[a]) / d[a];
    if (t > 0 && t < h.t) {
      h.t = t;
      axis = a;
    }
  }
  const bool pos = d[axis] > 0;
  h.normal = Eigen::Vector3d::Zero();
  h.normal[axis] = pos ? -1.0 : 1.0;
  h.material = axis == 1 ? (pos ? 0 : 1) : axis == 0 ? (pos ? 3 : 2) : (pos ? 5 : 4);
  for (const Box& b : boxes_) {
    double tmin = -1e30, tmax = 1e30;
    int amin = 0;
    bool miss = false;
    for (int a = 0; a < 3; ++a) {
      if (d[a] == 0.0) {
        if (o[a] < b.lo[a] || o[a] > b.hi[a]) miss = true;
        continue;
      }
      double t1 = (b.lo[a] - o[a]) / d[a], t2 = (b.hi[a] - o[a]) / d[a];
      if (t1 > t2) std::swap(t1, t2);
      if (t1 > tmin) {
        tmin = t1;
        amin = a;
      }
      tmax = std::min(tmax, t2);
    }
    if (miss || tmin > tmax || tmin <= 1e-9 || tmin >= h.t) continue;
    h.t = tmin;
    h.normal = Eigen::Vector3d::Zero();
    h.normal[amin] = d[amin] > 0 ? -1.0 : 1.0;
    h.material = b.material;
  }
  h.point = o + h.t * d;
  return h;
}

Eigen::Vector3f SyntheticScene::albedo(int material, const Eigen::Vector3d& p, const Eigen::Vector3d& n,
                                       double footprint) const {
  const Material& m = materials_[static_cast<size_t>(material)];
  // Face coordinates: the two world axes in the plane of the face.
  double u, v;
  if (std::abs(n.x()) > 0.5) {
    u = p.z();
    v = p.y();
  } else if (std::abs(n.y()) > 0.5) {
    u = p.x();
    v = p.z();
  } else {
    u = p.x();
    v = p.y();
  }
  u *= m.scale;
  v *= m.scale;
  const double fp = footprint * m.scale;
  const float grain = fbm(u, v, m.salt ^ 0xA5A5u, 2, 24.0, fp);  // centimetre detail on every surface
  const float broad = fbm(u, v, m.salt, 4, 3.0, fp);
  float t = 0.0f;
  switch (m.pattern) {
    case 0:  // plaster: blotchy noise
      t = broad;
      break;
    case 1: {  // tiles with grout lines
      const double tu = u * 2.5, tv = v * 2.5;
      const double fu = tu - std::floor(tu), fv = tv - std::floor(tv);
      const bool grout = fu < 0.06 || fv < 0.06;
      const bool odd = (static_cast<int64_t>(std::floor(tu)) + static_cast<int64_t>(std::floor(tv))) & 1;
      t = grout ? 0.05f : (odd ? 0.75f : 0.35f) + 0.25f * (broad - 0.5f);
      break;
    }
    case 2: {  // wallpaper stripes with a printed dot grid
      const double s = std::sin(u * 18.0 + 2.0 * broad);
      const double du = u * 10.0 - std::floor(u * 10.0) - 0.5, dv = v * 10.0 - std::floor(v * 10.0) - 0.5;
      t = static_cast<float>(0.5 + 0.35 * s) - (du * du + dv * dv < 0.04 ? 0.3f : 0.0f);
      break;
    }
    case 3: {  // wood grain: warped rings
      const double r = v * 6.0 + 3.0 * fbm(u * 0.25, v, m.salt + 7u, 3, 6.0, fp);
      t = static_cast<float>(0.5 + 0.5 * std::sin(r * 6.2831853));
      break;
    }
    default: {  // bricks with mortar
      const double bv = v * 6.0, row = std::floor(bv);
      const double bu = u * 3.0 + (static_cast<int64_t>(row) & 1 ? 0.5 : 0.0);
      const double fu = bu - std::floor(bu), fv = bv - row;
      const bool mortar = fu < 0.05 || fv < 0.08;
      t = mortar ? 0.95f : 0.2f + 0.5f * lattice(static_cast<int32_t>(std::floor(bu)), static_cast<int32_t>(row), m.salt);
      break;
    }
  }
  t = std::clamp(t, 0.0f, 1.0f);
  Eigen::Vector3f c = mix(m.c0, m.c1, t);
  return c * (0.55f + 0.9f * grain);
}

Eigen::Vector3f SyntheticScene::shade(const Hit& h, double footprint) const {
  if (h.material < 0) return Eigen::Vector3f::Zero();
  Eigen::Vector3d l = light_ - h.point;
  const double dist2 = l.squaredNorm();
  const double ndl = std::max(0.0, h.normal.dot(l) / std::sqrt(dist2));
  const float lit = static_cast<float>(0.45 + 0.9 * ndl / (1.0 + 0.06 * dist2));
  Eigen::Vector3f c = albedo(h.material, h.point, h.normal, footprint) * lit;
  return c.cwiseMax(0.0f).cwiseMin(1.0f);
}

Eigen::Matrix3d SyntheticScene::default_intrinsics(int height, int width) {
  Eigen::Matrix3d K = Eigen::Matrix3d::Identity();
  K(0, 0) = 0.8 * width;
  K(1, 1) = 0.8 * width;  // square pixels
  K(0, 2) = 0.5 * width;
  K(1, 2) = 0.5 * height;
  return K;
}

void SyntheticScene::render(const Eigen::Matrix4d& cam_to_world, const Eigen::Matrix3d& K, int height, int width,
                            int supersample, int threads, cv::Mat* rgb, cv::Mat* depth) const {
  if (rgb) rgb->create(height, width, CV_8UC3);
  if (depth) depth->create(height, width, CV_32F);
  const Eigen::Matrix3d R = cam_to_world.topLeftCorner<3, 3>();
  const Eigen::Vector3d o = cam_to_world.topRightCorner<3, 1>();
  const double fx = K(0, 0), fy = K(1, 1), cx = K(0, 2), cy = K(1, 2);
  const int ss = std::max(1, supersample);
  const double pixel_angle = 1.0 / (std::min(fx, fy) * ss);
  // Size of one (sub)pixel on the surface: distance x angle, stretched by the
  // obliquity (capped so grazing floors keep some texture).
  auto footprint = [&](const Hit& h, const Eigen::Vector3d& d) {
    const double len = d.norm();
    const double cosang = std::max(0.25, std::abs(h.normal.dot(d)) / len);
    return h.t * len * pixel_angle / cosang;
  };
  auto work = [&](int first) {
    for (int v = first; v < height; v += std::max(1, threads)) {
      for (int u = 0; u < width; ++u) {
        // z-depth: d has unit z in camera coordinates, so t is the depth.
        const Eigen::Vector3d dc((u - cx) / fx, (v - cy) / fy, 1.0);
        const Eigen::Vector3d dw = R * dc;
        const Hit centre = intersect(o, dw);
        if (depth) depth->at<float>(v, u) = static_cast<float>(centre.t);
        if (!rgb) continue;
        Eigen::Vector3f acc = Eigen::Vector3f::Zero();
        if (ss == 1) {
          acc = shade(centre, footprint(centre, dw));
        } else {
          for (int j = 0; j < ss; ++j)
            for (int i = 0; i < ss; ++i) {
              const double du = (i + 0.5) / ss - 0.5, dv = (j + 0.5) / ss - 0.5;
              const Eigen::Vector3d d = R * Eigen::Vector3d((u + du - cx) / fx, (v + dv - cy) / fy, 1.0);
              const Hit h = intersect(o, d);
              acc += shade(h, footprint(h, d));
            }
          acc /= static_cast<float>(ss * ss);
        }
        cv::Vec3b& px = rgb->at<cv::Vec3b>(v, u);
        for (int c = 0; c < 3; ++c) px[c] = static_cast<uint8_t>(std::lround(std::clamp(acc[c], 0.0f, 1.0f) * 255.0f));
      }
    }
  };
  const int n = std::max(1, threads);
  std::vector<std::thread> pool;
  for (int t = 1; t < n; ++t) pool.emplace_back(work, t);
  work(0);
  for (auto& t : pool) t.join();
}

std::vector<Eigen::Matrix4d> SyntheticScene::camera_path(int frames, uint64_t seed) const {
  Rng rng(mix_seed(seed, 0xCA3E7A));
  const double dir = rng.uniform() < 0.5 ? -1.0 : 1.0;
  const double theta0 = rng.uniform(0.0, 2.0 * M_PI);
  const double radius = rng.uniform(1.2, 1.35);
  // About one loop per 90 frames: ~4 degrees of yaw per frame from walking
  // alone, before the sway.
  const double loops = std::max(0.4, frames / 90.0);
  const double ph[6] = {rng.uniform(0, 6.3), rng.uniform(0, 6.3), rng.uniform(0, 6.3),
                        rng.uniform(0, 6.3), rng.uniform(0, 6.3), rng.uniform(0, 6.3)};
  const double inward = rng.uniform(0.2, 0.45);  // rad: look partly across the room
  std::vector<Eigen::Matrix4d> out;
  for (int i = 0; i < frames; ++i) {
    const double s = frames > 1 ? static_cast<double>(i) / frames : 0.0;
    const double theta = theta0 + dir * 2.0 * M_PI * loops * s;
    const double r = radius + 0.18 * std::sin(2.0 * M_PI * 3.0 * s + ph[0]);
    Eigen::Vector3d p(r * std::cos(theta), 0.06 * std::sin(2.0 * M_PI * 5.0 * s + ph[1]), r * std::sin(theta));
    // Direction of travel in the floor plane, then sway, pitch and roll.
    const double tx = -std::sin(theta) * dir, tz = std::cos(theta) * dir;
    double yaw = std::atan2(tx, tz) - dir * inward;
    yaw += 0.22 * std::sin(2.0 * M_PI * 4.0 * s + ph[2]);
    const double pitch = 0.10 + 0.07 * std::sin(2.0 * M_PI * 3.5 * s + ph[3]);
    const double roll = 0.05 * std::sin(2.0 * M_PI * 2.5 * s + ph[4]);
    Eigen::Matrix3d Ry, Rx, Rz;
    Ry << std::cos(yaw), 0, std::sin(yaw), 0, 1, 0, -std::sin(yaw), 0, std::cos(yaw);
    Rx << 1, 0, 0, 0, std::cos(pitch), std::sin(pitch), 0, -std::sin(pitch), std::cos(pitch);
    Rz << std::cos(roll), -std::sin(roll), 0, std::sin(roll), std::cos(roll), 0, 0, 0, 1;
    Eigen::Matrix4d T = Eigen::Matrix4d::Identity();
    T.topLeftCorner<3, 3>() = Ry * Rx * Rz;
    T.topRightCorner<3, 1>() = p;
    out.push_back(T);
  }
  return out;
}

Sequence make_synthetic_sequence(const SyntheticOptions& o) {
  if (o.frames < 1 || o.height < 8 || o.width < 8)
    throw DatasetError("synthetic scene: need frames >= 1 and a size of at least 8x8 (got " + std::to_string(o.frames) +
                       " frames of " + std::to_string(o.width) + "x" + std::to_string(o.height) + ")");
  SyntheticScene scene(o.seed);
  Sequence s;
  s.name = "synthetic_room_seed" + std::to_string(o.seed);
  s.root = "synthetic";
  s.format = DatasetFormat::Synthetic;
  s.width = o.width;
  s.height = o.height;
  s.K = SyntheticScene::default_intrinsics(o.height, o.width);
  auto path = scene.camera_path(o.frames, o.seed);
  s.frames.resize(static_cast<size_t>(o.frames));
  for (int i = 0; i < o.frames; ++i) {
    Frame& f = s.frames[static_cast<size_t>(i)];
    f.name = "synthetic#" + std::to_string(i);
    f.cam_to_world = path[static_cast<size_t>(i)];
    f.has_pose = true;
    f.timestamp = i / 30.0;
    scene.render(f.cam_to_world, s.K, o.height, o.width, o.supersample, o.threads, &f.image, &f.depth);
  }
  return s;
}

}  // namespace clg::data
