#include "train/augment.h"

#include <algorithm>
#include <cmath>
#include <opencv2/imgproc.hpp>
#include <stdexcept>
#include <vector>

namespace clg::data {

namespace {

uint64_t splitmix64(uint64_t& x) {
  uint64_t z = (x += 0x9E3779B97F4A7C15ull);
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
  return z ^ (z >> 31);
}

inline uint64_t rotl(uint64_t x, int k) { return (x << k) | (x >> (64 - k)); }

// torchvision's rgb_to_grayscale weights (ITU-R 601-2 luma).
inline float gray(const cv::Vec3f& p) { return 0.2989f * p[0] + 0.587f * p[1] + 0.114f * p[2]; }

inline float clamp01(float v) { return std::min(1.0f, std::max(0.0f, v)); }

void check_rgb(const cv::Mat& m, const char* who) {
  if (m.type() != CV_32FC3) throw std::invalid_argument(std::string(who) + ": expected a CV_32FC3 RGB image");
}

}  // namespace

Rng::Rng(uint64_t seed) {
  for (auto& s : s_) s = splitmix64(seed);
}

uint64_t Rng::next() {
  const uint64_t result = rotl(s_[1] * 5, 7) * 9;
  const uint64_t t = s_[1] << 17;
  s_[2] ^= s_[0];
  s_[3] ^= s_[1];
  s_[1] ^= s_[2];
  s_[0] ^= s_[3];
  s_[2] ^= t;
  s_[3] = rotl(s_[3], 45);
  return result;
}

double Rng::uniform() { return static_cast<double>(next() >> 11) * 0x1.0p-53; }
double Rng::uniform(double lo, double hi) { return lo + (hi - lo) * uniform(); }

uint64_t Rng::below(uint64_t n) {
  if (n == 0) return 0;
  const uint64_t threshold = (0 - n) % n;
  for (;;) {
    const uint64_t r = next();
    if (r >= threshold) return r % n;
  }
}

uint64_t mix_seed(uint64_t a, uint64_t b, uint64_t c, uint64_t d) {
  uint64_t x = a;
  uint64_t h = splitmix64(x);
  for (uint64_t v : {b, c, d}) {
    x = h ^ (v + 0x632BE59BD9B4E019ull);
    h = splitmix64(x);
  }
  return h;
}

ColorJitterParams draw_color_jitter(Rng& rng, const ColorJitterRanges& r, double prob) {
  ColorJitterParams p;
  p.enabled = rng.uniform() < prob;
  // The parameters are drawn even when disabled so that the stream that
  // follows (flip, ...) does not depend on the coin.
  for (int i = 3; i > 0; --i) std::swap(p.order[static_cast<size_t>(i)], p.order[rng.below(static_cast<uint64_t>(i) + 1)]);
  p.brightness = rng.uniform(std::max(0.0, 1.0 - r.brightness), 1.0 + r.brightness);
  p.contrast = rng.uniform(std::max(0.0, 1.0 - r.contrast), 1.0 + r.contrast);
  p.saturation = rng.uniform(std::max(0.0, 1.0 - r.saturation), 1.0 + r.saturation);
  p.hue = rng.uniform(-r.hue, r.hue);
  return p;
}

void adjust_brightness(cv::Mat& rgb, double f) {
  check_rgb(rgb, "adjust_brightness");
  const float ff = static_cast<float>(f);
  rgb.forEach<cv::Vec3f>([ff](cv::Vec3f& p, const int*) {
    for (int c = 0; c < 3; ++c) p[c] = clamp01(ff * p[c]);
  });
}

void adjust_contrast(cv::Mat& rgb, double f) {
  check_rgb(rgb, "adjust_contrast");
  double sum = 0.0;
  for (int r = 0; r < rgb.rows; ++r) {
    const cv::Vec3f* row = rgb.ptr<cv::Vec3f>(r);
    for (int c = 0; c < rgb.cols; ++c) sum += gray(row[c]);
  }
  const float mean = static_cast<float>(sum / static_cast<double>(rgb.total()));
  const float ff = static_cast<float>(f), rest = (1.0f - ff) * mean;
  rgb.forEach<cv::Vec3f>([ff, rest](cv::Vec3f& p, const int*) {
    for (int c = 0; c < 3; ++c) p[c] = clamp01(ff * p[c] + rest);
  });
}

void adjust_saturation(cv::Mat& rgb, double f) {
  check_rgb(rgb, "adjust_saturation");
  const float ff = static_cast<float>(f);
  rgb.forEach<cv::Vec3f>([ff](cv::Vec3f& p, const int*) {
    const float g = (1.0f - ff) * gray(p);
    for (int c = 0; c < 3; ++c) p[c] = clamp01(ff * p[c] + g);
  });
}

void adjust_hue(cv::Mat& rgb, double shift) {
  check_rgb(rgb, "adjust_hue");
  const float sh = static_cast<float>(shift);
  rgb.forEach<cv::Vec3f>([sh](cv::Vec3f& px, const int*) {
    // torchvision _rgb2hsv
    const float r = px[0], g = px[1], b = px[2];
    const float maxc = std::max(r, std::max(g, b)), minc = std::min(r, std::min(g, b));
    const bool eqc = maxc == minc;
    const float cr = maxc - minc;
    const float s = cr / (eqc ? 1.0f : maxc);
    const float div = eqc ? 1.0f : cr;
    const float rc = (maxc - r) / div, gc = (maxc - g) / div, bc = (maxc - b) / div;
    float h;
    if (maxc == r)
      h = bc - gc;
    else if (maxc == g)
      h = 2.0f + rc - bc;
    else
      h = 4.0f + gc - rc;
    h = std::fmod(h / 6.0f + 1.0f, 1.0f);
    h += sh;
    h -= std::floor(h);  // python's % 1.0
    // torchvision _hsv2rgb
    const float v = maxc;
    const float i_f = std::floor(h * 6.0f);
    const float f = h * 6.0f - i_f;
    int i = static_cast<int>(i_f) % 6;
    if (i < 0) i += 6;
    const float p = clamp01(v * (1.0f - s)), q = clamp01(v * (1.0f - s * f)), t = clamp01(v * (1.0f - s * (1.0f - f)));
    switch (i) {
      case 0: px = {v, t, p}; break;
      case 1: px = {q, v, p}; break;
      case 2: px = {p, v, t}; break;
      case 3: px = {p, q, v}; break;
      case 4: px = {t, p, v}; break;
      default: px = {v, p, q}; break;
    }
  });
}

void apply_color_jitter(cv::Mat& rgb, const ColorJitterParams& p) {
  if (!p.enabled) return;
  for (int op : p.order) {
    switch (op) {
      case 0: adjust_brightness(rgb, p.brightness); break;
      case 1: adjust_contrast(rgb, p.contrast); break;
      case 2: adjust_saturation(rgb, p.saturation); break;
      default: adjust_hue(rgb, p.hue); break;
    }
  }
}

ResizeMethod parse_resize_method(const std::string& name) {
  if (name == "area") return ResizeMethod::Area;
  if (name == "lanczos") return ResizeMethod::Lanczos;
  if (name == "linear") return ResizeMethod::Linear;
  throw std::invalid_argument("unknown resize method '" + name + "' (valid: area, lanczos, linear)");
}

std::string resize_method_name(ResizeMethod m) {
  switch (m) {
    case ResizeMethod::Area: return "area";
    case ResizeMethod::Lanczos: return "lanczos";
    case ResizeMethod::Linear: return "linear";
  }
  return "?";
}

namespace {

double lanczos3(double x) {
  auto sinc = [](double v) {
    if (v == 0.0) return 1.0;
    v *= M_PI;
    return std::sin(v) / v;
  };
  return (x >= -3.0 && x < 3.0) ? sinc(x) * sinc(x / 3.0) : 0.0;
}

struct Taps {
  std::vector<int> start, count;
  std::vector<float> w;  // count.size() * ksize
  int ksize = 0;
};

// PIL's precompute_coeffs (Resample.c): the filter support widens with the
// downscale factor, which is what makes ANTIALIAS alias-free.
Taps pil_coeffs(int in, int out) {
  Taps t;
  const double scale = static_cast<double>(in) / out;
  const double fs = std::max(1.0, scale);
  const double support = 3.0 * fs;
  t.ksize = static_cast<int>(std::ceil(support)) * 2 + 1;
  t.start.resize(static_cast<size_t>(out));
  t.count.resize(static_cast<size_t>(out));
  t.w.assign(static_cast<size_t>(out) * static_cast<size_t>(t.ksize), 0.0f);
  for (int x = 0; x < out; ++x) {
    const double center = (x + 0.5) * scale;
    int xmin = std::max(0, static_cast<int>(center - support + 0.5));
    int xmax = std::min(in, static_cast<int>(center + support + 0.5)) - xmin;
    std::vector<double> k(static_cast<size_t>(xmax));
    double ww = 0.0;
    for (int j = 0; j < xmax; ++j) {
      k[static_cast<size_t>(j)] = lanczos3((j + xmin - center + 0.5) / fs);
      ww += k[static_cast<size_t>(j)];
    }
    for (int j = 0; j < xmax; ++j)
      t.w[static_cast<size_t>(x * t.ksize + j)] = static_cast<float>(ww != 0.0 ? k[static_cast<size_t>(j)] / ww : 0.0);
    t.start[static_cast<size_t>(x)] = xmin;
    t.count[static_cast<size_t>(x)] = xmax;
  }
  return t;
}

cv::Mat pil_lanczos(const cv::Mat& src, cv::Size size) {
  const int ch = src.channels();
  // Horizontal pass, then vertical, as PIL.
  Taps th = pil_coeffs(src.cols, size.width);
  cv::Mat mid(src.rows, size.width, src.type());
  for (int r = 0; r < src.rows; ++r) {
    const float* s = src.ptr<float>(r);
    float* o = mid.ptr<float>(r);
    for (int x = 0; x < size.width; ++x)
      for (int c = 0; c < ch; ++c) {
        float acc = 0.0f;
        const int st = th.start[static_cast<size_t>(x)];
        for (int j = 0; j < th.count[static_cast<size_t>(x)]; ++j)
          acc += th.w[static_cast<size_t>(x * th.ksize + j)] * s[(st + j) * ch + c];
        o[x * ch + c] = acc;
      }
  }
  Taps tv = pil_coeffs(src.rows, size.height);
  cv::Mat out(size, src.type(), cv::Scalar::all(0));
  for (int y = 0; y < size.height; ++y) {
    float* o = out.ptr<float>(y);
    const int st = tv.start[static_cast<size_t>(y)];
    for (int j = 0; j < tv.count[static_cast<size_t>(y)]; ++j) {
      const float w = tv.w[static_cast<size_t>(y * tv.ksize + j)];
      const float* s = mid.ptr<float>(st + j);
      for (int i = 0; i < size.width * ch; ++i) o[i] += w * s[i];
    }
  }
  return out;
}

}  // namespace

cv::Mat resize_image(const cv::Mat& src, cv::Size size, ResizeMethod m) {
  if (src.depth() != CV_32F) throw std::invalid_argument("resize_image: expected a float image");
  if (src.size() == size) return src.clone();
  cv::Mat out;
  switch (m) {
    case ResizeMethod::Area: cv::resize(src, out, size, 0, 0, cv::INTER_AREA); break;
    case ResizeMethod::Linear: cv::resize(src, out, size, 0, 0, cv::INTER_LINEAR); break;
    case ResizeMethod::Lanczos: out = pil_lanczos(src, size); break;
  }
  return out;
}

}  // namespace clg::data
