#pragma once
// Depth and pose prediction with a trained MonoIndoor++: evaluation-mode
// graphs (batch-norm running statistics, no dropout) sharing the parameters
// of a StateStore, used by `clgraph eval`, `clgraph infer` and the trainer's
// before/after metrics.
#include <Eigen/Core>
#include <memory>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

#include "graph/executor.h"
#include "graph/safetensors.h"
#include "models/monoindoor.h"

namespace clg {

class Predictor {
 public:
  // Compiles the depth graph for `batch` images a run; the pose graph (one
  // pair a run) waits for its first use, so that depth alone reads no pose
  // weights.
  Predictor(Runtime& rt, StateStore& store, const models::MonoIndoorConfig& cfg, int64_t batch = 1);
  ~Predictor();
  struct Depth {
    cv::Mat disp;   // CV_32F sigmoid output at the network size
    cv::Mat depth;  // CV_32F depth at the network size (up to the scale the model learnt)
  };
  // An RGB image (CV_8UC3, or CV_32FC3 in [0,1]) of any size, resized with
  // area interpolation to the network size.
  Depth depth(const cv::Mat& rgb);
  // depth() in two halves, so that the resizing can run on another thread
  // than the network: the network's input for an image (no device work;
  // safe on any thread), and the prediction from it.
  std::vector<float> input_of(const cv::Mat& rgb) const;
  Depth depth_of_input(const std::vector<float>& input);
  // Up to batch() inputs in one run of the network, their predictions in
  // order. A partial batch runs with zero images in the empty places, whose
  // predictions are dropped: in evaluation mode every image's prediction
  // depends on that image alone.
  std::vector<Depth> depth_of_inputs(const std::vector<const std::vector<float>*>& inputs);
  int64_t batch() const { return batch_; }
  // Target-to-source transform (X_src = T X_tgt) for an ordered pair of
  // frames with intrinsics K at the images' native size, with the residual
  // refinement when the model has it.
  Eigen::Matrix4d relative_pose(const cv::Mat& target_rgb, const cv::Mat& source_rgb, const Eigen::Matrix3d& K);
  const models::MonoIndoorConfig& config() const { return cfg_; }

  // The parameters and BatchNorm statistics that depth() reads, and those
  // that relative_pose() reads (the pose networks, and the depth network
  // too with residual pose).
  const std::vector<std::string>& depth_tensors() const { return depth_names_; }
  const std::vector<std::string>& pose_tensors();

  // Loads a weights file (train/weights_file.h) into the store: what depth()
  // reads, each of which the file must have (an error names what it
  // lacks), and with `pose` what relative_pose() reads, where the file has a
  // pose network (all of it, else an error). Returns whether the pose
  // network was loaded; `notes` gets the relative-position tables that were
  // resampled to this resolution.
  bool load(const SafeTensors& file, const std::string& path, bool pose, std::vector<std::string>* notes = nullptr);

 private:
  struct DepthGraph;
  struct PoseGraph;
  PoseGraph& pose_graph();  // built on first use, compiled by relative_pose
  Runtime& rt_;
  StateStore& store_;
  models::MonoIndoorConfig cfg_;
  int64_t batch_ = 1;
  std::vector<float> batch_input_;  // the depth graph's input, reused
  std::unique_ptr<DepthGraph> depth_;
  std::unique_ptr<PoseGraph> pose_;
  std::vector<std::string> depth_names_;
};

// CHW float RGB in [0,1] at the given size (area interpolation).
std::vector<float> image_to_chw(const cv::Mat& rgb, int height, int width);

}  // namespace clg
