// The inference pipeline (train/inference_pipeline.h): every image once, in
// order, with the predictions of one image at a time; an error in any stage
// ends the run with that error, without a hang.
#include <gtest/gtest.h>

#include <atomic>
#include <stdexcept>

#include "op_test_util.h"
#include "runtime/cl_error.h"
#include "train/inference_pipeline.h"
#include "train/synthetic_scene.h"

namespace clg::test {
namespace {

struct Fixture {
  models::MonoIndoorConfig cfg = [] {
    models::MonoIndoorConfig c = models::MonoIndoorConfig::monodepth2();
    c.height = 64, c.width = 96;
    return c;
  }();
  StateStore store{runtime()};
  Predictor model{runtime(), store, cfg};
  // Three images a run over the same parameters: 7 images make two full
  // runs and one of a single image.
  Predictor batched{runtime(), store, cfg, 3};
  std::vector<cv::Mat> images;
  Fixture() {
    data::SyntheticOptions so;
    so.height = 50, so.width = 70, so.frames = 7;
    data::Sequence seq = data::make_synthetic_sequence(so);
    for (size_t i = 0; i < seq.size(); ++i) images.push_back(seq.load_image(i));
  }
  // Reads the images; throws at index `fail_at`.
  std::function<bool(InferItem&)> reader(std::atomic<int>* reads, int fail_at = -1) {
    return [this, reads, fail_at](InferItem& item) {
      int i = (*reads)++;
      if (i == fail_at) throw std::runtime_error("cannot decode image " + std::to_string(i));
      if (i >= static_cast<int>(images.size())) return false;
      item.name = "image_" + std::to_string(i);
      item.rgb = images[static_cast<size_t>(i)];
      return true;
    };
  }
};

Fixture& fixture() {
  static Fixture f;
  return f;
}

TEST(InferencePipeline, EveryImageInOrderWithTheSerialPredictions) {
  Fixture& f = fixture();
  std::vector<std::string> names;
  std::vector<cv::Mat> serial, piped;
  std::atomic<int> reads{0};
  InferStats s = run_depth_pipeline(f.model, f.reader(&reads), [&](InferItem& it) { serial.push_back(it.pred.disp.clone()); },
                                    false);
  reads = 0;
  InferStats p = run_depth_pipeline(f.model, f.reader(&reads), [&](InferItem& it) {
    names.push_back(it.name);
    piped.push_back(it.pred.disp.clone());
  });
  ASSERT_EQ(s.images, f.images.size());
  ASSERT_EQ(p.images, f.images.size());
  ASSERT_EQ(names.size(), f.images.size());
  for (size_t i = 0; i < names.size(); ++i) {
    EXPECT_EQ(names[i], "image_" + std::to_string(i));
    ASSERT_EQ(piped[i].rows, 64);
    ASSERT_EQ(piped[i].cols, 96);
    EXPECT_EQ(cv::norm(piped[i], serial[i], cv::NORM_INF), 0.0) << "image " << i;
  }
  // Different images give different disparities (the stream is not one
  // image repeated).
  EXPECT_GT(cv::norm(piped[0], piped[3], cv::NORM_INF), 0.0);
  EXPECT_GT(p.network_seconds, 0);
  EXPECT_LE(p.network_seconds, p.seconds * 1.01);
  EXPECT_GT(p.network_share(), 0);
}

// Batches give each image the depth of one image at a time, the partial
// last one included, serially and pipelined, and in order.
TEST(InferencePipeline, BatchesPredictWhatOneImageAtATimeDoes) {
  Fixture& f = fixture();
  std::atomic<int> reads{0};
  std::vector<cv::Mat> single, single_depth;
  run_depth_pipeline(f.model, f.reader(&reads), [&](InferItem& it) {
    single.push_back(it.pred.disp.clone());
    single_depth.push_back(it.pred.depth.clone());
  }, false);
  ASSERT_EQ(single.size(), f.images.size());
  for (bool overlap : {false, true}) {
    reads = 0;
    std::vector<std::string> names;
    std::vector<cv::Mat> disp, depth;
    InferStats st = run_depth_pipeline(f.batched, f.reader(&reads), [&](InferItem& it) {
      names.push_back(it.name);
      disp.push_back(it.pred.disp.clone());
      depth.push_back(it.pred.depth.clone());
    }, overlap);
    ASSERT_EQ(st.images, f.images.size()) << (overlap ? "pipelined" : "serial");
    for (size_t i = 0; i < names.size(); ++i) {
      EXPECT_EQ(names[i], "image_" + std::to_string(i));
      ASSERT_EQ(disp[i].rows, 64);
      // Another batch may take other convolution algorithms: equal to
      // float rounding, not bit for bit.
      EXPECT_LE(cv::norm(disp[i], single[i], cv::NORM_INF), 1e-5) << "image " << i << (overlap ? " pipelined" : "");
      EXPECT_LE(cv::norm(depth[i], single_depth[i], cv::NORM_INF), 1e-4 * cv::norm(single_depth[i], cv::NORM_INF))
          << "image " << i;
    }
  }
  // A direct call with fewer inputs than the batch, and with too many.
  std::vector<float> in = f.batched.input_of(f.images[2]);
  auto one = f.batched.depth_of_inputs({&in});
  ASSERT_EQ(one.size(), 1u);
  EXPECT_LE(cv::norm(one[0].disp, single[2], cv::NORM_INF), 1e-5);
  EXPECT_THROW(f.batched.depth_of_inputs({&in, &in, &in, &in}), Error);
  EXPECT_THROW(f.batched.depth_of_inputs({}), Error);
}

TEST(InferencePipeline, AnErrorInAnyStageEndsTheRunWithIt) {
  Fixture& f = fixture();
  std::atomic<int> reads{0};
  int written = 0;
  try {
    run_depth_pipeline(f.model, f.reader(&reads, 3), [&](InferItem&) { ++written; });
    ADD_FAILURE() << "a failed read went unnoticed";
  } catch (const std::runtime_error& e) {
    EXPECT_STREQ(e.what(), "cannot decode image 3");
  }
  EXPECT_EQ(written, 3) << "the images read before the failure are written";
  reads = 0;
  try {
    run_depth_pipeline(f.model, f.reader(&reads), [&](InferItem& it) {
      if (it.name == "image_1") throw std::runtime_error("disk full writing " + it.name);
    });
    ADD_FAILURE() << "a failed write went unnoticed";
  } catch (const std::runtime_error& e) {
    EXPECT_STREQ(e.what(), "disk full writing image_1");
  }
  // The reader stops soon after: at most the queues' worth past the failure.
  EXPECT_LE(reads.load(), 2 + 2 + 2 + 1);
  reads = 0;
  InferItem bad;
  bad.name = "wrong size";
  auto one_bad_input = [&](InferItem& item) {
    if (reads++ > 0) return false;
    item = bad;
    item.rgb = cv::Mat(10, 10, CV_8UC1, cv::Scalar(0));  // one channel: input_of refuses it
    return true;
  };
  EXPECT_THROW(run_depth_pipeline(f.model, one_bad_input, [](InferItem&) {}), Error);
}

}  // namespace
}  // namespace clg::test
