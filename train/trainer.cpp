#include "train/trainer.h"

#include <malloc.h>
#include <unistd.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "graph/autodiff.h"
#include "runtime/cl_error.h"
#include "graph/executor.h"
#include "graph/plan.h"
#include "graph/safetensors.h"
#include "train/data_loader.h"
#include "train/distributed.h"
#include "train/eval_io.h"
#include "train/evaluate.h"
#include "train/memory_report.h"
#include "train/predictor.h"
#include "train/run_log.h"
#include "train/synthetic_scene.h"
#include "train/weights_file.h"

namespace clg {

std::atomic<bool> g_stop_training{false};

namespace {

// Every training setting but the model's, by its configuration key: one list
// that both to_json and from_json walk, so a new setting is added once.
template <typename Options, typename Visit>
void for_each_setting(Options& o, Visit&& visit) {
  visit("data", o.data);
  visit("format", o.format);
  visit("frame_stride", o.frame_stride);
  visit("synthetic_frames", o.synthetic_frames);
  visit("val_split", o.val_split);
  visit("synthetic_val_frames", o.synthetic_val_frames);
  visit("val_every", o.val_every);
  visit("warmup_steps", o.warmup_steps);
  visit("cosine_decay", o.cosine_decay);
  visit("cosine_floor", o.cosine_floor);
  visit("pose_only_steps", o.pose_only_steps);
  visit("init", o.init);
  visit("dump_dir", o.dump_dir);
  visit("loader_workers", o.loader_workers);
  visit("keep_intermediates", o.keep_intermediates);
  visit("epochs", o.epochs);
  visit("lr_drop_epoch", o.lr_drop_epoch);
  visit("lr", o.lr);
  visit("lr_gamma", o.lr_gamma);
  visit("steps", o.steps);
  visit("checkpoint_every", o.checkpoint_every);
  visit("out_dir", o.out_dir);
  visit("evaluate", o.evaluate);
  visit("eval_frames", o.eval_frames);
  visit("seed", o.seed);
  visit("sync_bn", o.sync_bn);
}

// The model's settings from `v` over those of `base`; an unknown key throws.
models::MonoIndoorConfig model_from_json(const nlohmann::json& v, const models::MonoIndoorConfig& base) {
  nlohmann::json m = base.to_json();
  for (auto mi = v.begin(); mi != v.end(); ++mi) {
    if (!m.contains(mi.key())) throw Error("unknown model setting '" + mi.key() + "'");
    m[mi.key()] = mi.value();
  }
  return models::MonoIndoorConfig::from_json(m);
}

}  // namespace

nlohmann::json TrainOptions::to_json() const {
  nlohmann::json j = {{"model", model.to_json()}};
  for_each_setting(*this, [&](const char* key, const auto& value) { j[key] = value; });
  return j;
}

TrainOptions TrainOptions::from_json(const nlohmann::json& j, TrainOptions o) {
  if (!j.is_object()) throw Error("training configuration must be a JSON object");
  for (auto it = j.begin(); it != j.end(); ++it) {
    const std::string& k = it.key();
    try {
      if (k == "model") {
        o.model = model_from_json(it.value(), o.model);
        continue;
      }
      bool known = false;
      for_each_setting(o, [&](const char* key, auto& field) {
        if (k != key) return;
        known = true;
        field = it.value().get<std::decay_t<decltype(field)>>();
      });
      if (!known) throw Error("unknown training setting '" + k + "'");
    } catch (const nlohmann::json::exception& e) {
      throw Error("training setting '" + k + "' has the wrong type: " + e.what());
    }
  }
  return o;
}

namespace {

data::SyntheticOptions synthetic_options(const TrainOptions& o, int walk) {
  data::SyntheticOptions so;
  so.frames = walk == 0 ? o.synthetic_frames : o.synthetic_val_frames;
  so.height = static_cast<int>(o.model.height);
  so.width = static_cast<int>(o.model.width);
  so.seed = o.seed + 1;
  so.walk = walk;
  return so;
}

// The training sequences, and in *val the held-out ones (o.val_split).
std::vector<data::Sequence> open_training_data(const TrainOptions& o, std::vector<data::Sequence>* val) {
  val->clear();
  if (o.data == "synthetic") {
    std::vector<data::Sequence> train = {data::make_synthetic_sequence(synthetic_options(o, 0))};
    if (o.val_split == "auto") {
      *val = {data::make_synthetic_sequence(synthetic_options(o, 1))};
      return train;
    }
    return split_validation(std::move(train), o.val_split, val);
  }
  data::ReaderOptions ro;
  ro.format = data::parse_format(o.format);
  return split_validation(data::open_dataset(o.data, ro), o.val_split == "auto" ? "none" : o.val_split, val);
}

std::string format_duration(double s) {
  char buf[32];
  int t = static_cast<int>(s + 0.5);
  std::snprintf(buf, sizeof buf, "%d:%02d:%02d", t / 3600, t / 60 % 60, t % 60);
  return buf;
}

// The input frame, its predicted disparity and, where the frame has one,
// the ground truth's (1 / depth), side by side at the network's size.
void write_depth_picture(const std::string& path, Predictor& model, const data::Sequence& seq, size_t frame) {
  const cv::Mat rgb = seq.load_image(frame);
  auto pred = model.depth(rgb);
  std::vector<cv::Mat> panels(1);
  cv::resize(rgb, panels[0], pred.disp.size(), 0, 0, cv::INTER_AREA);
  panels.push_back(data::colormap_disparity(pred.disp));
  if (seq.has_depth(frame)) {
    cv::Mat gt, gt_disp;
    cv::resize(seq.load_depth(frame), gt, pred.disp.size(), 0, 0, cv::INTER_NEAREST);
    gt_disp = cv::Mat::zeros(gt.size(), CV_32F);
    for (int r = 0; r < gt.rows; ++r)
      for (int c = 0; c < gt.cols; ++c)
        if (gt.at<float>(r, c) > 0) gt_disp.at<float>(r, c) = 1.0f / gt.at<float>(r, c);
    panels.push_back(data::colormap_disparity(gt_disp));
  }
  for (cv::Mat& m : panels)
    if (m.type() != panels[0].type()) m.convertTo(m, panels[0].type());
  cv::Mat all, bgr;
  cv::hconcat(panels, all);
  if (all.rows < 160) cv::resize(all, all, cv::Size(), 2.0, 2.0, cv::INTER_NEAREST);
  cv::cvtColor(all, bgr, cv::COLOR_RGB2BGR);
  data::write_image(path, bgr);
}

// Spread of the predicted disparity over a frame (coefficient of
// variation): near zero, the network predicts one depth everywhere, the
// collapse that self-supervision falls into when it explains the motion by
// rotation alone (everything infinitely far).
double disparity_spread(Predictor& model, const cv::Mat& rgb) {
  cv::Scalar mean, sd;
  cv::meanStdDev(model.depth(rgb).disp, mean, sd);
  return mean[0] > 0 ? sd[0] / mean[0] : 0.0;
}

double parse_fraction(const std::string& spec, bool* ok) {
  char* end = nullptr;
  const double f = std::strtod(spec.c_str(), &end);
  *ok = end && *end == '\0' && !spec.empty() && f > 0 && f < 1;
  return f;
}

}  // namespace

namespace {

// "last:N" (every sequence) or "last:N1,N2,..." (one count per sequence, in
// the order the dataset lists them); empty when spec is not of that form.
std::vector<long> parse_last_counts(const std::string& spec) {
  std::vector<long> counts;
  if (spec.rfind("last:", 0) != 0) return counts;
  const char* p = spec.c_str() + 5;
  for (;;) {
    char* end = nullptr;
    const long n = std::strtol(p, &end, 10);
    if (end == p || n < 1) return {};
    counts.push_back(n);
    if (*end == '\0') return counts;
    if (*end != ',') return {};
    p = end + 1;
  }
}

}  // namespace

std::vector<data::Sequence> split_validation(std::vector<data::Sequence> seqs, const std::string& spec,
                                             std::vector<data::Sequence>* val) {
  val->clear();
  if (spec == "none") return seqs;
  bool fraction_ok = false;
  const double fraction = parse_fraction(spec, &fraction_ok);
  const std::vector<long> last = parse_last_counts(spec);
  if (!fraction_ok && last.empty())
    throw Error("--val-split '" + spec +
                "': expected none, auto, last:N (N >= 1), last:N1,N2,... (one count per sequence) or a fraction in (0, 1)");
  if (last.size() > 1 && last.size() != seqs.size()) {
    std::string names;
    for (const auto& s : seqs) names += (names.empty() ? "" : ", ") + s.name;
    throw Error("--val-split '" + spec + "': " + std::to_string(last.size()) + " counts for " +
                std::to_string(seqs.size()) + " sequence(s) (" + names + ")");
  }
  for (size_t k = 0; k < seqs.size(); ++k) {
    data::Sequence& s = seqs[k];
    const size_t n = s.size();
    const size_t held = !last.empty() ? static_cast<size_t>(last[last.size() > 1 ? k : 0])
                                      : static_cast<size_t>(std::lround(fraction * static_cast<double>(n)));
    // Training needs triplets (3 frames) on its side of the split.
    if (held < 1 || held + 3 > n)
      throw Error("--val-split '" + spec + "': sequence " + s.name + " has " + std::to_string(n) +
                  " frames, which leaves no training triplets beside " + std::to_string(held) + " held-out frames");
    data::Sequence v = s;
    v.name += " (held out)";
    v.frames.assign(s.frames.end() - static_cast<std::ptrdiff_t>(held), s.frames.end());
    s.frames.resize(n - held);
    val->push_back(std::move(v));
  }
  return seqs;
}

double learning_rate(const TrainOptions& o, int64_t step, int epoch, int64_t total_steps) {
  double lr = o.lr * (epoch >= o.lr_drop_epoch ? o.lr_gamma : 1.0);
  if (o.warmup_steps > 0 && step < o.warmup_steps) return lr * static_cast<double>(step) / o.warmup_steps;
  if (o.cosine_decay && total_steps > o.warmup_steps) {
    const double t = std::clamp(static_cast<double>(step - o.warmup_steps) / static_cast<double>(total_steps - o.warmup_steps), 0.0, 1.0);
    lr *= o.cosine_floor + (1.0 - o.cosine_floor) * 0.5 * (1.0 + std::cos(M_PI * t));
  }
  return lr;
}

ParamGroup depth_parameter_group() { return {"depth", models::depth_parameter_prefixes()}; }

double depth_learning_rate(const TrainOptions& o, int64_t step, double lr) {
  if (step <= o.pose_only_steps) return 0.0;
  if (o.warmup_steps <= 0) return lr;
  return lr * std::min(1.0, static_cast<double>(step - o.pose_only_steps) / o.warmup_steps);
}

namespace {

struct PlotSeries {
  const char* key;
  cv::Scalar colour;
  std::vector<std::pair<double, double>> points;  // (step, log10 value)
};

// Trailing mean over `window` points: the per-step losses are noisy (one
// batch each), the trend is what the reader looks for.
std::vector<std::pair<double, double>> moving_average(const std::vector<std::pair<double, double>>& pts, size_t window) {
  std::vector<std::pair<double, double>> out;
  double sum = 0;
  for (size_t i = 0; i < pts.size(); ++i) {
    sum += pts[i].second;
    if (i >= window) sum -= pts[i - window].second;
    out.emplace_back(pts[i].first, sum / static_cast<double>(std::min(i + 1, window)));
  }
  return out;
}

}  // namespace

void plot_losses(const std::string& path, const std::vector<nlohmann::json>& records) {
  const int W = 900, H = 420, L = 70, R = 20, T = 30, B = 50;
  cv::Mat img(H, W, CV_8UC3, cv::Scalar(255, 255, 255));
  std::vector<PlotSeries> series = {{"loss", {40, 40, 200}, {}},
                                    {"photometric", {200, 120, 30}, {}},
                                    {"consistency", {40, 160, 40}, {}},
                                    {"smoothness", {160, 40, 160}, {}},
                                    {"val_abs_rel", {0, 0, 0}, {}}};
  double lo = INFINITY, hi = -INFINITY, s0 = INFINITY, s1 = -INFINITY;
  for (const auto& r : records)
    for (auto& s : series)
      if (r.contains(s.key) && r[s.key].is_number() && r[s.key].get<double>() > 0 &&
          std::isfinite(r[s.key].get<double>())) {
        const double step = r.value("step", 0.0), v = std::log10(r[s.key].get<double>());
        s.points.emplace_back(step, v);
        lo = std::min(lo, v), hi = std::max(hi, v), s0 = std::min(s0, step), s1 = std::max(s1, step);
      }
  if (!std::isfinite(lo)) lo = -1, hi = 0, s0 = 0, s1 = 1;
  if (hi - lo < 1e-6) hi = lo + 1;
  if (s1 - s0 < 1) s1 = s0 + 1;
  cv::rectangle(img, {L, T}, {W - R, H - B}, cv::Scalar(180, 180, 180));
  auto px = [&](double step, double lv) {
    return cv::Point(static_cast<int>(L + (W - L - R) * (step - s0) / (s1 - s0)),
                     static_cast<int>((H - B) - (H - T - B) * (lv - lo) / (hi - lo)));
  };
  for (int d = static_cast<int>(std::floor(lo)); d <= static_cast<int>(std::ceil(hi)); ++d) {
    if (d < lo || d > hi) continue;
    cv::line(img, px(s0, d), px(s1, d), cv::Scalar(230, 230, 230));
    cv::putText(img, "1e" + std::to_string(d), px(s0, d) + cv::Point(-60, 4), cv::FONT_HERSHEY_SIMPLEX, 0.4,
                cv::Scalar(90, 90, 90));
  }
  int legend = 0;
  for (const auto& s : series) {
    if (s.points.empty()) continue;
    auto polyline = [&](const std::vector<std::pair<double, double>>& pts, const cv::Scalar& c, int width) {
      std::vector<cv::Point> p;
      for (const auto& [x, y] : pts) p.push_back(px(x, y));
      cv::polylines(img, p, false, c, width, cv::LINE_AA);
      if (p.size() == 1) cv::circle(img, p[0], 3, c, cv::FILLED);
    };
    const bool per_step = std::string(s.key) != "val_abs_rel";
    if (per_step) {
      // The raw curve faint, its moving average (a twentieth of the run) bold.
      polyline(s.points, s.colour * 0.35 + cv::Scalar(165, 165, 165), 1);
      polyline(moving_average(s.points, std::max<size_t>(1, s.points.size() / 20)), s.colour, 2);
    } else {
      polyline(s.points, s.colour, 2);
      for (const auto& [x, y] : s.points) cv::circle(img, px(x, y), 3, s.colour, cv::FILLED);
    }
    cv::putText(img, per_step ? s.key : "held-out abs_rel", {L + 10 + 130 * legend++, T - 10},
                cv::FONT_HERSHEY_SIMPLEX, 0.5, s.colour, 1, cv::LINE_AA);
  }
  cv::putText(img, "step " + std::to_string(static_cast<int64_t>(s0)), {L, H - B + 20}, cv::FONT_HERSHEY_SIMPLEX, 0.45,
              {90, 90, 90});
  cv::putText(img, "step " + std::to_string(static_cast<int64_t>(s1)), {W - R - 90, H - B + 20},
              cv::FONT_HERSHEY_SIMPLEX, 0.45, {90, 90, 90});
  cv::putText(img, "log scale; bold: moving average", {W / 2 - 120, H - 12}, cv::FONT_HERSHEY_SIMPLEX, 0.5,
              {60, 60, 60});
  data::write_image(path, img);
}

bool kept_intermediates_fit(const models::MonoIndoorConfig& cfg, uint64_t device_bytes, uint64_t max_alloc_bytes) {
  Graph g;
  g.options().keep_intermediates = true;
  auto nets = models::make_monoindoor_nets(g, cfg);
  auto in = models::make_monoindoor_inputs(g, cfg);
  auto step = models::build_monoindoor_step(g, nets, in);
  backward(step.loss);
  std::vector<int> outs = {step.loss.id()};
  MemoryPlan plan = plan_memory(g, schedule_nodes(g, outs), outs, 256);
  double params = 0;
  for (const Tensor& p : g.params(false)) params += static_cast<double>(p.numel() * dtype_size(p.dtype()));
  double need = static_cast<double>(plan.arena_bytes + plan.grad_bytes) + 3 * params;
  // (The executor adds kReadSlackBytes to each arena.)
  bool buffers_fit = max_alloc_bytes == 0 || (plan.arena_bytes + kReadSlackBytes <= max_alloc_bytes &&
                                              plan.grad_bytes + kReadSlackBytes <= max_alloc_bytes);
  return buffers_fit && need <= 0.8 * static_cast<double>(device_bytes);
}

namespace {

// Hands the heap's free pages back to the system. The compile's host copies
// of the initial weights (drawn on several threads, so in their malloc
// arenas) and the first step's kernel code generation (LLVM) leave about
// 100 MiB free but resident that glibc does not return by itself; the
// activation arena's pages are touched after them, so they would add to
// the run's peak.
void release_free_heap() {
#ifdef __GLIBC__
  malloc_trim(0);
#endif
}

// The input tensors of a step from a batch.
void set_step_inputs(Executable& exe, const models::MonoIndoorInputs& in, const data::Batch& b, int64_t step) {
  for (int f = 0; f < 3; ++f) {
    const int id = f == 0 ? 0 : f == 1 ? -1 : 1;
    exe.set_input(in.color[static_cast<size_t>(f)], b.color.at({id, 0}));
    exe.set_input(in.color_aug[static_cast<size_t>(f)], b.color_aug.at({id, 0}));
  }
  for (int s = 1; s < 4; ++s) exe.set_input(in.target_scaled[static_cast<size_t>(s)], b.color.at({0, s}));
  exe.set_input(in.K, b.K[0]);
  exe.set_input(in.inv_K, b.inv_K[0]);
  exe.set_input(in.step, std::vector<double>{static_cast<double>(step)});
}

// Copies the model tensors of a weights file into the store, none of its
// optimizer state: a start, not a resume. Shapes are checked before
// anything is written; attention tables of another resolution are resampled.
// The model's parameters and BatchNorm statistics from `path`; returns how
// many it held and (in *model_tensors) how many the model has, the
// optimizer's state left out of both.
size_t init_weights(const std::string& path, StateStore& store, std::ostream& out, size_t* model_tensors) {
  const SafeTensors st = read_safetensors(path);
  std::vector<std::string> names;
  for (const std::string& name : store.names())
    if (name.rfind("optimizer.", 0) != 0) names.push_back(name);
  const TensorLoad load = load_tensors(st, path, store, names);
  if (load.missing.size() == names.size()) throw Error(path + ": none of its tensors are tensors of this model (--init)");
  for (const std::string& r : load.resampled) out << "note: --init resampled " << r << "\n";
  *model_tensors = names.size();
  return names.size() - load.missing.size();
}

// One step's inputs under the graph's input names, for tools/side_by_side.py.
void dump_step_inputs(const std::string& path, const models::MonoIndoorInputs& in, const data::Batch& b) {
  SafeTensors st;
  auto put = [&](const Tensor& t, const std::vector<float>& v) {
    st.tensors[t.name()] = StoredTensor::from_doubles(std::vector<double>(v.begin(), v.end()), t.shape(), DType::F32);
  };
  for (int f = 0; f < 3; ++f) {
    const int id = f == 0 ? 0 : f == 1 ? -1 : 1;
    put(in.color[static_cast<size_t>(f)], b.color.at({id, 0}));
    put(in.color_aug[static_cast<size_t>(f)], b.color_aug.at({id, 0}));
  }
  for (int s = 1; s < 4; ++s) put(in.target_scaled[static_cast<size_t>(s)], b.color.at({0, s}));
  put(in.K, b.K[0]);
  put(in.inv_K, b.inv_K[0]);
  write_safetensors(path, st);
}

// A training run: the data, the compiled step, its state and its logs.
class TrainingRun {
 public:
  TrainingRun(Runtime& rt, const TrainOptions& o, std::ostream& out);
  TrainResult run();

 private:
  void start_from_files();
  EvalReport score(bool baseline);
  void score_before_training();
  void score_validation();
  void print_plan(int64_t total, int64_t per_epoch);
  void print_progress(int64_t total, double elapsed);
  void step(const data::Batch& b);
  void watch_for_collapse(double smoothness);
  void save(const std::string& why);
  void finish();
  void broadcast_state();

  Runtime& rt_;
  const TrainOptions& o_;
  std::ostream& out_;
  std::vector<data::Sequence> seqs_, val_;
  std::shared_ptr<data::TripletDataset> ds_;
  std::unique_ptr<data::DataLoader> loader_;
  Graph g_;
  std::optional<models::MonoIndoorInputs> in_;
  std::optional<models::MonoIndoorStep> step_;
  std::unique_ptr<Optimizer> opt_;
  StateStore store_;
  std::unique_ptr<Executable> exe_;
  std::unique_ptr<dist::GradientReducer> reducer_;
  const dist::Job& job_ = dist::job();
  bool writer_ = job_.rank == 0;  // rank 0 writes the logs, pictures and checkpoints
  bool stop_ = false;             // every rank's: a rank was asked to stop
  int64_t replicas_checked_ = 0;  // steps after which dist::check_replicas() found every rank alike
  std::unique_ptr<Predictor> predictor_;
  std::vector<std::string> names_;
  RunLog log_;
  std::vector<nlohmann::json> records_;
  TrainResult res_;
  int64_t done_ = 0, run_steps_ = 0, flat_smoothness_steps_ = 0, total_steps_ = 0;
  int epoch_ = 0;
  size_t batch_in_epoch_ = 0;
  int64_t saved_step_ = -1;  // the step of the checkpoint this run last wrote
  bool collapse_reported_ = false;
};

TrainingRun::TrainingRun(Runtime& rt, const TrainOptions& o, std::ostream& out)
    : rt_(rt), o_(o), out_(out), store_(rt) {
  const auto& cfg = o.model;
  cfg.validate();
  if (o.warmup_steps < 0 || o.val_every < 0 || o.pose_only_steps < 0)
    throw Error("train: --warmup-steps, --val-every and --pose-only-steps must be >= 0");
  if (writer_) std::filesystem::create_directories(o.out_dir);
  seqs_ = open_training_data(o, &val_);
  data::SampleOptions so;
  so.height = static_cast<int>(cfg.height);
  so.width = static_cast<int>(cfg.width);
  so.num_scales = 4;
  so.stride = o.frame_stride;
  ds_ = std::make_shared<data::TripletDataset>(seqs_, so);
  if (ds_->size() < static_cast<size_t>(cfg.batch))
    throw Error(o.data + ": " + std::to_string(ds_->size()) + " frame triplets, fewer than one batch of " +
                std::to_string(cfg.batch));
  data::LoaderOptions lo;
  lo.batch_size = static_cast<int>(cfg.batch);
  lo.workers = o.loader_workers;
  lo.prefetch = std::max(1, o.loader_workers);  // one batch in flight per worker
  lo.seed = o.seed;
  lo.rank = job_.rank;
  lo.world = job_.size;
  if (ds_->size() < static_cast<size_t>(job_.size))
    throw Error(o.data + ": " + std::to_string(ds_->size()) + " frame triplets, fewer than the job's " +
                std::to_string(job_.size) + " ranks");
  lo.on_skip = [&out](const std::string& m) { out << "warning: skipped " << m << "\n"; };
  loader_ = std::make_unique<data::DataLoader>(ds_, lo);

  g_.options().keep_intermediates =
      o.keep_intermediates && kept_intermediates_fit(cfg, rt.device().global_mem_bytes, rt.device().max_alloc_bytes);
  if (o.keep_intermediates && !g_.options().keep_intermediates)
    out << "note: the step with kept intermediates would not fit in the device's "
        << rt.device().global_mem_bytes / (1 << 20) << " MiB (or its buffers of at most "
        << rt.device().max_alloc_bytes / (1 << 20) << " MiB); training as with --low-memory\n";
  g_.options().sync_batch_norm = o.sync_bn && job_.active();
  auto nets = models::make_monoindoor_nets(g_, cfg);
  in_ = models::make_monoindoor_inputs(g_, cfg);
  step_ = models::build_monoindoor_step(g_, nets, *in_);
  auto grads = backward(step_->loss);
  OptimizerConfig oc{"adam", o.lr};
  if (o.pose_only_steps > 0) oc.groups.push_back(depth_parameter_group());
  opt_ = std::make_unique<Optimizer>(oc);
  opt_->build(g_, grads);
  std::vector<Tensor> outs = {step_->loss, step_->photometric, step_->smoothness};
  if (step_->consistency.valid()) outs.push_back(step_->consistency);
  CompileOptions co;
  co.outputs = outs;
  exe_ = std::make_unique<Executable>(rt, g_, store_, co);
  res_.compile_seconds = exe_->compile_seconds();
  names_ = store_.names();
  if (job_.active()) reducer_ = std::make_unique<dist::GradientReducer>(rt, *exe_, g_);
  // Rank 0 reads --init or --resume; every rank starts from its state.
  if (writer_) start_from_files();
  broadcast_state();
  release_free_heap();
  if (writer_ && !o.dump_dir.empty()) {
    std::filesystem::create_directories(o.dump_dir);
    std::vector<std::string> model_names;
    for (const std::string& n : names_)
      if (n.rfind("optimizer.", 0) != 0) model_names.push_back(n);
    save_state(o.dump_dir + "/initial.safetensors", store_, model_names, {{"format", "clgraph-weights-1"}});
    std::ofstream(o.dump_dir + "/config.json") << o.model.to_json().dump(2) << "\n";
  }
  res_.eval_frames = val_.empty() ? "training frames (no held-out split)"
                                  : std::to_string(val_.size()) + " held-out sequence(s) (" + val_.front().name + ", " +
                                        std::to_string(val_.front().size()) + " frames), never trained on";
  if (!writer_) return;
  log_.open(o.out_dir + "/log.jsonl", o.resume.empty() ? -1 : done_);
}

// --resume continues a checkpoint exactly; --init only takes its weights.
void TrainingRun::start_from_files() {
  if (!o_.resume.empty() && !o_.init.empty()) throw Error("train: --resume and --init exclude each other");
  if (!o_.init.empty()) {
    size_t model_tensors = 0;
    const size_t loaded = init_weights(o_.init, store_, out_, &model_tensors);
    out_ << "initialised " << loaded << " of the model's " << model_tensors << " tensors from " << o_.init
         << (loaded < model_tensors ? " (the rest keep their random initialisation" : " (")
         << (loaded < model_tensors ? "; " : "") << "optimizer state starts afresh)\n";
    return;
  }
  if (o_.resume.empty()) return;
  std::map<std::string, std::string> meta;
  load_state(o_.resume, store_, true, &meta);
  if (!meta.count("config")) throw Error(o_.resume + ": not a training checkpoint (no config); use --init for weights");
  auto saved = nlohmann::json::parse(meta.at("config"));
  const auto cfg = o_.model.to_json();
  for (auto it = saved["model"].begin(); it != saved["model"].end(); ++it)
    if (cfg.value(it.key(), nlohmann::json()) != it.value())
      throw Error(o_.resume + ": was trained with model setting " + it.key() + " = " + it.value().dump() +
                  ", this run has " + cfg[it.key()].dump());
  done_ = std::stoll(meta.at("step"));
  epoch_ = std::stoi(meta.at("epoch"));
  batch_in_epoch_ = std::stoull(meta.at("batch"));
  if (o_.steps > 0 && o_.steps <= done_)
    throw Error("train: " + o_.resume + " is at step " + std::to_string(done_) + " and --steps " +
                std::to_string(o_.steps) + " ends there: nothing is left to train (give --steps above " +
                std::to_string(done_) + " to continue)");
  if (o_.steps == 0 && epoch_ >= o_.epochs)
    throw Error("train: " + o_.resume + " is in epoch " + std::to_string(epoch_) + " and --epochs " +
                std::to_string(o_.epochs) + " ends before it: nothing is left to train (give --epochs above " +
                std::to_string(epoch_) + " or --steps above " + std::to_string(done_) + ")");
  // A checkpoint of a job of another size: the same samples of the epoch
  // are done, in this job's global batches.
  if (meta.count("samples")) {
    const size_t global = static_cast<size_t>(o_.model.batch) * static_cast<size_t>(job_.size);
    const size_t samples = std::stoull(meta.at("samples"));
    batch_in_epoch_ = samples / global;
    if (meta.count("ranks") && meta.at("ranks") != std::to_string(job_.size))
      out_ << "note: " << o_.resume << " was written by a job of " << meta.at("ranks") << " rank(s); this one has "
           << job_.size << ": it continues from the same weights and optimizer state at sample " << samples
           << " of epoch " << epoch_ << (samples % global ? " (rounded down to a whole global batch)" : "") << "\n";
  }
  out_ << "resumed " << o_.resume << " at step " << done_ << " (epoch " << epoch_ << ", batch " << batch_in_epoch_
       << ")\n";
}

// One model: rank 0's weights, batch norm statistics and (on resume)
// optimizer state and position in the data, on every rank.
void TrainingRun::broadcast_state() {
  if (!job_.active()) return;
  const nlohmann::json pos = dist::broadcast_json({{"done", done_}, {"epoch", epoch_}, {"batch", batch_in_epoch_}});
  done_ = pos["done"].get<int64_t>(), epoch_ = pos["epoch"].get<int>(), batch_in_epoch_ = pos["batch"].get<size_t>();
  dist::broadcast_tensors(store_, names_);
}

// The held-out frames where there are any, else the training frames.
EvalReport TrainingRun::score(bool baseline) {
  if (!predictor_) predictor_ = std::make_unique<Predictor>(rt_, store_, o_.model);
  EvalOptions eo;
  eo.max_frames = o_.eval_frames;
  eo.constant_baseline = baseline;
  return evaluate(*predictor_, val_.empty() ? std::vector<data::Sequence>{seqs_.front()} : val_, eo);
}

void TrainingRun::score_validation() {
  const EvalReport rep = score(false);
  nlohmann::json rec = {{"step", done_}, {"val_abs_rel", rep.depth.abs_rel}, {"val_delta1", rep.depth.a1}};
  if (rep.has_pose) rec["val_ate_m"] = rep.ate.rmse;
  log_.append(rec);
  records_.push_back(rec);
  out_ << "held-out frames at step " << done_ << ": abs_rel " << rep.depth.abs_rel << ", delta1 " << rep.depth.a1
       << "\n";
}

void TrainingRun::save(const std::string& why) {
  dist::average_running_statistics(store_, names_);
  if (!writer_) return;
  // The end of a run whose last step wrote one: 430 MB need not go twice.
  if (saved_step_ == done_) {
    out_ << "checkpoint (" << why << "): " << res_.checkpoint << " at step " << done_ << " (written at this step)\n";
    return;
  }
  save_state(o_.out_dir + "/checkpoint.safetensors", store_, names_,
             {{"format", "clgraph-checkpoint-1"},
              {"step", std::to_string(done_)},
              {"epoch", std::to_string(epoch_)},
              {"batch", std::to_string(batch_in_epoch_)},
              {"samples", std::to_string(batch_in_epoch_ * static_cast<size_t>(o_.model.batch) *
                                         static_cast<size_t>(job_.size))},
              {"ranks", std::to_string(job_.size)},
              {"config", o_.to_json().dump()}});
  res_.checkpoint = o_.out_dir + "/checkpoint.safetensors";
  // Beside it, what eval and infer need: a third of the size, no moments.
  save_inference_weights(o_.out_dir + "/weights.safetensors", store_, o_.model,
                         {{"step", std::to_string(done_)}, {"epoch", std::to_string(epoch_)}});
  saved_step_ = done_;
  out_ << "checkpoint (" << why << "): " << res_.checkpoint << " at step " << done_ << " (inference weights: "
       << o_.out_dir << "/weights.safetensors)\n";
}

// The smoothness term is exactly zero only where the disparity is constant
// over every image: the collapse to one depth everywhere. Said once.
void TrainingRun::watch_for_collapse(double smoothness) {
  flat_smoothness_steps_ = smoothness < 1e-6 ? flat_smoothness_steps_ + 1 : 0;
  if (flat_smoothness_steps_ < 10 || collapse_reported_) return;
  collapse_reported_ = true;
  const std::string w = "the predicted disparity is constant over every image (smoothness " + std::to_string(smoothness) +
                        " for 10 steps from step " + std::to_string(done_ - 9) +
                        "): the network has collapsed to one depth everywhere; try a lower --lr, --warmup-steps, "
                        "or data with more translation between frames (--frame-stride)";
  res_.warnings.push_back(w);
  out_ << "warning: " << w << "\n";
}

void TrainingRun::step(const data::Batch& b) {
  set_step_inputs(*exe_, *in_, b, done_ + 1);
  if (writer_ && !o_.dump_dir.empty()) {
    char name[48];
    std::snprintf(name, sizeof name, "/step_%06lld.safetensors", static_cast<long long>(done_ + 1));
    dump_step_inputs(o_.dump_dir + name, *in_, b);
  }
  const double lr = learning_rate(o_, done_ + 1, epoch_, total_steps_);
  std::map<std::string, double> group_lr;
  if (o_.pose_only_steps > 0) group_lr[depth_parameter_group().name] = depth_learning_rate(o_, done_ + 1, lr);
  opt_->prepare_step(store_, done_ + 1, lr, group_lr);
  exe_->run();
  double loss = exe_->read(step_->loss)[0];
  double photo = exe_->read(step_->photometric)[0], smooth = exe_->read(step_->smoothness)[0];
  double cons = step_->consistency.valid() ? exe_->read(step_->consistency)[0] : 0.0;
  dist::GradientReducer::Times comm;
  if (job_.active()) {
    // The job's losses (the mean of the ranks' means over equal batches: one
    // process's over the global batch), and whether any rank was asked to
    // stop, so that every rank stops after the same step.
    comm = reducer_->last_step();
    std::vector<double> v = {loss, photo, smooth, cons, g_stop_training ? 1.0 : 0.0};
    dist::allreduce_sum(v, "the step's losses");
    loss = v[0] / job_.size, photo = v[1] / job_.size, smooth = v[2] / job_.size, cons = v[3] / job_.size;
    stop_ = v[4] > 0;
    dist::report_progress(done_ + 1);
    if (o_.check_replicas) {
      dist::check_replicas(store_, names_, g_.options().sync_batch_norm, done_ + 1);
      ++replicas_checked_;
    }
    dist::inject_fault(done_ + 1);
  } else {
    stop_ = g_stop_training;
  }
  if (!std::isfinite(loss))
    throw Error("the loss became " + std::string(std::isnan(loss) ? "NaN" : "infinite") + " at step " +
                std::to_string(done_ + 1) + " (photometric " + std::to_string(photo) + ", smoothness " +
                std::to_string(smooth) + ", consistency " + std::to_string(cons) + "); stopping. " +
                (res_.checkpoint.empty() && o_.resume.empty()
                     ? "No checkpoint was written yet."
                     : "The last good checkpoint is kept: " + (res_.checkpoint.empty() ? o_.resume : res_.checkpoint)));
  ++done_, ++run_steps_, ++batch_in_epoch_;
  if (run_steps_ == 1) release_free_heap();
  res_.losses.push_back(loss);
  if (run_steps_ == 1 && total_steps_ > done_ && rt_.profiling()) {
    // The first step generates every kernel's code beside the build helper
    // and touches fresh memory: its kernels run up to twice as slowly as
    // later steps', which a short profile would report.
    rt_.profiler().collect();
    rt_.profiler().reset();
    out_ << "profile: steps " << done_ + 1 << "-" << total_steps_
         << " (the first step, which generates kernel code, is left out)\n";
  }
  nlohmann::json rec = {{"step", done_},        {"epoch", epoch_},          {"lr", lr}, {"loss", loss},
                        {"photometric", photo}, {"smoothness", smooth}};
  if (step_->consistency.valid()) rec["consistency"] = cons;
  if (job_.active()) {
    rec["allreduce_s"] = comm.allreduce_seconds;
    rec["allreduce_hidden_s"] = comm.hidden_seconds();
    res_.allreduce_seconds += comm.allreduce_seconds;
    res_.allreduce_hidden_seconds += comm.hidden_seconds();
  }
  records_.push_back(rec);
  watch_for_collapse(smooth);
}

// The constant-depth baseline and the untrained network, on the held-out
// frames (not again on resume: the run's first part printed them).
void TrainingRun::score_before_training() {
  if (!writer_ || !o_.evaluate || !o_.resume.empty()) return;
  const EvalReport base = score(true), before = score(false);
  res_.baseline = base.to_json();
  res_.before = before.to_json();
  out_ << "scored on " << res_.eval_frames << ":\nconstant depth, zero motion:\n"
       << base.to_text() << "before training:\n" << before.to_text();
}

void TrainingRun::print_plan(int64_t total, int64_t per_epoch) {
  out_ << "training " << total - done_ << " steps of batch " << o_.model.batch << " at " << o_.model.height << "x"
       << o_.model.width << " (" << per_epoch << " steps per epoch), graph compiled in " << res_.compile_seconds
       << " s\ndevice memory: " << memory_breakdown(g_, exe_->plan(), exe_.get()).to_text() << "\n";
  if (job_.active())
    out_ << "data-parallel over " << job_.size << " ranks: global batch " << o_.model.batch * job_.size << ", "
         << static_cast<double>(reducer_->bytes()) / 1e6 << " MB of gradients averaged per step in " << reducer_->buckets()
         << " buckets during the backward pass, " << (g_.options().sync_batch_norm ? "synchronised" : "per-rank")
         << " batch norm\n";
  out_ << std::flush;
}

void TrainingRun::print_progress(int64_t total, double elapsed) {
  const double rate = static_cast<double>(run_steps_) / std::max(elapsed, 1e-9);
  const auto& r = records_.back();
  const std::string consistency =
      r.contains("consistency") ? "  consistency " + std::to_string(r["consistency"].get<double>()) : "";
  char line[256];
  std::snprintf(line, sizeof line, "step %6lld/%lld  %5.2f steps/s  ETA %s  loss %.5f  photometric %.5f  smoothness %.5f%s\n",
                static_cast<long long>(done_), static_cast<long long>(total), rate,
                format_duration(static_cast<double>(total - done_) / rate).c_str(), r["loss"].get<double>(),
                r["photometric"].get<double>(), r["smoothness"].get<double>(), consistency.c_str());
  out_ << line << std::flush;
}

TrainResult TrainingRun::run() {
  res_.ranks = job_.size;
  score_before_training();
  const int64_t per_epoch = static_cast<int64_t>(loader_->batches_per_epoch());
  const int64_t total = o_.steps > 0 ? o_.steps : per_epoch * o_.epochs;
  total_steps_ = total;
  print_plan(total, per_epoch);
  const int64_t print_every = std::max<int64_t>(1, (total - done_) / 25);
  loader_->start_epoch(epoch_);
  for (size_t i = 0; i < batch_in_epoch_; ++i) loader_->next();
  const auto t0 = std::chrono::steady_clock::now();
  double scoring_seconds = 0;  // validation inside the loop, not training
  while (done_ < total && epoch_ < (o_.steps > 0 ? INT32_MAX : o_.epochs)) {
    auto batch = loader_->next();
    if (!batch) {
      ++epoch_;
      batch_in_epoch_ = 0;
      loader_->start_epoch(epoch_);
      continue;
    }
    step(*batch);
    const double elapsed = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() - scoring_seconds;
    records_.back()["seconds"] = elapsed;
    if (writer_) log_.append(records_.back());
    if (o_.progress && (run_steps_ == 1 || done_ % print_every == 0 || done_ == total)) print_progress(total, elapsed);
    if (writer_ && o_.val_every > 0 && done_ % o_.val_every == 0 && done_ < total) {
      const auto v0 = std::chrono::steady_clock::now();
      score_validation();
      scoring_seconds += std::chrono::duration<double>(std::chrono::steady_clock::now() - v0).count();
    }
    if (o_.checkpoint_every > 0 && done_ % o_.checkpoint_every == 0) {
      save("every " + std::to_string(o_.checkpoint_every) + " steps");
      if (writer_) plot_losses(o_.out_dir + "/loss.png", records_);
    }
    if (stop_) {
      res_.interrupted = true;
      break;
    }
  }
  res_.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() - scoring_seconds;
  if (replicas_checked_ > 0)
    out_ << "replicas: the weights and optimizer state were identical on all " << job_.size << " ranks after each of "
         << replicas_checked_ << " steps\n";
  res_.steps = done_;
  save(res_.interrupted ? "interrupted" : "end of training");
  finish();
  return res_;
}

void TrainingRun::finish() {
  if (!writer_) return;
  if (o_.evaluate && !res_.interrupted) {
    score_validation();
    const EvalReport after = score(false);
    res_.after = after.to_json();
    out_ << "after training (" << res_.eval_frames << "):\n" << after.to_text();
    if (res_.before.is_object() && res_.baseline.is_object()) {
      const double b = res_.before["depth"]["abs_rel"].get<double>(), c = res_.baseline["depth"]["abs_rel"].get<double>();
      char line[200];
      std::snprintf(line, sizeof line,
                    "learnt: abs_rel %.4f -> %.4f (%.2fx of the untrained network's, %.2fx of constant depth's %.4f)\n",
                    b, after.depth.abs_rel, after.depth.abs_rel / b, after.depth.abs_rel / c, c);
      out_ << line;
    }
    const data::Sequence& shown = val_.empty() ? seqs_.front() : val_.front();
    const size_t frame = shown.size() / 2;
    const double spread = disparity_spread(*predictor_, shown.load_image(frame));
    if (spread < 0.02) {
      res_.warnings.push_back("the predicted disparity hardly varies over the image (spread " + std::to_string(spread) +
                              "): the network predicts about one depth everywhere");
      out_ << "warning: " << res_.warnings.back() << "\n";
    }
    write_depth_picture(o_.out_dir + "/depth.png", *predictor_, shown, frame);
    out_ << "depth picture: " << o_.out_dir << "/depth.png (input | prediction | ground truth), loss curves: "
         << o_.out_dir << "/loss.png\n";
  }
  if (!records_.empty()) plot_losses(o_.out_dir + "/loss.png", records_);
}

}  // namespace

TrainResult train(Runtime& rt, const TrainOptions& o, std::ostream& out) {
  TrainingRun run(rt, o, out);
  return run.run();
}

}  // namespace clg
