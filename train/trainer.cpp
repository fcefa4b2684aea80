#include "train/trainer.h"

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
#include "train/eval_io.h"
#include "train/evaluate.h"
#include "train/predictor.h"
#include "train/synthetic_scene.h"

namespace clg {

std::atomic<bool> g_stop_training{false};

nlohmann::json TrainOptions::to_json() const {
  return {{"model", model.to_json()},
          {"data", data},
          {"format", format},
          {"frame_stride", frame_stride},
          {"synthetic_frames", synthetic_frames},
          {"loader_workers", loader_workers},
          {"keep_intermediates", keep_intermediates},
          {"epochs", epochs},
          {"lr_drop_epoch", lr_drop_epoch},
          {"lr", lr},
          {"lr_gamma", lr_gamma},
          {"steps", steps},
          {"checkpoint_every", checkpoint_every},
          {"out_dir", out_dir},
          {"evaluate", evaluate},
          {"eval_frames", eval_frames},
          {"seed", seed}};
}

TrainOptions TrainOptions::from_json(const nlohmann::json& j, TrainOptions o) {
  if (!j.is_object()) throw Error("training configuration must be a JSON object");
  for (auto it = j.begin(); it != j.end(); ++it) {
    const std::string& k = it.key();
    const auto& v = it.value();
    try {
      if (k == "model") {
        nlohmann::json m = o.model.to_json();
        for (auto mi = v.begin(); mi != v.end(); ++mi) {
          if (!m.contains(mi.key())) throw Error("unknown model setting '" + mi.key() + "'");
          m[mi.key()] = mi.value();
        }
        o.model = models::MonoIndoorConfig::from_json(m);
      } else if (k == "data") o.data = v.get<std::string>();
      else if (k == "format") o.format = v.get<std::string>();
      else if (k == "frame_stride") o.frame_stride = v.get<int>();
      else if (k == "synthetic_frames") o.synthetic_frames = v.get<int>();
      else if (k == "loader_workers") o.loader_workers = v.get<int>();
      else if (k == "keep_intermediates") o.keep_intermediates = v.get<bool>();
      else if (k == "epochs") o.epochs = v.get<int>();
      else if (k == "lr_drop_epoch") o.lr_drop_epoch = v.get<int>();
      else if (k == "lr") o.lr = v.get<double>();
      else if (k == "lr_gamma") o.lr_gamma = v.get<double>();
      else if (k == "steps") o.steps = v.get<int64_t>();
      else if (k == "checkpoint_every") o.checkpoint_every = v.get<int>();
      else if (k == "out_dir") o.out_dir = v.get<std::string>();
      else if (k == "evaluate") o.evaluate = v.get<bool>();
      else if (k == "eval_frames") o.eval_frames = v.get<int>();
      else if (k == "seed") o.seed = v.get<uint64_t>();
      else throw Error("unknown training setting '" + k + "'");
    } catch (const nlohmann::json::exception& e) {
      throw Error("training setting '" + k + "' has the wrong type: " + e.what());
    }
  }
  return o;
}

namespace {

std::vector<data::Sequence> open_training_data(const TrainOptions& o) {
  if (o.data == "synthetic") {
    data::SyntheticOptions so;
    so.frames = o.synthetic_frames;
    so.height = static_cast<int>(o.model.height);
    so.width = static_cast<int>(o.model.width);
    so.seed = o.seed + 1;
    return {data::make_synthetic_sequence(so)};
  }
  data::ReaderOptions ro;
  ro.format = data::parse_format(o.format);
  return data::open_dataset(o.data, ro);
}

std::string format_duration(double s) {
  char buf[32];
  int t = static_cast<int>(s + 0.5);
  std::snprintf(buf, sizeof buf, "%d:%02d:%02d", t / 3600, t / 60 % 60, t % 60);
  return buf;
}

// The input frame next to its colour-mapped disparity.
void write_depth_picture(const std::string& path, Predictor& model, const cv::Mat& rgb) {
  auto pred = model.depth(rgb);
  cv::Mat colour = data::colormap_disparity(pred.disp);
  cv::Mat frame;
  cv::resize(rgb, frame, pred.disp.size(), 0, 0, cv::INTER_AREA);
  if (colour.type() != frame.type()) colour.convertTo(colour, frame.type());
  cv::Mat both;
  cv::hconcat(frame, colour, both);
  cv::Mat bgr;
  cv::cvtColor(both, bgr, cv::COLOR_RGB2BGR);
  if (!cv::imwrite(path, bgr)) throw Error("cannot write " + path);
}

}  // namespace

void plot_losses(const std::string& path, const std::vector<nlohmann::json>& records) {
  const int W = 900, H = 420, L = 70, R = 20, T = 30, B = 50;
  cv::Mat img(H, W, CV_8UC3, cv::Scalar(255, 255, 255));
  struct Series {
    const char* key;
    cv::Scalar colour;
  };
  std::vector<Series> series = {{"loss", {40, 40, 200}},
                                {"photometric", {200, 120, 30}},
                                {"consistency", {40, 160, 40}},
                                {"smoothness", {160, 40, 160}}};
  double lo = INFINITY, hi = -INFINITY;
  int64_t s0 = 0, s1 = 1;
  for (const auto& r : records)
    for (const auto& s : series)
      if (r.contains(s.key) && r[s.key].is_number()) {
        double v = r[s.key].get<double>();
        if (std::isfinite(v) && v > 0) {
          lo = std::min(lo, std::log10(v));
          hi = std::max(hi, std::log10(v));
        }
      }
  if (!records.empty()) {
    s0 = records.front().value("step", int64_t{0});
    s1 = std::max(s0 + 1, records.back().value("step", int64_t{1}));
  }
  if (!std::isfinite(lo)) lo = -1, hi = 0;
  if (hi - lo < 1e-6) hi = lo + 1;
  cv::rectangle(img, {L, T}, {W - R, H - B}, cv::Scalar(180, 180, 180));
  auto px = [&](double step, double lv) {
    double x = L + (W - L - R) * (step - static_cast<double>(s0)) / static_cast<double>(s1 - s0);
    double y = (H - B) - (H - T - B) * (lv - lo) / (hi - lo);
    return cv::Point(static_cast<int>(x), static_cast<int>(y));
  };
  for (int d = static_cast<int>(std::floor(lo)); d <= static_cast<int>(std::ceil(hi)); ++d) {
    if (d < lo || d > hi) continue;
    cv::line(img, px(static_cast<double>(s0), d), px(static_cast<double>(s1), d), cv::Scalar(230, 230, 230));
    cv::putText(img, "1e" + std::to_string(d), px(static_cast<double>(s0), d) + cv::Point(-60, 4),
                cv::FONT_HERSHEY_SIMPLEX, 0.4, cv::Scalar(90, 90, 90));
  }
  int legend = 0;
  for (const auto& s : series) {
    std::vector<cv::Point> pts;
    for (const auto& r : records)
      if (r.contains(s.key) && r[s.key].is_number() && r[s.key].get<double>() > 0)
        pts.push_back(px(static_cast<double>(r.value("step", int64_t{0})), std::log10(r[s.key].get<double>())));
    if (pts.empty()) continue;
    cv::polylines(img, pts, false, s.colour, 1, cv::LINE_AA);
    cv::putText(img, s.key, {L + 10 + 130 * legend++, T - 10}, cv::FONT_HERSHEY_SIMPLEX, 0.5, s.colour, 1, cv::LINE_AA);
  }
  cv::putText(img, "step " + std::to_string(s0), {L, H - B + 20}, cv::FONT_HERSHEY_SIMPLEX, 0.45, {90, 90, 90});
  cv::putText(img, "step " + std::to_string(s1), {W - R - 90, H - B + 20}, cv::FONT_HERSHEY_SIMPLEX, 0.45, {90, 90, 90});
  cv::putText(img, "loss terms (log scale)", {W / 2 - 90, H - 12}, cv::FONT_HERSHEY_SIMPLEX, 0.5, {60, 60, 60});
  if (!cv::imwrite(path, img)) throw Error("cannot write " + path);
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

TrainResult train(Runtime& rt, const TrainOptions& o, std::ostream& out) {
  const auto& cfg = o.model;
  cfg.validate();
  namespace fs = std::filesystem;
  fs::create_directories(o.out_dir);
  const std::string ckpt_path = o.out_dir + "/checkpoint.safetensors";
  const std::string log_path = o.out_dir + "/log.jsonl";

  auto seqs = open_training_data(o);
  data::SampleOptions so;
  so.height = static_cast<int>(cfg.height);
  so.width = static_cast<int>(cfg.width);
  so.num_scales = 4;
  so.stride = o.frame_stride;
  auto ds = std::make_shared<data::TripletDataset>(seqs, so);
  if (ds->size() < static_cast<size_t>(cfg.batch))
    throw Error(o.data + ": " + std::to_string(ds->size()) + " frame triplets, fewer than one batch of " +
                std::to_string(cfg.batch));
  data::LoaderOptions lo;
  lo.batch_size = static_cast<int>(cfg.batch);
  lo.workers = o.loader_workers;
  lo.seed = o.seed;
  lo.on_skip = [&out](const std::string& m) { out << "warning: skipped " << m << "\n"; };
  data::DataLoader loader(ds, lo);

  Graph g;
  g.options().keep_intermediates =
      o.keep_intermediates &&
      kept_intermediates_fit(cfg, rt.device().global_mem_bytes, rt.device().max_alloc_bytes);
  if (o.keep_intermediates && !g.options().keep_intermediates)
    out << "note: the step with kept intermediates would not fit in the device's "
        << rt.device().global_mem_bytes / (1 << 20) << " MiB (or its buffers of at most "
        << rt.device().max_alloc_bytes / (1 << 20) << " MiB); training as with --low-memory\n";
  auto nets = models::make_monoindoor_nets(g, cfg);
  auto in = models::make_monoindoor_inputs(g, cfg);
  auto step = models::build_monoindoor_step(g, nets, in);
  auto grads = backward(step.loss);
  Optimizer opt({"adam", o.lr});
  opt.build(g, grads);
  StateStore store(rt);
  std::vector<Tensor> outs = {step.loss, step.photometric, step.smoothness};
  if (step.consistency.valid()) outs.push_back(step.consistency);
  Executable exe(rt, g, store, {outs});
  TrainResult res;
  res.compile_seconds = exe.compile_seconds();

  int64_t done = 0;
  int epoch = 0;
  size_t batch_in_epoch = 0;
  if (!o.resume.empty()) {
    std::map<std::string, std::string> meta;
    load_state(o.resume, store, true, &meta);
    auto saved = nlohmann::json::parse(meta.at("config"));
    if (saved.at("model") != cfg.to_json())
      for (auto it = saved["model"].begin(); it != saved["model"].end(); ++it)
        if (cfg.to_json().value(it.key(), nlohmann::json()) != it.value())
          throw Error(o.resume + ": was trained with model setting " + it.key() + " = " + it.value().dump() +
                      ", this run has " + cfg.to_json()[it.key()].dump());
    done = std::stoll(meta.at("step"));
    epoch = std::stoi(meta.at("epoch"));
    batch_in_epoch = std::stoull(meta.at("batch"));
    out << "resumed " << o.resume << " at step " << done << " (epoch " << epoch << ", batch " << batch_in_epoch << ")\n";
  }
  std::vector<std::string> names = store.names();
  auto save = [&](const std::string& why) {
    nlohmann::json conf = o.to_json();
    save_state(ckpt_path, store, names,
               {{"format", "clgraph-checkpoint-1"},
                {"step", std::to_string(done)},
                {"epoch", std::to_string(epoch)},
                {"batch", std::to_string(batch_in_epoch)},
                {"config", conf.dump()}});
    res.checkpoint = ckpt_path;
    out << "checkpoint (" << why << "): " << ckpt_path << " at step " << done << "\n";
  };

  std::unique_ptr<Predictor> predictor;
  std::vector<data::Sequence> eval_seqs = {seqs.front()};
  EvalOptions eo;
  eo.max_frames = o.eval_frames;
  if (o.evaluate && o.resume.empty()) {
    predictor = std::make_unique<Predictor>(rt, store, cfg);
    auto rep = evaluate(*predictor, eval_seqs, eo);
    res.before = rep.to_json();
    out << "before training:\n" << rep.to_text();
  }

  std::ofstream log(log_path, o.resume.empty() ? std::ios::trunc : std::ios::app);
  if (!log) throw Error("cannot write " + log_path);
  std::vector<nlohmann::json> records;
  int64_t per_epoch = static_cast<int64_t>(loader.batches_per_epoch());
  int64_t total = o.steps > 0 ? o.steps : per_epoch * o.epochs;
  out << "training " << total - done << " steps of batch " << cfg.batch << " at " << cfg.height << "x" << cfg.width
      << " (" << per_epoch << " steps per epoch), graph compiled in " << res.compile_seconds << " s\n"
      << std::flush;
  int64_t print_every = std::max<int64_t>(1, (total - done) / 25);
  loader.start_epoch(epoch);
  for (size_t i = 0; i < batch_in_epoch; ++i) loader.next();
  auto t0 = std::chrono::steady_clock::now();
  int64_t run_steps = 0;
  while (done < total && epoch < (o.steps > 0 ? INT32_MAX : o.epochs)) {
    auto batch = loader.next();
    if (!batch) {
      ++epoch;
      batch_in_epoch = 0;
      loader.start_epoch(epoch);
      continue;
    }
    const auto& b = *batch;
    exe.set_input(in.color[0], b.color.at({0, 0}));
    exe.set_input(in.color[1], b.color.at({-1, 0}));
    exe.set_input(in.color[2], b.color.at({1, 0}));
    exe.set_input(in.color_aug[0], b.color_aug.at({0, 0}));
    exe.set_input(in.color_aug[1], b.color_aug.at({-1, 0}));
    exe.set_input(in.color_aug[2], b.color_aug.at({1, 0}));
    for (int s = 1; s < 4; ++s) exe.set_input(in.target_scaled[static_cast<size_t>(s)], b.color.at({0, s}));
    exe.set_input(in.K, b.K[0]);
    exe.set_input(in.inv_K, b.inv_K[0]);
    exe.set_input(in.step, std::vector<double>{static_cast<double>(done + 1)});
    double lr = o.lr * (epoch >= o.lr_drop_epoch ? o.lr_gamma : 1.0);
    opt.prepare_step(store, done + 1, lr);
    exe.run();
    double loss = exe.read(step.loss)[0];
    double photo = exe.read(step.photometric)[0], smooth = exe.read(step.smoothness)[0];
    double cons = step.consistency.valid() ? exe.read(step.consistency)[0] : 0.0;
    if (!std::isfinite(loss)) {
      throw Error("the loss became " + std::string(std::isnan(loss) ? "NaN" : "infinite") + " at step " +
                  std::to_string(done + 1) + " (photometric " + std::to_string(photo) + ", smoothness " +
                  std::to_string(smooth) + ", consistency " + std::to_string(cons) + "); stopping. " +
                  (res.checkpoint.empty() && o.resume.empty() ? "No checkpoint was written yet."
                                                              : "The last good checkpoint is kept: " +
                                                                    (res.checkpoint.empty() ? o.resume : res.checkpoint)));
    }
    ++done;
    ++run_steps;
    ++batch_in_epoch;
    res.losses.push_back(loss);
    if (run_steps == 1 && total - done > 0 && rt.profiling()) {
      // The first step generates every kernel's code beside the build
      // helper and touches fresh memory: its kernels ran up to twice as
      // slowly as later steps', which a short profile would report.
      rt.profiler().collect();
      rt.profiler().reset();
      out << "profile: steps " << done + 1 << "-" << total
          << " (the first step, which generates kernel code, is left out)\n";
    }
    double elapsed = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    nlohmann::json rec = {{"step", done},     {"epoch", epoch},   {"lr", lr},        {"loss", loss},
                          {"photometric", photo}, {"smoothness", smooth}, {"seconds", elapsed}};
    if (step.consistency.valid()) rec["consistency"] = cons;
    log << rec.dump() << "\n" << std::flush;
    records.push_back(rec);
    if (o.progress && (run_steps == 1 || done % print_every == 0 || done == total)) {
      double rate = static_cast<double>(run_steps) / std::max(elapsed, 1e-9);
      char line[256];
      std::snprintf(line, sizeof line,
                    "step %6lld/%lld  %5.2f steps/s  ETA %s  loss %.5f  photometric %.5f  smoothness %.5f%s\n",
                    static_cast<long long>(done), static_cast<long long>(total), rate,
                    format_duration(static_cast<double>(total - done) / rate).c_str(), loss, photo, smooth,
                    step.consistency.valid() ? ("  consistency " + std::to_string(cons)).c_str() : "");
      out << line << std::flush;
    }
    if (o.checkpoint_every > 0 && done % o.checkpoint_every == 0) {
      save("every " + std::to_string(o.checkpoint_every) + " steps");
      plot_losses(o.out_dir + "/loss.png", records);
    }
    if (g_stop_training) {
      res.interrupted = true;
      break;
    }
  }
  res.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  res.steps = done;
  save(res.interrupted ? "interrupted" : "end of training");
  if (!records.empty()) plot_losses(o.out_dir + "/loss.png", records);
  if (o.evaluate && !res.interrupted) {
    if (!predictor) predictor = std::make_unique<Predictor>(rt, store, cfg);
    auto rep = evaluate(*predictor, eval_seqs, eo);
    res.after = rep.to_json();
    out << "after training:\n" << rep.to_text();
    write_depth_picture(o.out_dir + "/depth.png", *predictor, seqs.front().load_image(0));
    out << "depth picture: " << o.out_dir << "/depth.png, loss curves: " << o.out_dir << "/loss.png\n";
  }
  return res;
}

}  // namespace clg
