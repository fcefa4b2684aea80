// The clgraph program: every subcommand answers --help, output flags work,
// bad input gives a clear error and a non-zero exit, never a crash.
#include <gtest/gtest.h>

#include <array>
#include <csignal>
#include <fcntl.h>
#include <sys/wait.h>
#include <unistd.h>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/videoio.hpp>

#include "op_test_util.h"
#include "graph/safetensors.h"
#include "models/monoindoor.h"
#include "train/eval_io.h"
#include <string>

namespace {

std::string binary() { return clg::test::clgraph_binary(); }

using Result = clg::test::CommandResult;

Result run_cmd(const std::string& command) { return clg::test::run_command(command); }

Result run(const std::string& args) { return run_cmd(binary() + " " + args); }

Result run_env(const std::string& env, const std::string& args) { return run_cmd("env " + env + " " + binary() + " " + args); }

TEST(Cli, EverySubcommandHasHelp) {
  if (!std::filesystem::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  auto top = run("--help");
  EXPECT_EQ(top.code, 0);
  for (std::string cmd : {"devices", "train", "train --demo", "eval", "infer", "export", "dump", "bench", "bench gemm",
                          "bench peak", "bench conv", "bench losses", "options"}) {
    auto r = run(cmd + " --help");
    EXPECT_EQ(r.code, 0) << cmd << ": " << r.out;
    EXPECT_NE(r.out.find("usage: clgraph"), std::string::npos) << cmd << ": " << r.out;
    EXPECT_NE(top.out.find(cmd.substr(0, cmd.find(' '))), std::string::npos) << "top-level help lists " << cmd;
  }
}

TEST(Cli, DevicesJson) {
  if (!std::filesystem::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  auto r = run("devices --json");
  ASSERT_EQ(r.code, 0) << r.out;
  auto j = nlohmann::json::parse(r.out);
  ASSERT_TRUE(j.is_array());
  ASSERT_FALSE(j.empty());
  EXPECT_TRUE(j[0].contains("max_work_group_size"));
  EXPECT_TRUE(j[0].contains("fp64"));
}

// The settings table, as the environment sets it; a malformed variable stops
// every command before it starts work.
TEST(Cli, DevicesListsTheSettings) {
  if (!std::filesystem::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  auto r = run_env("CLGRAPH_BUNDLES=0", "devices --settings --json");
  ASSERT_EQ(r.code, 0) << r.out;
  auto j = nlohmann::json::parse(r.out);
  ASSERT_TRUE(j.is_array());
  bool seen = false;
  for (const auto& s : j)
    if (s["name"] == "CLGRAPH_BUNDLES") {
      seen = true;
      EXPECT_EQ(s["value"], "0");
      EXPECT_EQ(s["source"], "environment");
      EXPECT_EQ(s["default"], "auto");
    }
  EXPECT_TRUE(seen) << r.out;
  r = run_env("CLGRAPH_HUGE_PAGES=off", "train --demo --steps 1");
  EXPECT_EQ(r.code, 1) << r.out;
  EXPECT_NE(r.out.find("CLGRAPH_HUGE_PAGES='off' (from the environment): expected 0 or 1"), std::string::npos) << r.out;
}

TEST(Cli, BadInputGivesClearErrors) {
  if (!std::filesystem::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  auto r = run("train --device no-such-device-qq --steps 1");
  EXPECT_EQ(r.code, 1) << r.out;
  EXPECT_NE(r.out.find("no-such-device-qq"), std::string::npos) << r.out;
  r = run("train --steps ten");
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.out.find("--steps expects an integer"), std::string::npos) << r.out;
  r = run("train --no-such-option");
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.out.find("unknown option --no-such-option"), std::string::npos) << r.out;
  r = run("frobnicate");
  EXPECT_EQ(r.code, 2);
  EXPECT_NE(r.out.find("unknown command"), std::string::npos) << r.out;
  r = run("eval --weights /nonexistent.safetensors --data synthetic");
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.out.find("/nonexistent.safetensors"), std::string::npos) << r.out;
  r = run("train --residual-pose maybe");
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.out.find("--residual-pose expects on or off"), std::string::npos) << r.out;
  r = run("train --height 50");
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.out.find("--height expects a multiple of 32 in [32, "), std::string::npos) << r.out;
  r = run("train --profile-top 3");
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.out.find("--profile-top needs --profile"), std::string::npos) << r.out;
  r = run("train --profile --profile-top -1");
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.out.find("--profile-top expects an integer in [0, "), std::string::npos) << r.out;
  r = run("dump --model nothing");
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.out.find("--model expects demo, monoindoor or monodepth2, got 'nothing'"), std::string::npos) << r.out;
}

// A profile leaves the first step out (it generates kernel code) and can
// list the longest launches by node.
TEST(Cli, TrainProfileLeavesOutTheFirstStepAndListsLaunches) {
  if (!std::filesystem::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  auto dir = std::filesystem::temp_directory_path() / ("clgraph_profile_" + std::to_string(::getpid()));
  auto r = run("train --monodepth2 --height 64 --width 96 --batch 2 --steps 3 --synthetic-frames 6 --no-eval "
               "--profile --profile-top 4 --out " + dir.string());
  std::filesystem::remove_all(dir);
  ASSERT_EQ(r.code, 0) << r.out;
  EXPECT_NE(r.out.find("profile: steps 2-3"), std::string::npos) << r.out;
  size_t launches = r.out.find("launch (node:kernel)");
  ASSERT_NE(launches, std::string::npos) << r.out;
  size_t rows = 0, at = r.out.find('\n', launches) + 1;
  for (size_t end; (end = r.out.find('\n', at)) != std::string::npos && r.out.compare(at, 5, "total") != 0; at = end + 1) {
    std::string row = r.out.substr(at, end - at);
    EXPECT_NE(row.find(':'), std::string::npos) << row;
    // Two profiled steps: every launch ran an even number of times.
    long calls = std::atol(row.substr(72).c_str());
    EXPECT_TRUE(calls > 0 && calls % 2 == 0) << row;
    ++rows;
  }
  EXPECT_EQ(rows, 4u) << r.out.substr(launches);
}

TEST(Cli, TrainJsonReportsFallingLoss) {
  if (!std::filesystem::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  auto r = run("train --demo --steps 60 --json");
  ASSERT_EQ(r.code, 0) << r.out;
  auto j = nlohmann::json::parse(r.out);
  EXPECT_EQ(j["losses"].size(), 60u);
  EXPECT_LT(j["final_loss"].get<double>(), j["first_loss"].get<double>() / 3);
}

// A cold start with a build helper process: it builds and compiles beside
// the trainer, the results are the trainer's own (the helper's computations
// are never read), and it reports what it did.
TEST(Cli, BuildHelperCompilesBesideAColdStart) {
  if (!std::filesystem::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  auto dir = std::filesystem::temp_directory_path() / ("clg-helper-" + std::to_string(getpid()));
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir / "tmp");
  std::string cold = "POCL_CACHE_DIR=" + (dir / "pocl").string() + " CLGRAPH_CACHE_DIR=" + (dir / "clg").string() +
                     " TMPDIR=" + (dir / "tmp").string();
#ifdef __SANITIZE_ADDRESS__
  // PoCL's kernel compiler (LLVM 15) leaks each time it compiles, and these
  // two runs compile on purpose (an empty PoCL cache): leak checks off for
  // them only (scripts/run_tests.sh).
  cold += " ASAN_OPTIONS=detect_leaks=0";
#endif
  auto with = run_env(cold + " CLGRAPH_BUILD_HELPER=1", "train --demo --steps 5 --json");
  ASSERT_EQ(with.code, 0) << with.out;
  auto jw = nlohmann::json::parse(with.out);
  ASSERT_TRUE(jw["build_helper"].is_object()) << with.out;
  EXPECT_GT(jw["build_helper"]["programs"].get<long>(), 0) << with.out;
  EXPECT_GT(jw["build_helper"]["kernel_launches"].get<long>(), 0) << with.out;
  EXPECT_EQ(jw["build_helper"]["errors"].get<long>(), 0) << jw["build_helper"]["first_error"];
  auto without = run_env(cold + " CLGRAPH_BUILD_HELPER=0", "train --demo --steps 5 --json");
  ASSERT_EQ(without.code, 0) << without.out;
  auto jo = nlohmann::json::parse(without.out);
  EXPECT_TRUE(jo["build_helper"].is_null());
  EXPECT_EQ(jw["losses"], jo["losses"]);
  // The helper's work files are gone with it.
  for (const auto& e : std::filesystem::directory_iterator(dir / "tmp")) ADD_FAILURE() << "left behind: " << e.path();
  std::filesystem::remove_all(dir);
}

// A cold start stages its builds: the first step runs the generic kernels,
// and without a helper (CLGRAPH_BUILD_HELPER=0) the specialised ones are
// swapped in for the second, which train reports; the losses are those of
// a run without staging, to the last bit. args: train's options but --json.
void expect_staged_cold_start_gives_the_same_losses(const std::string& args) {
  if (!std::filesystem::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  auto dir = std::filesystem::temp_directory_path() / ("clg-staged-" + std::to_string(getpid()));
  std::filesystem::remove_all(dir);
  std::string env = "POCL_CACHE_DIR=" + (dir / "pocl").string() + " CLGRAPH_CACHE_DIR=" + (dir / "clg").string() +
                    " CLGRAPH_BUILD_HELPER=0";
#ifdef __SANITIZE_ADDRESS__
  env += " ASAN_OPTIONS=detect_leaks=0";  // PoCL's compiler leaks (BuildHelperCompilesBesideAColdStart)
#endif
  const std::string train = "train " + args + " --json";
  auto staged = run_env(env + " CLGRAPH_STAGED_BUILDS=1", train);
  ASSERT_EQ(staged.code, 0) << staged.out;
  auto js = nlohmann::json::parse(staged.out.substr(staged.out.find("{\n")));
  ASSERT_TRUE(js["staged_builds"].is_object()) << staged.out;
  EXPECT_TRUE(js["staged_builds"]["specialised_ready"].get<bool>());
  // The demo's --json prints the JSON alone.
  if (args.find("--demo") == std::string::npos) {
    EXPECT_NE(staged.out.find("staged builds: specialised kernels swapped in"), std::string::npos) << staged.out;
  }
  auto plain = run_env(env + " CLGRAPH_STAGED_BUILDS=0", train);
  ASSERT_EQ(plain.code, 0) << plain.out;
  auto jp = nlohmann::json::parse(plain.out.substr(plain.out.find("{\n")));
  EXPECT_TRUE(jp["staged_builds"].is_null());
  EXPECT_EQ(js["losses"], jp["losses"]);
  std::filesystem::remove_all(dir);
}

// The demo MLP (elementwise kernels with generic builds, a few seconds to
// compile from empty caches). MonoIndoor++, whose every kernel family with a
// generic build (convolutions, losses, sampling, elementwise ops) compiles
// for minutes from empty caches, is a long test (ctest label long).
TEST(Cli, TrainStagesAColdStartWithTheSameLosses) {
  expect_staged_cold_start_gives_the_same_losses("--demo --steps 3");
}
TEST(CliLong, TrainStagesAColdStartWithTheSameLosses) {
  auto out = std::filesystem::temp_directory_path() / ("clg-staged-run-" + std::to_string(getpid()));
  expect_staged_cold_start_gives_the_same_losses("--height 64 --width 96 --batch 1 --steps 2 --no-eval --out " +
                                                 out.string());
  std::filesystem::remove_all(out);
}

// Ctrl-C during training writes a checkpoint of the completed steps and exits.
TEST(Cli, InterruptWritesACheckpointAndExitsCleanly) {
  if (!std::filesystem::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  auto dir = std::filesystem::temp_directory_path() / ("clgraph_sigint_" + std::to_string(::getpid()));
  std::filesystem::remove_all(dir);
  pid_t pid = fork();
  ASSERT_GE(pid, 0);
  if (pid == 0) {
    std::string out = dir.string();
    int null = ::open("/dev/null", O_WRONLY);
    dup2(null, 1);
    execl(binary().c_str(), "clgraph", "train", "--monodepth2", "--height", "64", "--width", "96", "--batch", "2",
          "--steps", "100000", "--synthetic-frames", "6", "--no-eval", "--out", out.c_str(), static_cast<char*>(nullptr));
    _exit(127);
  }
  // Wait for two logged steps, then interrupt.
  auto log = dir / "log.jsonl";
  for (int i = 0; i < 1200; ++i) {
    std::ifstream f(log);
    int lines = 0;
    for (std::string l; std::getline(f, l);) ++lines;
    if (lines >= 2) break;
    usleep(100000);
  }
  kill(pid, SIGINT);
  int status = 0;
  waitpid(pid, &status, 0);
  ASSERT_TRUE(WIFEXITED(status)) << "the run crashed on SIGINT";
  EXPECT_EQ(WEXITSTATUS(status), 130);
  ASSERT_TRUE(std::filesystem::exists(dir / "checkpoint.safetensors"));
  std::ifstream f(log);
  int lines = 0;
  for (std::string l; std::getline(f, l);) ++lines;
  EXPECT_GE(lines, 2);
  std::filesystem::remove_all(dir);
}

// A tiny training run, then eval and infer on its checkpoint.
TEST(Cli, EvalAndInferUseTheCheckpoint) {
  if (!std::filesystem::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  auto dir = std::filesystem::temp_directory_path() / ("clgraph_evalinfer_" + std::to_string(::getpid()));
  std::filesystem::remove_all(dir);
  std::string run_dir = (dir / "run").string();
  auto r = run("train --monodepth2 --height 64 --width 96 --batch 2 --steps 2 --synthetic-frames 6 --no-eval --out " +
               run_dir);
  ASSERT_EQ(r.code, 0) << r.out;
  std::string ckpt = run_dir + "/checkpoint.safetensors";
  r = run("eval --weights " + ckpt + " --data synthetic --max-frames 4 --json");
  ASSERT_EQ(r.code, 0) << r.out;
  auto j = nlohmann::json::parse(r.out.substr(r.out.find('{')));
  EXPECT_EQ(j["depth"]["images"].get<int>(), 4);
  double abs_rel = j["depth"]["abs_rel"].get<double>();
  EXPECT_GT(abs_rel, 0.0);
  EXPECT_LT(abs_rel, 1.0);
  EXPECT_TRUE(j.contains("pose"));
  // Its weights-only export: about a third of the checkpoint (no Adam
  // moments), and eval gives the same metrics from it.
  std::string weights = (dir / "weights.safetensors").string();
  r = run("export --weights " + ckpt + " --out " + weights);
  ASSERT_EQ(r.code, 0) << r.out;
  double ratio = static_cast<double>(std::filesystem::file_size(weights)) /
                 static_cast<double>(std::filesystem::file_size(ckpt));
  EXPECT_GT(ratio, 0.3);
  EXPECT_LT(ratio, 0.4);
  r = run("eval --weights " + weights + " --data synthetic --max-frames 4 --json");
  ASSERT_EQ(r.code, 0) << r.out;
  EXPECT_EQ(nlohmann::json::parse(r.out.substr(r.out.find('{'))), j) << "the export scores as the checkpoint";
  r = run("eval --baseline --height 64 --width 96 --data synthetic --max-frames 4 --json");
  ASSERT_EQ(r.code, 0) << r.out;
  r = run("eval --weights " + ckpt + " --data synthetic --max-frames 2 --save-pred " + (dir / "pred").string());
  ASSERT_EQ(r.code, 0) << r.out;
  int npy = 0;
  for (const auto& e : std::filesystem::directory_iterator(dir / "pred")) npy += e.path().extension() == ".npy";
  EXPECT_EQ(npy, 2);
  // Infer on a real image of another size than the network's.
  std::string img = (dir / "frame.png").string();
  cv::Mat pic(90, 150, CV_8UC3);
  for (int y = 0; y < pic.rows; ++y)
    for (int x = 0; x < pic.cols; ++x) pic.at<cv::Vec3b>(y, x) = cv::Vec3b(x % 256, (y * 3) % 256, (x ^ y) % 256);
  ASSERT_TRUE(cv::imwrite(img, pic));
  std::string out = (dir / "out").string();
  r = run("infer --weights " + ckpt + " --input " + img + " --out " + out + " --save-raw");
  ASSERT_EQ(r.code, 0) << r.out;
  cv::Mat depth16 = cv::imread(out + "/frame_depth.png", cv::IMREAD_UNCHANGED);
  ASSERT_FALSE(depth16.empty());
  EXPECT_EQ(depth16.type(), CV_16U);
  EXPECT_EQ(depth16.size(), pic.size()) << "depth is written at the input's size";
  EXPECT_FALSE(cv::imread(out + "/frame_disp.png").empty());
  auto raw = clg::data::load_npy(out + "/frame_disp.npy");
  EXPECT_EQ(raw.shape, (std::vector<int64_t>{64, 96}));
  // A folder of three images, two a run (the second run takes the last
  // one alone): the depth of one image at a time, to float rounding.
  std::filesystem::create_directories(dir / "folder");
  for (int i = 0; i < 3; ++i) {
    cv::Mat shifted;
    cv::add(pic, cv::Scalar::all(40 * i), shifted);
    ASSERT_TRUE(cv::imwrite((dir / "folder" / ("f" + std::to_string(i) + ".png")).string(), shifted));
  }
  for (const char* batch : {"1", "2"}) {
    r = run("infer --weights " + ckpt + " --input " + (dir / "folder").string() + " --save-raw --json --batch " +
            batch + " --out " + (dir / ("batch" + std::string(batch))).string());
    ASSERT_EQ(r.code, 0) << r.out;
    auto bj = nlohmann::json::parse(r.out.substr(r.out.find('{')));
    EXPECT_EQ(bj["images"].get<int>(), 3);
    EXPECT_EQ(bj["batch"].get<int>(), std::atoi(batch));
  }
  for (int i = 0; i < 3; ++i)
    for (const char* what : {"_disp.npy", "_depth.npy"}) {
      const std::string name = "f" + std::to_string(i) + what;
      auto one = clg::data::load_npy((dir / "batch1" / name).string());
      auto two = clg::data::load_npy((dir / "batch2" / name).string());
      ASSERT_EQ(one.data.size(), two.data.size()) << name;
      double worst = 0, top = 0;
      for (size_t k = 0; k < one.data.size(); ++k)
        worst = std::max(worst, std::abs(double(one.data[k]) - two.data[k])), top = std::max(top, std::abs(double(one.data[k])));
      EXPECT_LE(worst, 1e-5 * std::max(1.0, top)) << name;
    }
  // A video of three frames, two a run: every frame written once.
  {
    const std::string video = (dir / "walk.avi").string();
    cv::VideoWriter vw(video, cv::VideoWriter::fourcc('M', 'J', 'P', 'G'), 10.0, pic.size());
    ASSERT_TRUE(vw.isOpened());
    for (int i = 0; i < 3; ++i) vw.write(pic);
    vw.release();
    r = run("infer --weights " + ckpt + " --input " + video + " --json --batch 2 --out " + (dir / "video").string());
    ASSERT_EQ(r.code, 0) << r.out;
    EXPECT_EQ(nlohmann::json::parse(r.out.substr(r.out.find('{')))["images"].get<int>(), 3);
    for (int i = 0; i < 3; ++i)
      EXPECT_TRUE(std::filesystem::exists(dir / "video" / ("frame_00000" + std::to_string(i) + "_depth.png"))) << i;
  }
  // A file that is no image is refused by name.
  std::string bad = (dir / "broken.png").string();
  std::ofstream(bad) << "not a png";
  r = run("infer --weights " + ckpt + " --input " + bad + " --out " + out);
  EXPECT_EQ(r.code, 1) << r.out;
  EXPECT_NE(r.out.find("broken.png"), std::string::npos) << r.out;
  std::filesystem::remove_all(dir);
}

// bench conv --json: every pass timed both inside steps and looped, with
// GFLOP/s that follow from the FLOP count and the time.
// A folder of two datasets is scored as one: each sequence aligned on its
// own, the pose errors pooled over all pairs (RMSE of the union).
TEST(Cli, EvalPoolsThePoseErrorsOfSeveralSequences) {
  if (!std::filesystem::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  const std::filesystem::path data = clg::test::shared_data_dir();
  if (!std::filesystem::is_directory(data / "hololens_dvmvs_000") ||
      !std::filesystem::is_directory(data / "tum_fr3_long_office_household"))
    GTEST_SKIP() << "shared data not found at " << data << " (set CLGRAPH_SHARED_DIR)";
  auto dir = std::filesystem::temp_directory_path() / ("clgraph_evalboth_" + std::to_string(::getpid()));
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  std::filesystem::create_directory_symlink(std::filesystem::absolute(data / "hololens_dvmvs_000"), dir / "a_office");
  std::filesystem::create_directory_symlink(std::filesystem::absolute(data / "tum_fr3_long_office_household"), dir / "b_tum");
  auto pose_of = [&](const std::filesystem::path& d) {
    auto r = run("eval --baseline --height 64 --width 96 --json --data " + d.string());
    EXPECT_EQ(r.code, 0) << r.out;
    return nlohmann::json::parse(r.out.substr(r.out.find('{')))["pose"];
  };
  const auto a = pose_of(dir / "a_office"), b = pose_of(dir / "b_tum"), both = pose_of(dir);
  const double pa = a["pairs"].get<double>(), pb = b["pairs"].get<double>();
  ASSERT_EQ(both["pairs"].get<double>(), pa + pb);
  auto pooled = [&](const char* key, double na, double nb) {
    const double x = a[key].get<double>(), y = b[key].get<double>();
    return std::sqrt((na * x * x + nb * y * y) / (na + nb));
  };
  // ATE counts camera centres (pairs + 1), RPE the pairs.
  EXPECT_NEAR(both["ate_rmse_m"].get<double>(), pooled("ate_rmse_m", pa + 1, pb + 1), 1e-9);
  EXPECT_NEAR(both["rpe_trans_rmse_m"].get<double>(), pooled("rpe_trans_rmse_m", pa, pb), 1e-9);
  EXPECT_NEAR(both["rpe_rot_rmse_deg"].get<double>(), pooled("rpe_rot_rmse_deg", pa, pb), 1e-9);
  EXPECT_GT(both["snippet_ate_mean"].get<double>(), std::min(a["snippet_ate_mean"].get<double>(), b["snippet_ate_mean"].get<double>()));
  EXPECT_LT(both["snippet_ate_mean"].get<double>(), std::max(a["snippet_ate_mean"].get<double>(), b["snippet_ate_mean"].get<double>()));
  std::filesystem::remove_all(dir);
}

TEST(Cli, BenchConvTimesEachPassInStepAndLooped) {
  if (!std::filesystem::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  auto r = run("bench conv --json --n 1 --c 5 --k 7 --h 9 --w 11 --kernel 3 --stride 2 --repeat 2 --warmup 0.05");
  ASSERT_EQ(r.code, 0) << r.out;
  auto j = nlohmann::json::parse(r.out.substr(r.out.find('{')));
  EXPECT_DOUBLE_EQ(j.at("warmup_seconds").get<double>(), 0.05);
  double flops = j.at("flops_per_pass").get<double>();
  EXPECT_DOUBLE_EQ(flops, 2.0 * 1 * 7 * 5 * 9 * 5 * 6);
  for (const char* pass : {"forward", "input_grad", "weight_grad"}) {
    const auto& p = j.at("passes").at(pass);
    double s = p.at("seconds").get<double>(), sl = p.at("looped_seconds").get<double>();
    EXPECT_GT(s, 0) << pass;
    EXPECT_GT(sl, 0) << pass;
    EXPECT_NEAR(p.at("looped_gflops").get<double>(), flops / sl * 1e-9, 1e-9 * flops / sl * 1e-9) << pass;
    EXPECT_GT(p.at("bytes").get<double>(), 0) << pass;
    EXPECT_NEAR(p.at("gbytes_per_s").get<double>(), p.at("bytes").get<double>() / s * 1e-9, 1e-6) << pass;
    EXPECT_FALSE(p.at("algorithm").get<std::string>().empty()) << pass;
  }
  for (const char* bad : {"-1", "soon", "61"}) {
    r = run(std::string("bench conv --n 1 --c 2 --k 2 --h 5 --w 5 --warmup ") + bad);
    EXPECT_EQ(r.code, 1) << bad;
    EXPECT_NE(r.out.find("--warmup expects a number in [0, 60], got '" + std::string(bad) + "'"), std::string::npos)
        << r.out;
  }
}

// bench conv --serve: the results as one JSON line, then one answer per
// request line: R looped runs of the named pass, or an error naming what
// it expected; it ends at the end of its input.
TEST(Cli, BenchConvServesTimedPassesOnRequest) {
  if (!std::filesystem::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  auto r = run_cmd("printf 'weight_grad 3\\nforward 0\\nbackward 2\\nforward 1\\n' | " + binary() +
                   " bench conv --serve --n 1 --c 5 --k 7 --h 9 --w 11 --repeat 2 --warmup 0.05");
  ASSERT_EQ(r.code, 0) << r.out;
  std::vector<nlohmann::json> lines;
  size_t pos = 0;
  // (Lines of the driver's own on stderr, which run_cmd merges, skipped.)
  for (size_t e; (e = r.out.find('\n', pos)) != std::string::npos; pos = e + 1)
    if (r.out[pos] == '{') lines.push_back(nlohmann::json::parse(r.out.substr(pos, e - pos)));
  ASSERT_EQ(lines.size(), 5u) << r.out;
  EXPECT_GT(lines[0].at("passes").at("weight_grad").at("looped_seconds").get<double>(), 0);
  ASSERT_EQ(lines[1].at("seconds").size(), 3u) << lines[1];
  for (const auto& s : lines[1].at("seconds")) EXPECT_GT(s.get<double>(), 0);
  for (int i : {2, 3}) {
    std::string e = lines[static_cast<size_t>(i)].at("error").get<std::string>();
    EXPECT_NE(e.find("expected 'PASS R'"), std::string::npos) << e;
  }
  EXPECT_NE(lines[3].at("error").get<std::string>().find("'backward 2'"), std::string::npos) << lines[3];
  EXPECT_EQ(lines[4].at("seconds").size(), 1u) << lines[4];
}

// bench infer --serve: a ready line, then each request 'R' answered with R
// timings of the network at --batch, a bad request with an error; and
// bench infer --batch over a folder, with the network's share.
TEST(Cli, BenchInferServesAndBatches) {
  if (!std::filesystem::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  auto r = run_cmd("printf '2\\nlots\\n1\\n' | " + binary() +
                   " bench infer --serve --batch 2 --model monodepth2 --height 64 --width 96");
  ASSERT_EQ(r.code, 0) << r.out;
  std::vector<nlohmann::json> lines;
  size_t pos = 0;
  for (size_t e; (e = r.out.find('\n', pos)) != std::string::npos; pos = e + 1)
    if (r.out[pos] == '{') lines.push_back(nlohmann::json::parse(r.out.substr(pos, e - pos)));
  ASSERT_EQ(lines.size(), 4u) << r.out;
  EXPECT_EQ(lines[0].at("batch").get<int>(), 2);
  ASSERT_EQ(lines[1].at("seconds").size(), 2u) << lines[1];
  for (const auto& s : lines[1].at("seconds")) EXPECT_GT(s.get<double>(), 0);
  EXPECT_NE(lines[2].at("error").get<std::string>().find("'lots'"), std::string::npos) << lines[2];
  EXPECT_EQ(lines[3].at("seconds").size(), 1u) << lines[3];
  r = run("bench infer --json --batch 3 --images 4 --model monodepth2 --height 64 --width 96 --image-height 60 "
          "--image-width 80");
  ASSERT_EQ(r.code, 0) << r.out;
  auto j = nlohmann::json::parse(r.out.substr(r.out.find('{')));
  EXPECT_EQ(j.at("batch").get<int>(), 3);
  for (const char* k : {"one_at_a_time", "pipelined"}) {
    EXPECT_EQ(j.at(k).at("images").get<int>(), 4) << k;
    EXPECT_GT(j.at(k).at("network_share").get<double>(), 0) << k;
    EXPECT_LE(j.at(k).at("network_share").get<double>(), 1.01) << k;
  }
  r = run("bench infer --profile-top 3 --images 1");
  EXPECT_EQ(r.code, 1) << r.out;
  EXPECT_NE(r.out.find("--profile"), std::string::npos) << r.out;
}

TEST(Cli, DumpWritesDotAndJson) {
  if (!std::filesystem::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  auto dir = std::filesystem::temp_directory_path();
  std::string dot = (dir / "clgraph_cli_demo.dot").string(), js = (dir / "clgraph_cli_demo.json").string();
  auto r = run("dump --model demo --backward --out " + dot);
  ASSERT_EQ(r.code, 0) << r.out;
  EXPECT_GT(std::filesystem::file_size(dot), 1000u);
  if (std::system("command -v dot >/dev/null 2>&1") == 0) {
    EXPECT_EQ(std::system(("dot -Tsvg " + dot + " -o /dev/null").c_str()), 0) << "dot rejected the dump";
  }
  r = run("dump --model demo --backward --json --out " + js);
  ASSERT_EQ(r.code, 0) << r.out;
  FILE* f = std::fopen(js.c_str(), "r");
  ASSERT_NE(f, nullptr);
  std::fclose(f);
  std::ifstream in(js);
  auto j = nlohmann::json::parse(in);
  // 2-64-64-1 MLP: 2*64+64 + 64*64+64 + 64+1 parameters.
  EXPECT_EQ(j["totals"]["parameters"].get<int64_t>(), 192 + 4160 + 65);
  EXPECT_GT(j["totals"]["planned_peak_bytes"].get<int64_t>(), 0);
  EXPECT_LE(j["totals"]["planned_peak_bytes"].get<int64_t>(), j["totals"]["naive_bytes"].get<int64_t>());
}

// --low-memory: the convolutions' weight gradients gather their input again
// instead of reading the forward pass's gather, so less is planned (at
// 256x320: at 64x96 the convs that still gather, those with reflection
// padding and the 1x1 stride-2 ones, keep it off the peak).
TEST(Cli, LowMemoryPlansLessActivationMemory) {
  if (!std::filesystem::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  int64_t planned[2] = {0, 0};
  for (int low = 0; low < 2; ++low) {
    auto r = run(std::string("dump --model monoindoor --summary --json --backward --height 256 --width 320") +
                 (low ? " --low-memory" : ""));
    ASSERT_EQ(r.code, 0) << r.out;
    planned[low] = nlohmann::json::parse(r.out)["planned_peak_bytes"].get<int64_t>();
  }
  EXPECT_GT(planned[1], 0);
  EXPECT_LT(planned[1], planned[0]);
}

// Weights of a fresh MonoIndoor++ at 64x96 (its initial values), holding
// only the modules under `keep`, with the configuration in the metadata.
void write_fresh_weights(const std::string& path, const std::vector<std::string>& keep) {
  clg::models::MonoIndoorConfig cfg;
  cfg.height = 64, cfg.width = 96;
  clg::Graph g;
  clg::models::make_monoindoor_nets(g, cfg);
  clg::SafeTensors st;
  for (const auto& t : g.tensors()) {
    bool kept = false;
    for (const auto& k : keep) kept = kept || t.name.rfind(k, 0) == 0;
    if ((t.kind == clg::TensorKind::Param || t.kind == clg::TensorKind::State) && kept)
      st.tensors[t.name] = clg::StoredTensor::from_doubles(t.init.materialise(clg::numel(t.shape)), t.shape, clg::DType::F32);
  }
  st.metadata["config"] = nlohmann::json{{"model", cfg.to_json()}}.dump();
  clg::write_safetensors(path, st);
}

// Depth weights alone (no pose network) run infer, at another resolution
// than they were trained at, and eval, which then gives depth metrics only.
TEST(Cli, DepthOnlyWeightsRunAtAnotherResolution) {
  if (!std::filesystem::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  auto dir = std::filesystem::temp_directory_path() / ("clgraph_depthonly_" + std::to_string(::getpid()));
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  std::string weights = (dir / "depth.safetensors").string(), img = (dir / "room.png").string();
  write_fresh_weights(weights, {"encoder.", "decoder.", "scale."});
  cv::Mat pic(100, 130, CV_8UC3);
  for (int y = 0; y < pic.rows; ++y)
    for (int x = 0; x < pic.cols; ++x) pic.at<cv::Vec3b>(y, x) = cv::Vec3b(x % 256, (y * 5) % 256, (x + y) % 256);
  ASSERT_TRUE(cv::imwrite(img, pic));
  std::string out = (dir / "out").string();
  auto r = run("infer --weights " + weights + " --input " + img + " --height 128 --width 160 --save-raw --out " + out);
  ASSERT_EQ(r.code, 0) << r.out;
  EXPECT_NE(r.out.find("scale.attention.rel_h [3,64] -> [7,64] resampled for 128x160"), std::string::npos) << r.out;
  EXPECT_EQ(clg::data::load_npy(out + "/room_depth.npy").shape, (std::vector<int64_t>{128, 160}));
  EXPECT_EQ(cv::imread(out + "/room_depth.png", cv::IMREAD_UNCHANGED).size(), pic.size());
  r = run("eval --weights " + weights + " --data synthetic --max-frames 2 --json");
  ASSERT_EQ(r.code, 0) << r.out;
  EXPECT_NE(r.out.find("holds no pose network: depth metrics only"), std::string::npos) << r.out;
  auto j = nlohmann::json::parse(r.out.substr(r.out.find('{')));
  EXPECT_EQ(j["depth"]["images"].get<int>(), 2);
  EXPECT_FALSE(j.contains("pose"));
  // Without the scale network the depth network is incomplete: named.
  write_fresh_weights(weights, {"encoder.", "decoder."});
  r = run("infer --weights " + weights + " --input " + img + " --out " + out);
  EXPECT_EQ(r.code, 1) << r.out;
  EXPECT_NE(r.out.find("tensors depth prediction with this configuration reads, e.g. 'scale."), std::string::npos)
      << r.out;
  std::filesystem::remove_all(dir);
}

}  // namespace
