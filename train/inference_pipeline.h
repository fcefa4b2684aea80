#pragma once
// Depth inference over a stream of images in three stages, each on its own
// thread: reading (decoding, and resizing to the network's input), the
// network, and writing (resizing back, encoding, saving). The network then
// waits on no file, and bounded queues between the stages keep memory flat
// however long the folder or video.
#include <functional>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

#include "train/predictor.h"

namespace clg {

struct InferItem {
  std::string name;          // what the outputs are called (a file's stem, frame_000012)
  cv::Mat rgb;               // the image as read
  std::vector<float> input;  // the network's input (Predictor::input_of)
  Predictor::Depth pred;     // at the network's size
};

struct InferStats {
  size_t images = 0;
  double seconds = 0;          // wall time, first read to last write
  double network_seconds = 0;  // in Predictor::depth_of_inputs
  double read_seconds = 0;     // in `read` and the input's resizing
  double write_seconds = 0;    // in `write`
  double images_per_second() const { return seconds > 0 ? static_cast<double>(images) / seconds : 0; }
  double network_share() const { return seconds > 0 ? network_seconds / seconds : 0; }
};

// Reads items with `read` (which fills name and rgb and returns false at the
// end) until it returns false, predicts each, and hands each to `write`, in
// order, the network taking model.batch() items a run (the last run the
// rest). `queue_depth` items at most, and at least a batch, wait between
// two stages. With
// `overlap` false every stage runs on the calling thread, one image at a
// time (for comparison). An exception in any stage stops the others and is
// rethrown here.
InferStats run_depth_pipeline(Predictor& model, const std::function<bool(InferItem&)>& read,
                              const std::function<void(InferItem&)>& write, bool overlap = true,
                              size_t queue_depth = 2);

}  // namespace clg
