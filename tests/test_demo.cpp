// End to end: the demo MLP trains on the device and its loss falls.
#include <gtest/gtest.h>

#include "op_test_util.h"
#include "train/demo.h"

namespace clg::test {
namespace {

TEST(Demo, LossFallsByAtLeastTenTimes) {
  DemoOptions o;
  o.steps = 150;
  o.batch = 128;
  auto r = run_demo(runtime(), o, nullptr);
  ASSERT_EQ(r.losses.size(), 150u);
  for (double l : r.losses) ASSERT_TRUE(std::isfinite(l));
  // Measured: 0.30 -> 0.009 (about 30x) with these settings; 10x leaves room
  // for other devices' rounding.
  EXPECT_GT(r.first_loss / r.final_loss, 10.0) << "first " << r.first_loss << ", final " << r.final_loss;
}

TEST(Demo, SameSeedSameLosses) {
  DemoOptions o;
  o.steps = 20;
  o.batch = 64;
  auto a = run_demo(runtime(), o, nullptr);
  auto b = run_demo(runtime(), o, nullptr);
  EXPECT_EQ(a.losses, b.losses) << "training must be deterministic for a fixed seed";
  o.seed = 2;
  auto c = run_demo(runtime(), o, nullptr);
  EXPECT_NE(a.losses, c.losses);
}

}  // namespace
}  // namespace clg::test
