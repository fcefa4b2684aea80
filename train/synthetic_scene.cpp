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
float fbm(double u, double v, uint32_t salt, int octaves, double freq, double footprint, float gain = 0.55f) {
  float sum = 0.0f, amp = 0.5f, norm = 0.0f;
  u *= freq;
  v *= freq;
  for (int o = 0; o < octaves; ++o) {
    const float fade = static_cast<float>(std::clamp(2.5 - 4.0 * freq * footprint, 0.0, 1.0));
    if (fade > 0.0f) sum += amp * (0.5f + fade * (value_noise(u, v, salt + static_cast<uint32_t>(o) * 101u) - 0.5f));
    else sum += amp * 0.5f;
    norm += amp;
    amp *= gain;
    freq *= 2.03;
    u = u * 2.03 + 17.1;
    v = v * 2.03 - 5.3;
  }
  return sum / norm;
}

Eigen::Vector3f mix(const Eigen::Vector3f& a, const Eigen::Vector3f& b, float t) { return a + (b - a) * t; }

float contrast(float t, float gain) { return std::clamp(0.5f + gain * (t - 0.5f), 0.0f, 1.0f); }

// A box of the given size standing on the floor (or hanging below the
// ceiling), its centre at (x, z) in the floor plane.
SyntheticScene::Box box_at(double x, double z, double half_w, double half_d, double height, double floor_y, int material) {
  SyntheticScene::Box b;
  b.lo = Eigen::Vector3d(x - half_w, floor_y - height, z - half_d);
  b.hi = Eigen::Vector3d(x + half_w, floor_y, z + half_d);
  b.material = material;
  return b;
}

}  // namespace

SyntheticScene::SyntheticScene(uint64_t seed) {
  Rng rng(mix_seed(seed, 0x5CE7E));
  room_lo_ = Eigen::Vector3d(-kRoomHalf, -1.5, -kRoomHalf);
  room_hi_ = Eigen::Vector3d(kRoomHalf, 1.3, kRoomHalf);
  // Two lights of different colour at different places: the shading varies
  // over the room, so brightness alone does not tell where a surface is.
  lights_[0] = {Eigen::Vector3d(rng.uniform(-2.5, 2.5), room_lo_.y() + 0.3, rng.uniform(-2.5, 2.5)),
                Eigen::Vector3f(1.0f, 0.93f, 0.82f)};
  lights_[1] = {Eigen::Vector3d(rng.uniform(-2.5, 2.5), room_lo_.y() + 0.5, rng.uniform(-2.5, 2.5)),
                Eigen::Vector3f(0.75f, 0.85f, 1.0f)};

  auto color = [&](double lo, double hi) {
    return Eigen::Vector3f(static_cast<float>(rng.uniform(lo, hi)), static_cast<float>(rng.uniform(lo, hi)),
                           static_cast<float>(rng.uniform(lo, hi)));
  };
  auto add_material = [&](double dark_lo, double dark_hi, double light_lo, double light_hi) {
    Material m;
    m.style = static_cast<int>(rng.below(3));
    m.c0 = color(dark_lo, dark_hi);
    m.c1 = color(light_lo, light_hi);
    m.c2 = color(0.05, 0.95);
    m.scale = rng.uniform(0.7, 1.5);
    m.salt = static_cast<uint32_t>(rng.next());
    materials_.push_back(m);
    return static_cast<int>(materials_.size()) - 1;
  };
  // Room faces: 0 floor, 1 ceiling, 2 wall -x, 3 wall +x, 4 wall -z, 5 wall +z.
  for (int i = 0; i < 6; ++i) add_material(0.08, 0.45, 0.5, 0.95);

  // Objects in the middle of the room, inside kCentreRadius, which the
  // camera circles and looks at: they stand 1-3 m in front of walls 4-7 m
  // away, so neighbouring frames see them move against the background.
  const double floor_y = room_hi_.y();
  const int centre_objects = 3 + static_cast<int>(rng.below(3));
  for (int i = 0; i < centre_objects; ++i) {
    const double angle = rng.uniform(0.0, 2.0 * M_PI), dist = rng.uniform(0.0, kCentreRadius - 0.45);
    const double hw = rng.uniform(0.12, 0.35), hd = rng.uniform(0.12, 0.35);
    const double h = rng.uniform() < 0.2 ? floor_y - room_lo_.y() : rng.uniform(0.3, 1.6);  // some are pillars
    boxes_.push_back(box_at(dist * std::cos(angle), dist * std::sin(angle), hw, hd, h, floor_y,
                            add_material(0.03, 0.4, 0.55, 1.0)));
  }
  // Furniture against the walls, shallow enough to stay clear of the walk.
  const int wall_objects = 5 + static_cast<int>(rng.below(4));
  for (int i = 0; i < wall_objects; ++i) {
    const int wall = static_cast<int>(rng.below(4));
    const double hw = rng.uniform(0.3, 0.9), hd = rng.uniform(0.15, 0.35);
    const bool hanging = rng.uniform() < 0.25;
    const double h = hanging ? rng.uniform(0.3, 0.6) : rng.uniform(0.45, 2.1);
    const double bottom = hanging ? floor_y - rng.uniform(1.1, 1.7) : floor_y;
    const double along = rng.uniform(-kRoomHalf + hw + 0.05, kRoomHalf - hw - 0.05);
    const double across = (wall & 1 ? 1.0 : -1.0) * (kRoomHalf - hd);
    const bool x_wall = wall < 2;  // against the wall x = +-kRoomHalf
    Box b = x_wall ? box_at(across, along, hd, hw, h, bottom, 0) : box_at(along, across, hw, hd, h, bottom, 0);
    b.material = add_material(0.03, 0.4, 0.55, 1.0);
    boxes_.push_back(b);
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

// Non-periodic texture at every scale from about a metre down to a
// centimetre: a photometric match is unique only where the texture never
// repeats, and the coarse octaves keep it unique at low resolutions too.
// Three styles (marbled, patchy, speckled) so that surfaces differ in kind,
// not only in colour.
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
  // Gains near 1 keep the fine octaves strong: the detail at a few pixels
  // is what a photometric loss matches at any resolution.
  const float broad = fbm(u, v, m.salt, 8, 0.9, fp, 0.7f);
  const float second = fbm(u + 31.7, v - 12.9, m.salt ^ 0x5A5Au, 6, 2.3, fp, 0.75f);
  const float grain = fbm(u, v, m.salt ^ 0xA5A5u, 5, 5.0, fp, 0.85f);
  float t = 0.0f, accent = 0.0f;
  switch (m.style) {
    case 0: {  // marbled: the broad field warped by a second one
      const float w = fbm(u + 2.2 * second, v - 1.7 * second, m.salt + 11u, 6, 1.4, fp);
      t = contrast(w, 3.0f);
      accent = contrast(second, 2.5f) > 0.8f ? 0.6f : 0.0f;
      break;
    }
    case 1: {  // patchy: soft-edged blotches of a third colour over the broad field
      t = contrast(broad, 2.6f);
      accent = std::clamp((second - 0.52f) * 8.0f, 0.0f, 1.0f);
      break;
    }
    default: {  // speckled: strong fine detail over a mild broad field
      t = contrast(broad, 1.8f);
      accent = std::clamp((grain - 0.55f) * 6.0f, 0.0f, 0.8f);
      break;
    }
  }
  Eigen::Vector3f c = mix(mix(m.c0, m.c1, t), m.c2, accent);
  return c * (0.6f + 0.8f * contrast(grain, 2.0f));
}

Eigen::Vector3f SyntheticScene::shade(const Hit& h, double footprint) const {
  if (h.material < 0) return Eigen::Vector3f::Zero();
  // Lambertian, hence the same from every viewpoint (as the photometric
  // loss assumes), with two lights and an ambient term.
  Eigen::Vector3f light = Eigen::Vector3f::Constant(0.45f);
  for (const Light& l : lights_) {
    const Eigen::Vector3d to = l.position - h.point;
    const double dist2 = to.squaredNorm();
    const double ndl = std::max(0.0, h.normal.dot(to) / std::sqrt(dist2));
    light += l.colour * static_cast<float>(0.8 * ndl / (1.0 + 0.04 * dist2));
  }
  Eigen::Vector3f c = albedo(h.material, h.point, h.normal, footprint).cwiseProduct(light);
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
  double ph[8];
  for (double& p : ph) p = rng.uniform(0.0, 2.0 * M_PI);
  // The wobbles have periods in frames, not in fractions of the sequence:
  // the motion between neighbouring frames is the same however many frames
  // are rendered (a longer sequence walks further).
  auto wave = [&](int i, double period, int k) { return std::sin(2.0 * M_PI * i / period + ph[k]); };
  std::vector<Eigen::Matrix4d> out;
  for (int i = 0; i < frames; ++i) {
    // A meander across the back of the room (a Lissajous figure), facing
    // the objects in the middle and the far wall: about 10 cm a frame,
    // sideways and towards or away from them, and under a degree of turn,
    // so that parallax, not rotation, explains most of the image motion.
    const Eigen::Vector3d p(kWalkHalfWidth * wave(i, 110.0, 0), -0.1 + 0.05 * wave(i, 47.0, 1),
                            kWalkCentreZ + kWalkHalfDepth * wave(i, 83.0, 2));
    const double yaw = 0.35 * wave(i, 151.0, 3) + 0.08 * wave(i, 37.0, 4);  // about the down axis
    const double pitch = 0.16 + 0.05 * wave(i, 61.0, 5);                    // looking a little down
    const double roll = 0.03 * wave(i, 53.0, 6);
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
  if (o.walk < 0) throw DatasetError("synthetic scene: walk must be >= 0 (got " + std::to_string(o.walk) + ")");
  s.name = "synthetic_room_seed" + std::to_string(o.seed) + (o.walk ? "_walk" + std::to_string(o.walk) : "");
  s.root = "synthetic";
  s.format = DatasetFormat::Synthetic;
  s.width = o.width;
  s.height = o.height;
  s.K = SyntheticScene::default_intrinsics(o.height, o.width);
  auto path = scene.camera_path(o.frames, o.walk == 0 ? o.seed : mix_seed(o.seed, 0x3A1C0 + static_cast<uint64_t>(o.walk)));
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
