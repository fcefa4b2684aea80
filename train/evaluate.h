#pragma once
// Depth and pose evaluation of a model on sequences with ground truth
// (spec 1.14, 1.15 and 3): shared by `clgraph eval` and the trainer.
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "train/dataset.h"
#include "train/eval_metrics.h"
#include "train/predictor.h"

namespace clg {

struct EvalOptions {
  std::string protocol = "generic";  // nyu | euroc | scannet | 7scenes | generic
  double cap = 0;                    // 0: the protocol's own cap
  int max_frames = 0;                // per sequence, evenly spaced; 0: all
  bool pose = true;                  // pose metrics where GT poses exist
  std::string save_pred_dir;         // per-frame float32 .npy depth predictions
  // Score a constant depth and zero motion instead of the model: the
  // baseline that any trained model has to beat.
  bool constant_baseline = false;
};

struct EvalReport {
  data::DepthMetrics depth;
  size_t depth_images = 0;
  double scale_ratio_median = 0, scale_ratio_std = 0;
  bool has_pose = false;
  data::AteResult ate;
  data::SnippetAteResult snippet_ate;
  data::RpeResult rpe;
  size_t pose_pairs = 0;
  nlohmann::json to_json() const;
  std::string to_text() const;
};

EvalReport evaluate(Predictor& model, const std::vector<data::Sequence>& seqs, const EvalOptions& opts);

}  // namespace clg
