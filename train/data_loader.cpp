#include "train/data_loader.h"

#include <cstdlib>

#include <Eigen/LU>
#include <algorithm>
#include <iostream>
#include <numeric>
#include <opencv2/imgproc.hpp>

namespace clg::data {

namespace {

Image to_chw(const cv::Mat& m) {
  Image im;
  im.c = m.channels();
  im.h = m.rows;
  im.w = m.cols;
  im.data.resize(static_cast<size_t>(im.c) * im.h * im.w);
  const size_t plane = static_cast<size_t>(im.h) * im.w;
  for (int y = 0; y < im.h; ++y) {
    const float* row = m.ptr<float>(y);
    for (int x = 0; x < im.w; ++x)
      for (int c = 0; c < im.c; ++c)
        im.data[static_cast<size_t>(c) * plane + static_cast<size_t>(y) * im.w + x] = row[x * im.c + c];
  }
  return im;
}

}  // namespace

Eigen::Matrix4d normalized_K(const Eigen::Matrix3d& K, int width, int height) {
  Eigen::Matrix4d k = Eigen::Matrix4d::Identity();
  k.topLeftCorner<3, 3>() = K;
  k.row(0) /= width;
  k.row(1) /= height;
  return k;
}

Eigen::Matrix4d scale_K(const Eigen::Matrix4d& Kn, int width, int height, int scale) {
  Eigen::Matrix4d k = Kn;
  k.row(0) *= (width >> scale);
  k.row(1) *= (height >> scale);
  return k;
}

std::string FrameStrides::str() const {
  std::string s;
  for (int v : values) s += (s.empty() ? "" : ",") + std::to_string(v);
  return s;
}

FrameStrides FrameStrides::parse(const std::string& text, const std::string& what) {
  std::vector<int> strides;
  for (size_t start = 0; start <= text.size();) {
    size_t end = std::min(text.find(',', start), text.size());
    const std::string part = text.substr(start, end - start);
    char* stop = nullptr;
    const long v = std::strtol(part.c_str(), &stop, 10);
    if (part.empty() || *stop != '\0' || v < 1 || v > 100)
      throw DatasetError(what + ": expected a stride N or one per sequence N1,N2,... (each an integer in [1, 100]), "
                         "got '" + text + "'");
    strides.push_back(static_cast<int>(v));
    start = end + 1;
  }
  return FrameStrides(strides);
}

void to_json(nlohmann::json& j, const FrameStrides& s) {
  if (s.values.size() == 1)
    j = s.values.front();
  else
    j = s.values;
}

void from_json(const nlohmann::json& j, FrameStrides& s) {
  s.values = j.is_array() ? j.get<std::vector<int>>() : std::vector<int>{j.get<int>()};
}

namespace {

// The checks of the strides against the sequences they are for.
void check_strides(const FrameStrides& strides, const std::vector<Sequence>& seqs) {
  if (strides.values.empty()) throw DatasetError("frame stride: none given");
  for (int v : strides.values)
    if (v < 1) throw DatasetError("frame stride must be >= 1 (got " + strides.str() + ")");
  if (strides.values.size() != 1 && strides.values.size() != seqs.size()) {
    std::string names;
    for (const Sequence& q : seqs) names += (names.empty() ? "" : ", ") + q.name;
    throw DatasetError("--frame-stride " + strides.str() + " gives " + std::to_string(strides.values.size()) +
                       " strides for " + std::to_string(seqs.size()) + (seqs.size() == 1 ? " sequence (" : " sequences (") + names +
                       "): give one for all, or one per sequence in this order");
  }
}

}  // namespace

TripletDataset::TripletDataset(std::vector<Sequence> sequences, SampleOptions opts)
    : seqs_(std::move(sequences)), opts_(std::move(opts)) {
  if (opts_.height <= 0 || opts_.width <= 0 || opts_.height % 32 || opts_.width % 32)
    throw DatasetError("training size " + std::to_string(opts_.height) + "x" + std::to_string(opts_.width) +
                       " (H x W) must be positive multiples of 32");
  if (opts_.num_scales < 1 || opts_.num_scales > 6) throw DatasetError("num_scales must be in 1..6");
  check_strides(opts_.stride, seqs_);
  if (opts_.frame_ids.empty() || opts_.frame_ids[0] != 0)
    throw DatasetError("frame_ids must start with 0 (the target frame)");
  const int lo = *std::min_element(opts_.frame_ids.begin(), opts_.frame_ids.end());
  const int hi = *std::max_element(opts_.frame_ids.begin(), opts_.frame_ids.end());
  const bool only_target = lo == 0 && hi == 0;
  for (size_t s = 0; s < seqs_.size(); ++s) {
    const Sequence& q = seqs_[s];
    if (!q.temporal && !only_target)
      throw DatasetError("sequence '" + q.name + "' is a set of single images (no temporal order); it cannot give frames " +
                         "other than 0");
    const long stride = opts_.stride.of(s);
    const long first = -static_cast<long>(lo) * stride;
    const long last = static_cast<long>(q.size()) - 1 - static_cast<long>(hi) * stride;
    for (long f = first; f <= last; ++f) entries_.emplace_back(static_cast<uint32_t>(s), static_cast<uint32_t>(f));
  }
  if (entries_.empty()) {
    // A sample spans (hi - lo) strides: frames -1, 0, +1 at stride 5 are 11 frames.
    const long span = static_cast<long>(hi - lo);
    size_t longest = 0, at = 0;
    for (size_t s = 0; s < seqs_.size(); ++s)
      if (seqs_[s].size() > longest) longest = seqs_[s].size(), at = s;
    const long fitting = span > 0 ? (static_cast<long>(longest) - 1) / span : 0;
    const long stride = opts_.stride.of(at);
    throw DatasetError("no training samples: a sample needs " + std::to_string(span * stride + 1) +
                       " frames at frame stride " + std::to_string(stride) + " (--frame-stride), but the " +
                       "longest sequence has " + std::to_string(longest) + " frames" +
                       (fitting >= 1 ? "; a stride of at most " + std::to_string(fitting) + " fits"
                                     : "; no stride fits, the data needs at least " + std::to_string(span + 1) +
                                           " frames"));
  }
}

Sample TripletDataset::get(size_t index, uint64_t seed) const {
  const auto [si, fi] = entries_.at(index);
  const Sequence& seq = seqs_[si];
  const long stride = opts_.stride.of(si);
  Sample out;
  out.index = index;
  out.sequence = si;
  out.frame = fi;
  Rng rng(seed);
  out.jitter = draw_color_jitter(rng, opts_.jitter, opts_.augment ? opts_.color_aug_prob : 0.0);
  out.flipped = opts_.augment && rng.uniform() < opts_.flip_prob;

  for (int fid : opts_.frame_ids) {
    const size_t idx = static_cast<size_t>(static_cast<long>(fi) + static_cast<long>(fid) * stride);
    cv::Mat f32;
    seq.load_image(idx).convertTo(f32, CV_32FC3, 1.0 / 255.0);
    if (out.flipped) cv::flip(f32, f32, 1);
    auto& col = out.color[fid];
    auto& aug = out.color_aug[fid];
    cv::Mat level = f32;
    for (int s = 0; s < opts_.num_scales; ++s) {
      // Cascade: scale s comes from scale s-1 (spec 1.1).
      level = resize_image(level, cv::Size(opts_.width >> s, opts_.height >> s), opts_.resize);
      if (opts_.resize == ResizeMethod::Lanczos) {
        cv::min(level, 1.0, level);
        cv::max(level, 0.0, level);
      }
      col.push_back(to_chw(level));
      if (out.jitter.enabled) {
        cv::Mat j = level.clone();
        apply_color_jitter(j, out.jitter);
        aug.push_back(to_chw(j));
      } else {
        aug.push_back(col.back());
      }
    }
  }

  Eigen::Matrix4d Kn = normalized_K(seq.K, seq.width, seq.height);
  if (out.flipped && opts_.flip_cx == FlipCx::OneMinus) Kn(0, 2) = 1.0 - Kn(0, 2);
  for (int s = 0; s < opts_.num_scales; ++s) {
    Eigen::Matrix4d Ks = scale_K(Kn, opts_.width, opts_.height, s);
    if (out.flipped && opts_.flip_cx == FlipCx::PixelExact) Ks(0, 2) = (opts_.width >> s) - 1 - Ks(0, 2);
    out.K.push_back(Ks.cast<float>());
    out.inv_K.push_back(Ks.inverse().cast<float>());
  }

  if (opts_.load_depth && seq.has_depth(fi)) {
    cv::Mat d = seq.load_depth(fi);
    if (out.flipped) cv::flip(d, d, 1);
    cv::Mat r;
    // Nearest: averaging would mix invalid zeros and depth edges.
    cv::resize(d, r, cv::Size(opts_.width, opts_.height), 0, 0, cv::INTER_NEAREST);
    out.depth_gt = to_chw(r);
  }

  out.has_pose = std::all_of(opts_.frame_ids.begin(), opts_.frame_ids.end(), [&](int fid) {
    return seq.frames[static_cast<size_t>(static_cast<long>(fi) + static_cast<long>(fid) * stride)].has_pose;
  });
  if (out.has_pose) {
    Eigen::Matrix4d F = Eigen::Matrix4d::Identity();
    F(0, 0) = -1.0;
    for (int fid : opts_.frame_ids) {
      const Eigen::Matrix4d& T =
          seq.frames[static_cast<size_t>(static_cast<long>(fi) + static_cast<long>(fid) * stride)].cam_to_world;
      out.cam_to_world[fid] = out.flipped ? Eigen::Matrix4d(F * T * F) : T;
    }
  }
  return out;
}

Batch collate(const std::vector<Sample>& samples) {
  Batch b;
  if (samples.empty()) return b;
  const Sample& s0 = samples[0];
  b.n = static_cast<int>(samples.size());
  b.num_scales = static_cast<int>(s0.K.size());
  const Image& top = s0.color.begin()->second[0];
  b.height = top.h;
  b.width = top.w;
  for (const auto& [fid, v] : s0.color) b.frame_ids.push_back(fid);
  auto stack = [&](auto member, int fid, int s) {
    std::vector<float> out;
    const Image& im0 = (s0.*member).at(fid)[static_cast<size_t>(s)];
    out.reserve(im0.data.size() * samples.size());
    for (const Sample& x : samples) {
      const Image& im = (x.*member).at(fid)[static_cast<size_t>(s)];
      out.insert(out.end(), im.data.begin(), im.data.end());
    }
    return out;
  };
  for (int fid : b.frame_ids)
    for (int s = 0; s < b.num_scales; ++s) {
      b.color[{fid, s}] = stack(&Sample::color, fid, s);
      b.color_aug[{fid, s}] = stack(&Sample::color_aug, fid, s);
    }
  b.K.resize(static_cast<size_t>(b.num_scales));
  b.inv_K.resize(static_cast<size_t>(b.num_scales));
  for (const Sample& x : samples)
    for (int s = 0; s < b.num_scales; ++s)
      for (int r = 0; r < 4; ++r)
        for (int c = 0; c < 4; ++c) {
          b.K[static_cast<size_t>(s)].push_back(x.K[static_cast<size_t>(s)](r, c));
          b.inv_K[static_cast<size_t>(s)].push_back(x.inv_K[static_cast<size_t>(s)](r, c));
        }
  const bool all_depth =
      std::all_of(samples.begin(), samples.end(), [](const Sample& x) { return !x.depth_gt.data.empty(); });
  for (const Sample& x : samples) {
    b.indices.push_back(x.index);
    b.flipped.push_back(x.flipped ? 1 : 0);
    if (all_depth) b.depth_gt.insert(b.depth_gt.end(), x.depth_gt.data.begin(), x.depth_gt.data.end());
  }
  return b;
}

// ---- DataLoader ----

DataLoader::DataLoader(std::shared_ptr<const TripletDataset> ds, LoaderOptions opts) : ds_(std::move(ds)), opts_(std::move(opts)) {
  if (!ds_) throw DatasetError("DataLoader: no dataset");
  if (opts_.batch_size < 1) throw DatasetError("DataLoader: batch size must be >= 1");
  if (opts_.workers < 0) throw DatasetError("DataLoader: workers must be >= 0");
  if (opts_.prefetch < 1) opts_.prefetch = 1;
  if (opts_.drop_last && (ds_->size() + static_cast<size_t>(std::max(opts_.world, 1)) - 1) / static_cast<size_t>(std::max(opts_.world, 1)) < static_cast<size_t>(opts_.batch_size))
    throw DatasetError("DataLoader: the dataset has " + std::to_string(ds_->size()) + " samples, fewer than one batch of " +
                       std::to_string(opts_.batch_size) + " (drop_last)");
  if (opts_.world < 1 || opts_.rank < 0 || opts_.rank >= opts_.world)
    throw DatasetError("DataLoader: rank " + std::to_string(opts_.rank) + " of " + std::to_string(opts_.world));
  if (!opts_.on_skip) opts_.on_skip = [](const std::string& m) { std::cerr << "warning: " << m << "; sample skipped\n"; };
}

DataLoader::~DataLoader() { stop(); }

size_t DataLoader::share() const {
  const size_t w = static_cast<size_t>(opts_.world);
  return (ds_->size() + w - 1) / w;
}

size_t DataLoader::batches_per_epoch() const {
  const size_t n = share(), b = static_cast<size_t>(opts_.batch_size);
  return opts_.drop_last ? n / b : (n + b - 1) / b;
}

std::vector<size_t> DataLoader::epoch_order(int epoch) const {
  std::vector<size_t> order(ds_->size());
  std::iota(order.begin(), order.end(), size_t(0));
  if (opts_.shuffle) {
    Rng rng(mix_seed(opts_.seed, static_cast<uint64_t>(epoch), 0x5EEDu));
    for (size_t i = order.size(); i > 1; --i) std::swap(order[i - 1], order[rng.below(i)]);
  }
  return order;
}

void DataLoader::stop() {
  {
    std::lock_guard<std::mutex> lk(mu_);
    stopping_ = true;
  }
  cv_.notify_all();
  for (auto& t : threads_) t.join();
  threads_.clear();
  std::lock_guard<std::mutex> lk(mu_);
  stopping_ = false;
  ready_.clear();
  error_ = nullptr;
}

void DataLoader::start_epoch(int epoch) {
  stop();
  epoch_ = epoch;
  order_ = epoch_order(epoch);
  nbatches_ = batches_per_epoch();
  next_claim_ = next_out_ = 0;
  for (int i = 0; i < opts_.workers; ++i) threads_.emplace_back([this] { worker(); });
}

Batch DataLoader::build(size_t b) {
  const size_t n = order_.size(), bs = static_cast<size_t>(opts_.batch_size), w = static_cast<size_t>(opts_.world);
  std::vector<Sample> samples;
  for (size_t local = b * bs; local < std::min(share(), (b + 1) * bs); ++local) {
    // This rank's position `local` is position p of the epoch's order (one
    // process: p = local); past its end, the padding wraps to its start.
    const size_t p = local * w + static_cast<size_t>(opts_.rank);
    // A frame that cannot be decoded is reported once and replaced by the
    // next position of the epoch order: deterministic, whatever the timing.
    bool done = false;
    for (size_t k = 0; k < n && !done; ++k) {
      const size_t q = (p + k) % n;  // padding (p >= n) repeats the first positions
      try {
        samples.push_back(ds_->get(order_[q], mix_seed(opts_.seed, static_cast<uint64_t>(epoch_), q)));
        done = true;
      } catch (const FrameError& e) {
        bool fresh;
        {
          std::lock_guard<std::mutex> lk(mu_);
          fresh = skipped_.insert(e.path()).second;
        }
        if (fresh) opts_.on_skip(e.what());
      }
    }
    if (!done) throw DatasetError("no sample of the dataset can be loaded (every frame failed to decode)");
  }
  return collate(samples);
}

void DataLoader::worker() {
  for (;;) {
    size_t b;
    {
      std::unique_lock<std::mutex> lk(mu_);
      cv_.wait(lk, [&] { return stopping_ || next_claim_ >= nbatches_ || next_claim_ < next_out_ + static_cast<size_t>(opts_.prefetch); });
      if (stopping_ || next_claim_ >= nbatches_) return;
      b = next_claim_++;
    }
    try {
      Batch bt = build(b);
      std::lock_guard<std::mutex> lk(mu_);
      ready_.emplace(b, std::move(bt));
    } catch (...) {
      std::lock_guard<std::mutex> lk(mu_);
      if (!error_) error_ = std::current_exception();
    }
    cv_.notify_all();
  }
}

std::optional<Batch> DataLoader::next() {
  if (next_out_ >= nbatches_) return std::nullopt;
  if (threads_.empty()) {
    if (opts_.workers > 0) throw DatasetError("DataLoader::next: call start_epoch first");
    return build(next_out_++);
  }
  std::unique_lock<std::mutex> lk(mu_);
  cv_.wait(lk, [&] { return error_ || ready_.count(next_out_); });
  if (error_) std::rethrow_exception(error_);
  auto it = ready_.find(next_out_);
  Batch b = std::move(it->second);
  ready_.erase(it);
  ++next_out_;
  lk.unlock();
  cv_.notify_all();
  return b;
}

std::vector<std::string> DataLoader::skipped_files() const {
  std::lock_guard<std::mutex> lk(mu_);
  return {skipped_.begin(), skipped_.end()};
}

}  // namespace clg::data
