#pragma once
// The training run: MonoIndoor++ on a dataset (or the embedded synthetic
// room), with the schedule of spec 2.1, progress, logs, plots, atomic
// checkpoints with exact resume, Ctrl-C and NaN handling.
#include <atomic>
#include <nlohmann/json.hpp>
#include <ostream>
#include <string>
#include <vector>

#include "models/monoindoor.h"
#include "runtime/runtime.h"
#include "train/data_loader.h"
#include "train/dataset.h"
#include "train/optimizer.h"

namespace clg {

struct TrainOptions {
  models::MonoIndoorConfig model;
  std::string data = "synthetic";  // a dataset path, or "synthetic" for the embedded room
  std::string format = "auto";
  data::FrameStrides frame_stride;  // one stride, or one per sequence (data::FrameStrides)
  int synthetic_frames = 90;
  // Held-out frames, scored before, during and after training and never
  // trained on: "auto" (the embedded room: a second walk through the same
  // room of synthetic_val_frames frames; a dataset: none), "none",
  // "last:N" (the last N frames of every sequence) or a fraction in (0, 1)
  // (that share of every sequence, from its end).
  std::string val_split = "auto";
  int synthetic_val_frames = 24;
  int val_every = 0;  // steps between validation scores in log.jsonl; 0: before and after only
  int loader_workers = 2;
  bool keep_intermediates = true;  // GraphOptions::keep_intermediates
  // Schedule (spec 2.1): epochs, with the learning rate multiplied by
  // lr_gamma from lr_drop_epoch on. `steps` > 0 stops after that many steps.
  int epochs = 40;
  int lr_drop_epoch = 20;
  double lr = 1e-4;
  double lr_gamma = 0.1;
  // Linear warm-up of the learning rate over the first warmup_steps steps:
  // from random initialisation, Adam's first steps at the full rate push
  // batch norm and the sigmoid outputs into saturation.
  int warmup_steps = 0;
  // After the warm-up, lower the rate along a half cosine to lr x
  // cosine_floor at the last step (of `steps`, else of the epochs): a short
  // run from scratch keeps what it learnt early instead of wandering off
  // at the full rate.
  bool cosine_decay = false;
  double cosine_floor = 0.05;
  // For the first pose_only_steps steps the depth networks' learning rate is
  // 0, then it rises over warmup_steps to the schedule's: from random weights
  // on frames that turn several degrees apart, the pose network has to find
  // the camera's motion before the photometric error says anything about
  // depth; trained together from the start, the disparity flattens first.
  int pose_only_steps = 0;
  int64_t steps = 0;
  int checkpoint_every = 0;  // steps; 0: only at the end
  std::string out_dir = "runs/latest";
  std::string resume;        // checkpoint to continue from
  // Writes what a side-by-side run with another implementation needs
  // (tools/side_by_side.py): the model configuration, the initial weights
  // and every step's inputs as safetensors under the graph's input names.
  std::string dump_dir;
  std::string init;          // weights to start from (converted or trained); tensors it lacks keep their initialisation
  bool evaluate = true;      // metrics before and after training
  int eval_frames = 12;      // images of each held-out sequence scored (0: all), spread evenly; --val-images
  bool progress = true;
  uint64_t seed = 0;
  // Data-parallel job (mpirun): batch norm takes its statistics over every
  // rank's batch (GraphOptions::sync_batch_norm) instead of its own.
  bool sync_bn = false;
  // After every step, a checksum of the weights and optimizer state is
  // compared over the ranks (a check of the job, not saved in configs).
  bool check_replicas = false;

  nlohmann::json to_json() const;
  // Keys of to_json(); the model's keys are nested under "model".
  static TrainOptions from_json(const nlohmann::json& j, TrainOptions base);
};

struct TrainResult {
  int64_t steps = 0;           // steps completed (including resumed ones)
  std::vector<double> losses;  // total loss of each step run in this process
  double seconds = 0, compile_seconds = 0;
  bool interrupted = false;
  std::string checkpoint;      // last checkpoint written
  nlohmann::json before, after;  // evaluation reports (of the held-out frames where there are any)
  nlohmann::json baseline;       // constant depth and zero motion on the same frames
  std::string eval_frames;       // which frames those reports score
  std::vector<std::string> warnings;  // e.g. a disparity that collapsed to a constant
  int ranks = 1;                      // processes of the data-parallel job
  double allreduce_seconds = 0, allreduce_hidden_seconds = 0;  // gradient allreduce over the run's steps
};

// The learning rate of a step (1-based) of a run of total_steps: warm-up,
// then the epoch drop or the cosine decay.
double learning_rate(const TrainOptions& o, int64_t step, int epoch, int64_t total_steps);
// The depth networks' rate at `step` where the schedule gives lr: 0 through
// pose_only_steps, then rising over warmup_steps to lr.
double depth_learning_rate(const TrainOptions& o, int64_t step, double lr);

// Splits off the held-out frames that o.val_split names (see TrainOptions):
// returns the training sequences and fills *val. Throws an Error naming the
// option when the split is malformed or leaves a sequence too short.
std::vector<data::Sequence> split_validation(std::vector<data::Sequence> seqs, const std::string& spec,
                                             std::vector<data::Sequence>* val);

// Set from a SIGINT handler: the run checkpoints and returns.
extern std::atomic<bool> g_stop_training;

TrainResult train(Runtime& rt, const TrainOptions& opts, std::ostream& out);

// Whether a training step of `cfg` that keeps forward intermediates for its
// gradients (GraphOptions::keep_intermediates) fits in device_bytes: its
// activation plan, the gradients, and the parameters with Adam's two
// moments within 80% of it, and the activation and gradient arenas each
// within max_alloc_bytes (one buffer each; 0: no limit). train() recomputes
// them where it would not.
bool kept_intermediates_fit(const models::MonoIndoorConfig& cfg, uint64_t device_bytes,
                            uint64_t max_alloc_bytes = 0);

// A picture of the loss curves (PNG), from the JSONL log's records.
void plot_losses(const std::string& path, const std::vector<nlohmann::json>& records);

}  // namespace clg
