#include "train/predictor.h"

#include <Eigen/LU>
#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <cstring>
#include <set>

#include "graph/ops.h"
#include "graph/plan.h"
#include "runtime/cl_error.h"
#include "train/data_loader.h"
#include "train/weights_file.h"

namespace clg {

std::vector<float> image_to_chw(const cv::Mat& rgb, int height, int width) {
  if (rgb.empty() || rgb.channels() != 3)
    throw Error("expected a 3-channel RGB image, got " + std::to_string(rgb.channels()) + " channels");
  cv::Mat f;
  if (rgb.depth() == CV_8U)
    rgb.convertTo(f, CV_32FC3, 1.0 / 255.0);
  else
    rgb.convertTo(f, CV_32FC3);
  if (f.rows != height || f.cols != width) {
    cv::Mat r;
    cv::resize(f, r, cv::Size(width, height), 0, 0, cv::INTER_AREA);
    f = r;
  }
  std::vector<float> out(static_cast<size_t>(3 * height * width));
  for (int y = 0; y < height; ++y)
    for (int x = 0; x < width; ++x) {
      const auto& p = f.at<cv::Vec3f>(y, x);
      for (int c = 0; c < 3; ++c) out[static_cast<size_t>((c * height + y) * width + x)] = p[c];
    }
  return out;
}

struct Predictor::DepthGraph {
  Graph g;
  Tensor image, disp, depth;
  std::unique_ptr<Executable> exe;
};

struct Predictor::PoseGraph {
  Graph g;
  Tensor target, source, K, inv_K, pose;
  std::vector<std::string> names;
  std::unique_ptr<Executable> exe;
};

namespace {

// The persistent tensors (parameters, statistics) that computing `outputs` reads.
std::vector<std::string> persistent_inputs(const Graph& g, const std::vector<Tensor>& outputs) {
  std::vector<int> ids;
  for (const auto& t : outputs) ids.push_back(t.id());
  std::set<std::string> names;
  for (int n : schedule_nodes(g, ids, /*gradients=*/false))
    for (int id : g.node(n).inputs) {
      const TensorInfo& t = g.tensor(id);
      if (t.kind == TensorKind::Param || t.kind == TensorKind::State) names.insert(t.name);
    }
  return {names.begin(), names.end()};
}

// No gradients; the packed weights made once for as long as the store's
// contents stay the same (a training step, or loading weights, changes them).
CompileOptions inference_options(std::vector<Tensor> outputs) {
  CompileOptions o;
  o.outputs = std::move(outputs);
  o.gradients = false;
  o.reuse_param_derived = true;
  return o;
}

}  // namespace

Predictor::Predictor(Runtime& rt, StateStore& store, const models::MonoIndoorConfig& cfg_in, int64_t batch)
    : rt_(rt), store_(store), cfg_(cfg_in), batch_(batch) {
  if (batch < 1 || batch > 1024) throw Error("depth prediction: a batch of " + std::to_string(batch) + ", expected 1 to 1024");
  cfg_.batch = 1;
  depth_ = std::make_unique<DepthGraph>();
  auto& d = *depth_;
  auto nets = models::make_monoindoor_nets(d.g, cfg_);
  d.image = d.g.input("image", {batch_, 3, cfg_.height, cfg_.width});
  auto p = models::predict_depth(nets, d.image, false, 1);
  d.disp = p.disp[0];
  d.depth = p.depth[0];
  depth_names_ = persistent_inputs(d.g, {d.disp, d.depth});
  d.exe = std::make_unique<Executable>(rt_, d.g, store_, inference_options({d.disp, d.depth}));
}

Predictor::PoseGraph& Predictor::pose_graph() {
  if (pose_) return *pose_;
  pose_ = std::make_unique<PoseGraph>();
  auto& q = *pose_;
  auto nets = models::make_monoindoor_nets(q.g, cfg_);
  q.target = q.g.input("target", {1, 3, cfg_.height, cfg_.width});
  q.source = q.g.input("source", {1, 3, cfg_.height, cfg_.width});
  q.K = q.g.input("K", {1, 4, 4});
  q.inv_K = q.g.input("inv_K", {1, 4, 4});
  Tensor depth_t = cfg_.residual_pose ? models::predict_depth(nets, q.target, false, 1).depth[0] : Tensor();
  q.pose = models::pose_chain(nets, q.target, q.source, false, depth_t, q.K, q.inv_K, false).back();
  q.names = persistent_inputs(q.g, {q.pose});
  return q;
}

const std::vector<std::string>& Predictor::pose_tensors() { return pose_graph().names; }

namespace {

std::string lacks(const std::string& path, const std::vector<std::string>& missing, size_t of, const char* what) {
  return path + ": lacks " + std::to_string(missing.size()) + " of the " + std::to_string(of) + " tensors " + what +
         " reads, e.g. '" + missing.front() + "'";
}

}  // namespace

bool Predictor::load(const SafeTensors& file, const std::string& path, bool pose, std::vector<std::string>* notes) {
  auto rep = load_tensors(file, path, store_, depth_names_);
  if (!rep.missing.empty())
    throw Error(lacks(path, rep.missing, depth_names_.size(), "depth prediction with this configuration") +
                (cfg_.depth_factorization ? " (depth factorisation is on: the scale network's weights are needed; "
                                            "Monodepth2 weights run with --model monodepth2)"
                                          : ""));
  if (notes) *notes = rep.resampled;
  if (!pose) return false;
  std::set<std::string> depth(depth_names_.begin(), depth_names_.end());
  std::vector<std::string> pose_only, absent;
  for (const auto& n : pose_tensors())
    if (!depth.count(n)) {
      pose_only.push_back(n);
      if (!file.tensors.count(n)) absent.push_back(n);
    }
  if (absent.size() == pose_only.size()) return false;  // depth weights alone: no pose network
  if (!absent.empty()) throw Error(lacks(path, absent, pose_only.size(), "the pose network"));
  auto& q = pose_graph();
  if (!q.exe) q.exe = std::make_unique<Executable>(rt_, q.g, store_, inference_options({q.pose}));
  load_tensors(file, path, store_, pose_only);
  return true;
}

Predictor::~Predictor() = default;

namespace {
cv::Mat to_mat(const float* v, int h, int w) {
  cv::Mat m(h, w, CV_32F);
  std::memcpy(m.ptr<float>(), v, static_cast<size_t>(h * w) * sizeof(float));
  return m;
}
}  // namespace

Predictor::Depth Predictor::depth(const cv::Mat& rgb) { return depth_of_input(input_of(rgb)); }

std::vector<float> Predictor::input_of(const cv::Mat& rgb) const {
  return image_to_chw(rgb, static_cast<int>(cfg_.height), static_cast<int>(cfg_.width));
}

Predictor::Depth Predictor::depth_of_input(const std::vector<float>& input) {
  return std::move(depth_of_inputs({&input}).front());
}

std::vector<Predictor::Depth> Predictor::depth_of_inputs(const std::vector<const std::vector<float>*>& inputs) {
  auto& d = *depth_;
  const int h = static_cast<int>(cfg_.height), w = static_cast<int>(cfg_.width);
  const size_t n = static_cast<size_t>(3 * h * w), plane = static_cast<size_t>(h * w);
  if (inputs.empty() || inputs.size() > static_cast<size_t>(batch_))
    throw Error("depth: " + std::to_string(inputs.size()) + " inputs for a network of batch " + std::to_string(batch_) +
                ", expected 1 to " + std::to_string(batch_));
  batch_input_.resize(n * static_cast<size_t>(batch_));
  for (size_t i = 0; i < inputs.size(); ++i) {
    if (inputs[i]->size() != n)
      throw Error("depth: an input of " + std::to_string(inputs[i]->size()) + " values, expected 3x" + std::to_string(h) +
                  "x" + std::to_string(w));
    std::copy(inputs[i]->begin(), inputs[i]->end(), batch_input_.begin() + static_cast<std::ptrdiff_t>(i * n));
  }
  std::fill(batch_input_.begin() + static_cast<std::ptrdiff_t>(inputs.size() * n), batch_input_.end(), 0.0f);
  d.exe->set_input(d.image, batch_input_);
  d.exe->run();
  const std::vector<float> disp = d.exe->read_f32(d.disp), depth = d.exe->read_f32(d.depth);
  std::vector<Depth> out;
  for (size_t i = 0; i < inputs.size(); ++i)
    out.push_back({to_mat(disp.data() + i * plane, h, w), to_mat(depth.data() + i * plane, h, w)});
  return out;
}

Eigen::Matrix4d Predictor::relative_pose(const cv::Mat& target_rgb, const cv::Mat& source_rgb, const Eigen::Matrix3d& K) {
  auto& q = pose_graph();
  if (!q.exe) q.exe = std::make_unique<Executable>(rt_, q.g, store_, inference_options({q.pose}));
  int h = static_cast<int>(cfg_.height), w = static_cast<int>(cfg_.width);
  if (target_rgb.size() != source_rgb.size()) throw Error("relative_pose: the two frames differ in size");
  Eigen::Matrix4d Ks = data::scale_K(data::normalized_K(K, target_rgb.cols, target_rgb.rows), w, h, 0);
  Eigen::Matrix4d inv = Ks.inverse();
  auto flat = [](const Eigen::Matrix4d& m) {
    std::vector<double> v(16);
    for (int r = 0; r < 4; ++r)
      for (int c = 0; c < 4; ++c) v[static_cast<size_t>(r * 4 + c)] = m(r, c);
    return v;
  };
  q.exe->set_input(q.target, image_to_chw(target_rgb, h, w));
  q.exe->set_input(q.source, image_to_chw(source_rgb, h, w));
  q.exe->set_input(q.K, flat(Ks));
  q.exe->set_input(q.inv_K, flat(inv));
  q.exe->run();
  auto v = q.exe->read(q.pose);
  Eigen::Matrix4d T;
  for (int r = 0; r < 4; ++r)
    for (int c = 0; c < 4; ++c) T(r, c) = v[static_cast<size_t>(r * 4 + c)];
  return T;
}

}  // namespace clg
