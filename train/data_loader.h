#pragma once
// Training samples (Monodepth2's data pipeline, spec 1.1) and a threaded
// loader whose order and augmentation depend only on (seed, epoch, index).
#include <Eigen/Core>
#include <nlohmann/json.hpp>
#include <condition_variable>
#include <cstdint>
#include <exception>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <set>
#include <string>
#include <thread>
#include <vector>

#include "train/augment.h"
#include "train/dataset.h"

namespace clg::data {

// IndoorDepth's cx_norm <- 1 - cx_norm (spec 1.1, the default), or the exact
// mirror of pixel coordinates u -> W-1-u, which gives cx <- W-1-cx.
enum class FlipCx { OneMinus, PixelExact };

// How far a sample's source frames lie from its target, in frames: one
// stride for every sequence, or one per sequence in the dataset's order
// (7-Scenes' 30 Hz frames at 5 beside a slower walk at 1).
struct FrameStrides {
  std::vector<int> values{1};
  FrameStrides() = default;
  FrameStrides(int stride) : values{stride} {}  // NOLINT(google-explicit-constructor): one stride for all
  explicit FrameStrides(std::vector<int> strides) : values(std::move(strides)) {}
  int of(size_t sequence) const { return values.size() == 1 ? values.front() : values.at(sequence); }
  // "5", or "5,1".
  std::string str() const;
  // "N" or "N1,N2,..." with each N in [1, 100]; errors name `what`.
  static FrameStrides parse(const std::string& text, const std::string& what);
};
// JSON: a number for one stride, an array for one per sequence.
void to_json(nlohmann::json& j, const FrameStrides& s);
void from_json(const nlohmann::json& j, FrameStrides& s);

struct SampleOptions {
  int height = 256, width = 320;  // training size (H x W), multiples of 32
  int num_scales = 4;
  std::vector<int> frame_ids{0, -1, 1};
  FrameStrides stride;  // frame i's neighbours are i +- its sequence's stride
  ResizeMethod resize = ResizeMethod::Area;
  bool augment = true;  // false: evaluation (no jitter, no flip)
  double color_aug_prob = 0.5;
  ColorJitterRanges jitter;
  double flip_prob = 0.5;
  FlipCx flip_cx = FlipCx::OneMinus;
  bool load_depth = false;  // GT depth of frame 0 at the training size (nearest)
};

// CHW float image.
struct Image {
  int c = 0, h = 0, w = 0;
  std::vector<float> data;
  float at(int ch, int y, int x) const { return data[static_cast<size_t>((ch * h + y) * w + x)]; }
};

struct Sample {
  size_t index = 0;      // dataset index
  size_t sequence = 0;   // which sequence
  size_t frame = 0;      // frame 0's position in it
  std::map<int, std::vector<Image>> color, color_aug;  // frame id -> one Image per scale
  std::vector<Eigen::Matrix4f> K, inv_K;              // per scale (spec 1.1)
  bool flipped = false;
  ColorJitterParams jitter;
  Image depth_gt;  // 1 x H x W metres when requested and available, else empty
  // Camera-to-world GT per frame id when every frame has one. A flipped sample
  // gets F*T*F (F = diag(-1,1,1,1)): the poses of the mirrored images.
  bool has_pose = false;
  std::map<int, Eigen::Matrix4d> cam_to_world;
};

class TripletDataset {
 public:
  TripletDataset(std::vector<Sequence> sequences, SampleOptions opts);
  size_t size() const { return entries_.size(); }
  const SampleOptions& options() const { return opts_; }
  const std::vector<Sequence>& sequences() const { return seqs_; }
  // Deterministic in (index, seed). Throws FrameError for an undecodable frame.
  Sample get(size_t index, uint64_t seed) const;

 private:
  std::vector<Sequence> seqs_;
  SampleOptions opts_;
  std::vector<std::pair<uint32_t, uint32_t>> entries_;  // (sequence, frame 0)
};

// Normalised intrinsics (row 0 / W, row 1 / H) as a 4x4, and per-scale K_s.
Eigen::Matrix4d normalized_K(const Eigen::Matrix3d& K, int width, int height);
Eigen::Matrix4d scale_K(const Eigen::Matrix4d& Kn, int width, int height, int scale);

// N samples stacked as NCHW float tensors.
struct Batch {
  int n = 0, height = 0, width = 0, num_scales = 0;
  std::vector<int> frame_ids;
  std::map<std::pair<int, int>, std::vector<float>> color, color_aug;  // (frame id, scale) -> N x 3 x h_s x w_s
  std::vector<std::vector<float>> K, inv_K;  // per scale, N x 4 x 4 row-major
  std::vector<float> depth_gt;               // N x 1 x H x W, empty unless every sample has one
  std::vector<size_t> indices;
  std::vector<uint8_t> flipped;
};
Batch collate(const std::vector<Sample>& samples);

struct LoaderOptions {
  int batch_size = 12;
  int workers = 2;
  // Batches built or being built ahead of the consumer (bounded queue). Two
  // keep both default workers busy; each more holds a whole batch and its
  // samples in memory (a 256x320 batch of 12: about 90 MiB each).
  int prefetch = 2;
  bool shuffle = true;
  bool drop_last = true;
  uint64_t seed = 0;
  // Data-parallel training (PyTorch's DistributedSampler): rank r of
  // `world` takes positions r, r + world, ... of each epoch's order, padded
  // at the end with the order's first positions to equal shares. A sample's
  // augmentation is seeded by (seed, epoch, position in the epoch's order),
  // never by rank: `world` ranks of batch b see what one process of batch
  // world x b sees.
  int rank = 0, world = 1;
  // Receives one message per undecodable file (default: stderr).
  std::function<void(const std::string&)> on_skip;
};

class DataLoader {
 public:
  DataLoader(std::shared_ptr<const TripletDataset> ds, LoaderOptions opts);
  ~DataLoader();
  DataLoader(const DataLoader&) = delete;
  DataLoader& operator=(const DataLoader&) = delete;

  size_t batches_per_epoch() const;
  // Positions of each epoch's order that this rank takes (its share).
  size_t share() const;
  // Dataset order of an epoch (a seeded permutation when shuffling).
  std::vector<size_t> epoch_order(int epoch) const;
  // Starts (or restarts) the workers on `epoch`.
  void start_epoch(int epoch);
  // The next batch in order; nullopt at the end of the epoch. Rethrows a
  // worker's fatal error (e.g. no sample of the dataset can be decoded).
  std::optional<Batch> next();
  std::vector<std::string> skipped_files() const;

 private:
  void stop();
  void worker();
  Batch build(size_t b);

  std::shared_ptr<const TripletDataset> ds_;
  LoaderOptions opts_;
  int epoch_ = 0;
  std::vector<size_t> order_;
  size_t nbatches_ = 0;

  mutable std::mutex mu_;
  std::condition_variable cv_;
  size_t next_claim_ = 0, next_out_ = 0;
  std::map<size_t, Batch> ready_;
  std::exception_ptr error_;
  bool stopping_ = false;
  std::set<std::string> skipped_;
  std::vector<std::thread> threads_;
};

}  // namespace clg::data
