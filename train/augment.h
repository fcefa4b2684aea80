#pragma once
// Training-time image operations: a portable seeded RNG, Monodepth2's colour
// jitter (torchvision ColorJitter semantics on float tensors), and the resize
// methods for the scale pyramid.
#include <array>
#include <cstdint>
#include <opencv2/core.hpp>
#include <string>

namespace clg::data {

// splitmix64-seeded xoshiro256**: the same stream on every platform and
// compiler (the std:: distributions are implementation-defined).
class Rng {
 public:
  explicit Rng(uint64_t seed);
  uint64_t next();
  double uniform();                        // [0, 1)
  double uniform(double lo, double hi);    // [lo, hi)
  uint64_t below(uint64_t n);              // [0, n), unbiased
 private:
  uint64_t s_[4];
};

// Combines seed parts (seed, epoch, index, ...) into one well-mixed seed.
uint64_t mix_seed(uint64_t a, uint64_t b, uint64_t c = 0, uint64_t d = 0);

struct ColorJitterRanges {
  double brightness = 0.2;  // factor ~ U[1-b, 1+b]
  double contrast = 0.2;
  double saturation = 0.2;
  double hue = 0.1;         // shift ~ U[-h, h]
};

struct ColorJitterParams {
  bool enabled = false;
  std::array<int, 4> order{0, 1, 2, 3};  // 0 brightness, 1 contrast, 2 saturation, 3 hue
  double brightness = 1.0, contrast = 1.0, saturation = 1.0, hue = 0.0;
};

// One draw per sample: the permutation first, then b, c, s, h, as
// torchvision's ColorJitter.get_params; enabled with probability `prob`.
ColorJitterParams draw_color_jitter(Rng& rng, const ColorJitterRanges& r, double prob);

// In place on CV_32FC3 RGB in [0, 1]; the exact formulas of torchvision's
// tensor functional (adjust_brightness/contrast/saturation/hue).
void apply_color_jitter(cv::Mat& rgb, const ColorJitterParams& p);
void adjust_brightness(cv::Mat& rgb, double f);
void adjust_contrast(cv::Mat& rgb, double f);  // blends with the mean of the grayscale image
void adjust_saturation(cv::Mat& rgb, double f);
void adjust_hue(cv::Mat& rgb, double shift);   // HSV round trip, h = (h + shift) mod 1

// [DECISION] area by default (the issue asks for it); Monodepth2 uses PIL's
// antialiased Lanczos, reproduced by `lanczos`.
enum class ResizeMethod { Area, Lanczos, Linear };
ResizeMethod parse_resize_method(const std::string& name);  // "area" | "lanczos" | "linear"
std::string resize_method_name(ResizeMethod m);
// CV_32FC3 (or CV_32FC1) resize to `size` with the given method.
cv::Mat resize_image(const cv::Mat& src, cv::Size size, ResizeMethod m);

}  // namespace clg::data
