// Parity of the C++ MonoIndoor++ graph with the PyTorch reference
// (tools/torch_reference.py): one training step's outputs, loss and every
// parameter gradient, for all switches on and for Monodepth2, plus the depth
// network in eval mode, and three training steps of `clgraph train` against
// the reference's Adam on the same dumped batches. Both sides run in float32; a float64 run of both
// separates maths mismatches from rounding. Skipped when /usr/bin/python3 has
// no torch.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <random>
#include <set>
#include <sstream>
#include <unistd.h>

#include "graph/autodiff.h"
#include "graph/executor.h"
#include "graph/safetensors.h"
#include "models/monoindoor.h"
#include "op_test_util.h"
#include "train/trainer.h"

namespace clg::test {
namespace {

namespace fs = std::filesystem;
using models::MonoIndoorConfig;


// A scratch directory per test, removed afterwards unless CLGRAPH_KEEP_PARITY
// is set (then its path is printed, to rerun the reference by hand).
struct TempDir {
  fs::path path;
  explicit TempDir(const std::string& name) {
    path = fs::temp_directory_path() / ("clgraph_parity_" + name + "_" + std::to_string(::getpid()));
    fs::remove_all(path);
    fs::create_directories(path);
  }
  ~TempDir() {
    if (std::getenv("CLGRAPH_KEEP_PARITY"))
      std::printf("kept %s\n", path.c_str());
    else
      fs::remove_all(path);
  }
  std::string operator/(const std::string& f) const { return (path / f).string(); }
};

void run_reference(const std::string& args, const std::string& log) {
  std::string cmd = std::string(kPython) + " " + (fs::path(source_dir()) / "tools" / "torch_reference.py").string() + " " + args +
                    " > " + log + " 2>&1";
  int rc = std::system(cmd.c_str());
  if (rc != 0) {
    std::ifstream f(log);
    std::string text((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
    FAIL() << "the PyTorch reference failed (exit " << rc << "):\n" << cmd << "\n" << text;
  }
}

// ------------------------------------------------------------------ synthetic scenes

// Smooth but textured images: a colour gradient, a few large Gaussian blobs
// for the layout and many small ones for texture, squashed into (0, 1) with
// tanh (no clamp kinks). The sources see the same blobs shifted by a few
// pixels, so the warps compare related images. Texture matters: on very
// smooth images SSIM's pool(x^2) - mu^2 cancels so badly that float32
// rounding alone moves PyTorch's own gradients by ~1% (float32 vs float64);
// with texture it is ~1e-4, like real images.
struct Scene {
  std::array<std::vector<double>, 3> color, aug;
  std::array<std::vector<double>, 4> scaled;  // [0] unused: color[0]
  std::vector<double> K, inv_K;
};

Scene make_scene(int64_t N, int64_t H, int64_t W, uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> U(0.0, 1.0);
  Scene s;
  const int64_t P = H * W;
  for (auto& c : s.color) c.assign(static_cast<size_t>(N * 3 * P), 0.0);
  for (auto& c : s.aug) c.assign(static_cast<size_t>(N * 3 * P), 0.0);
  for (int64_t n = 0; n < N; ++n) {
    struct Blob {
      double x, y, r, a[3];
    };
    std::vector<Blob> blobs(86);
    for (size_t i = 0; i < blobs.size(); ++i) {
      Blob& b = blobs[i];
      bool large = i < 6;
      b.x = U(rng) * static_cast<double>(W);
      b.y = U(rng) * static_cast<double>(H);
      b.r = (large ? 0.1 + 0.2 * U(rng) : 0.01 + 0.03 * U(rng)) * static_cast<double>(W);
      for (double& a : b.a) a = (large ? 0.7 : 1.0) * (2.0 * U(rng) - 1.0);
    }
    double gx[3], gy[3], base[3];
    for (int c = 0; c < 3; ++c) {
      gx[c] = (U(rng) - 0.5) / static_cast<double>(W);
      gy[c] = (U(rng) - 0.5) / static_cast<double>(H);
      base[c] = U(rng) - 0.5;
    }
    // Per-sample photometric jitter of the network input (one draw for all
    // frames, as Monodepth2): contrast and brightness, kept inside (0, 1).
    double contrast = 0.8 + 0.4 * U(rng), bright = 0.1 * (U(rng) - 0.5);
    const double shift[3][2] = {{0, 0}, {-2.0 - U(rng), 1.0 * U(rng)}, {2.0 + U(rng), -1.0 * U(rng)}};
    for (int f = 0; f < 3; ++f)
      for (int64_t y = 0; y < H; ++y)
        for (int64_t x = 0; x < W; ++x) {
          double px = static_cast<double>(x) + shift[f][0], py = static_cast<double>(y) + shift[f][1];
          double v[3];
          for (int c = 0; c < 3; ++c) v[c] = base[c] + gx[c] * px + gy[c] * py;
          for (const auto& b : blobs) {
            double e = std::exp(-((px - b.x) * (px - b.x) + (py - b.y) * (py - b.y)) / (2 * b.r * b.r));
            for (int c = 0; c < 3; ++c) v[c] += b.a[c] * e;
          }
          for (int c = 0; c < 3; ++c) {
            double img = 0.5 + 0.45 * std::tanh(v[c]);
            size_t i = static_cast<size_t>(((n * 3 + c) * H + y) * W + x);
            s.color[static_cast<size_t>(f)][i] = img;
            s.aug[static_cast<size_t>(f)][i] = std::clamp(0.5 + contrast * (img - 0.5) + bright, 0.0, 1.0);
          }
        }
  }
  // Scale s of the target: 2^s x 2^s box averages (the loader uses Lanczos;
  // any smooth downsampling exercises the smoothness edges equally).
  for (int sc = 1; sc < 4; ++sc) {
    int64_t f = int64_t{1} << sc, h = H / f, w = W / f;
    auto& out = s.scaled[static_cast<size_t>(sc)];
    out.assign(static_cast<size_t>(N * 3 * h * w), 0.0);
    for (int64_t nc = 0; nc < N * 3; ++nc)
      for (int64_t y = 0; y < h; ++y)
        for (int64_t x = 0; x < w; ++x) {
          double acc = 0;
          for (int64_t dy = 0; dy < f; ++dy)
            for (int64_t dx = 0; dx < f; ++dx) acc += s.color[0][static_cast<size_t>((nc * H + y * f + dy) * W + x * f + dx)];
          out[static_cast<size_t>((nc * h + y) * w + x)] = acc / static_cast<double>(f * f);
        }
  }
  // Monodepth2's normalised K (fx = 0.58 W, principal point at the centre),
  // square pixels, and its exact inverse.
  double fx = 0.58 * static_cast<double>(W), fy = fx, cx = 0.5 * static_cast<double>(W), cy = 0.5 * static_cast<double>(H);
  for (int64_t n = 0; n < N; ++n) {
    std::vector<double> k = {fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0, 0, 0, 0, 1};
    std::vector<double> ik = {1 / fx, 0, -cx / fx, 0, 0, 1 / fy, -cy / fy, 0, 0, 0, 1, 0, 0, 0, 0, 1};
    s.K.insert(s.K.end(), k.begin(), k.end());
    s.inv_K.insert(s.inv_K.end(), ik.begin(), ik.end());
  }
  return s;
}

// ------------------------------------------------------------------ comparisons

std::map<std::string, std::vector<double>> read_all(const std::string& path, std::map<std::string, Shape>* shapes) {
  SafeTensors st = read_safetensors(path);
  std::map<std::string, std::vector<double>> out;
  for (const auto& [name, t] : st.tensors) {
    out[name] = t.to_doubles();
    if (shapes) (*shapes)[name] = t.shape;
  }
  return out;
}

double max_abs(const std::vector<double>& v) {
  double m = 0;
  for (double x : v) m = std::max(m, std::fabs(x));
  return m;
}

double norm2(const std::vector<double>& v) {
  double s = 0;
  for (double x : v) s += x * x;
  return std::sqrt(s);
}

// max |a - b| / max |b|: a relative error that does not blow up on the
// entries near zero.
double rel_max(const std::vector<double>& a, const std::vector<double>& b) {
  if (a.size() != b.size()) return INFINITY;
  double d = 0;
  for (size_t i = 0; i < a.size(); ++i) d = std::max(d, std::fabs(a[i] - b[i]));
  double s = max_abs(b);
  return std::isfinite(d) ? d / std::max(s, 1e-30) : INFINITY;
}

// ||a - b|| / ||b||
double rel_norm(const std::vector<double>& a, const std::vector<double>& b) {
  if (a.size() != b.size()) return INFINITY;
  double d = 0;
  for (size_t i = 0; i < a.size(); ++i) d += (a[i] - b[i]) * (a[i] - b[i]);
  d = std::sqrt(d);
  return std::isfinite(d) ? d / std::max(norm2(b), 1e-30) : INFINITY;
}

// Parameters and BN running statistics: what a checkpoint holds and what
// the reference's state_dict has (other state, e.g. step counters, is not).
std::vector<std::string> model_tensor_names(const Graph& g, StateStore& store) {
  std::vector<std::string> names;
  for (const auto& t : g.tensors()) {
    bool bn_stat = t.name.size() > 13 && (t.name.ends_with(".running_mean") || t.name.ends_with(".running_var"));
    if ((t.kind == TensorKind::Param || (t.kind == TensorKind::State && bn_stat)) && store.has(t.name))
      names.push_back(t.name);
  }
  return names;
}

MonoIndoorConfig tiny(MonoIndoorConfig c) {
  c.height = 64;
  c.width = 96;
  c.batch = 2;
  c.automask_noise = false;  // the two sides draw different noise
  c.scale.dropout = 0.0;     // and different dropout masks
  c.seed = 3;
  return c;
}

// One training step on both sides: name -> values for the outputs and
// "grad.<param>" for every parameter gradient.
struct Step {
  std::map<std::string, std::vector<double>> cpp, ref;
  std::map<std::string, Shape> shapes, ref_shapes;
  std::vector<std::string> outputs;  // forward outputs compared
  std::vector<std::string> params;   // trainable parameters of the C++ graph
  std::set<std::string> with_grad;   // those the C++ backward reaches
};

Step run_step(const MonoIndoorConfig& cfg, DType dtype, const std::string& label) {
  Step r;
  TempDir dir(label);
  Graph g(dtype);
  auto nets = models::make_monoindoor_nets(g, cfg);
  auto in = models::make_monoindoor_inputs(g, cfg);
  auto st = models::build_monoindoor_step(g, nets, in);
  Gradients grads = backward(st.loss);

  std::map<std::string, Tensor> outs;
  for (int s = 0; s < 4; ++s) outs["disp_" + std::to_string(s)] = st.target.disp[static_cast<size_t>(s)];
  outs["depth_0"] = st.target.depth[0];
  if (st.target.scale.valid()) outs["scale"] = st.target.scale;
  outs["pose_-1"] = st.pose[0];
  outs["pose_+1"] = st.pose[1];
  outs["loss"] = st.loss;
  outs["photometric"] = st.photometric;
  outs["smoothness"] = st.smoothness;
  if (st.consistency.valid()) outs["consistency"] = st.consistency;
  std::vector<Tensor> read_list;
  for (auto& [k, t] : outs) {
    read_list.push_back(t);
    r.outputs.push_back(k);
  }
  for (auto& [id, t] : grads.of_param) {
    read_list.push_back(t);
    outs["grad." + g.tensor(id).name] = t;
    r.with_grad.insert(g.tensor(id).name);
  }
  for (const auto& p : g.params()) r.params.push_back(p.name());

  StateStore store(runtime());
  Executable exe(runtime(), g, store, {read_list});
  // Saved before the run: a training-mode run updates the running statistics.
  save_state(dir / "weights.safetensors", store, model_tensor_names(g, store), {{"label", label}});

  Scene sc = make_scene(cfg.batch, cfg.height, cfg.width, 11);
  SafeTensors inputs;
  auto put = [&](Tensor t, const std::vector<double>& v) {
    exe.set_input(t, v);
    inputs.tensors[t.name()] = StoredTensor::from_doubles(v, t.shape(), dtype);
  };
  for (size_t f = 0; f < 3; ++f) {
    put(in.color[f], sc.color[f]);
    put(in.color_aug[f], sc.aug[f]);
  }
  for (size_t s = 1; s < 4; ++s) put(in.target_scaled[s], sc.scaled[s]);
  put(in.K, sc.K);
  put(in.inv_K, sc.inv_K);
  exe.set_input(in.step, std::vector<double>{0.0});
  write_safetensors(dir / "inputs.safetensors", inputs);
  {
    std::ofstream c(dir / "config.json");
    c << cfg.to_json().dump(2);
  }
  exe.run();
  // The C++ results next to the reference's, for diagnosis with CLGRAPH_KEEP_PARITY.
  SafeTensors mine;
  for (auto& [name, t] : outs) {
    r.cpp[name] = exe.read(t);
    r.shapes[name] = t.shape();
    mine.tensors[name] = StoredTensor::from_doubles(r.cpp[name], t.shape(), dtype);
  }
  write_safetensors(dir / "cpp.safetensors", mine);

  run_reference("--weights " + (dir / "weights.safetensors") + " --inputs " + (dir / "inputs.safetensors") +
                    " --config " + (dir / "config.json") + " --out " + (dir / "ref.safetensors") +
                    (dtype == DType::F64 ? " --double" : ""),
                dir / "ref.log");
  if (!::testing::Test::HasFatalFailure()) r.ref = read_all(dir / "ref.safetensors", &r.ref_shapes);
  return r;
}

// The key bias's gradient is zero in exact arithmetic: it adds q_i . b_k to
// every logit of query i, and the softmax over j ignores a per-row constant.
// Its relative error is meaningless; both sides must give ~0 instead.
const char* kZeroGradient = "scale.attention.key.bias";

struct Report {
  double disp = 0, loss = 0, other = 0, grad_median = 0, grad_worst = 0;
  std::string other_name, grad_worst_name;
  std::vector<std::string> over;  // gradients beyond the tolerance
  size_t params = 0;
};

// EXPECTs the outputs within out_tol and returns every gradient's error; the
// caller decides about gradients beyond grad_tol.
Report compare(const Step& s, const std::string& label, double out_tol, double grad_tol) {
  Report r;
  for (const auto& name : s.outputs) {
    auto it = s.ref.find(name);
    if (it == s.ref.end()) {
      ADD_FAILURE() << label << ": the reference did not write '" << name << "'";
      continue;
    }
    EXPECT_EQ(s.ref_shapes.at(name), s.shapes.at(name)) << label << ": " << name;
    double e = rel_max(s.cpp.at(name), it->second);
    if (name.rfind("disp_", 0) == 0) {
      r.disp = std::max(r.disp, e);
    } else if (name == "loss") {
      r.loss = e;
    } else if (e > r.other) {
      r.other = e;
      r.other_name = name;
    }
    EXPECT_LE(e, out_tol) << label << ": output " << name << ", C++ first value " << s.cpp.at(name)[0]
                          << " vs PyTorch " << it->second[0];
  }
  if (s.ref.count("loss")) {
    EXPECT_GT(s.ref.at("loss").at(0), 0.0);
  }
  // The same parameter set on both sides, each reached by the backward.
  for (const auto& p : s.params) {
    EXPECT_TRUE(s.with_grad.count(p)) << label << ": parameter " << p << " gets no gradient";
    EXPECT_TRUE(s.ref.count("grad." + p)) << label << ": the reference has no parameter " << p;
  }
  for (const auto& [name, v] : s.ref)
    if (name.rfind("grad.", 0) == 0) {
      EXPECT_TRUE(s.with_grad.count(name.substr(5))) << label << ": C++ has no gradient for " << name;
    }
  std::vector<double> errs;
  for (const auto& p : s.with_grad) {
    auto it = s.ref.find("grad." + p);
    if (it == s.ref.end()) continue;
    const auto& mine = s.cpp.at("grad." + p);
    if (p == kZeroGradient) {
      const auto& kw = s.ref.at("grad.scale.attention.key.weight");
      EXPECT_LE(norm2(mine), 1e-4 * norm2(kw)) << label << ": " << p << " must have a ~zero gradient";
      EXPECT_LE(norm2(it->second), 1e-4 * norm2(kw)) << label << ": the reference's " << p;
      continue;
    }
    if (!(norm2(it->second) > 0.0)) {
      ADD_FAILURE() << label << ": the reference gradient of " << p << " is zero: the check would be vacuous";
      continue;
    }
    double e = rel_norm(mine, it->second);
    errs.push_back(e);
    if (e > r.grad_worst) r.grad_worst = e, r.grad_worst_name = p;
    if (e > grad_tol) r.over.push_back(p);
  }
  r.params = errs.size();
  if (!errs.empty()) {
    std::sort(errs.begin(), errs.end());
    r.grad_median = errs[errs.size() / 2];
  }
  std::printf(
      "[parity %s] %zu parameter gradients: disparity rel err %.3g, loss rel err %.3g, other outputs %.3g (%s), "
      "gradient ||diff||/||g|| median %.3g, worst %.3g (%s), %zu above %.0e\n",
      label.c_str(), r.params, r.disp, r.loss, r.other, r.other_name.c_str(), r.grad_median, r.grad_worst,
      r.grad_worst_name.c_str(), r.over.size(), grad_tol);
  return r;
}

constexpr double kOutputTol = 1e-4;    // disparities, loss and the other forward outputs (relative)
constexpr double kGradTol = 1e-3;      // ||g_cpp - g_torch|| / ||g_torch|| per parameter
constexpr double kRoundingCap = 1e-2;  // the most a float32 rounding effect may move a gradient
constexpr double kF64OutputTol = 1e-9, kF64GradTol = 1e-7;
// The C++ float32 gradients, measured against the exact (float64) ones, may
// be at most this much less accurate than PyTorch's float32 gradients are
// (median over all parameters).
constexpr double kAccuracyRatio = 3.0;

double median(std::vector<double> v) {
  if (v.empty()) return 0.0;
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

// Both sides run the step in float64 on the same weights and inputs (the
// maths check: every gradient within kF64GradTol, far inside the required
// 1e-3), and in float32 (outputs within kOutputTol, gradients within
// kGradTol).
//
// Float32 gradients of this network are not a smooth function of rounding:
// a ReLU input or a max-pool near-tie within float32 rounding of its kink
// goes one way in one run and the other way in the other, and when that
// happens in layer3/layer4 (12 values per channel at 64x96, batch 2) the
// single element moves every earlier encoder gradient by 2e-3..2e-2.
// PyTorch does this against itself: on these inputs its float32 conv1
// weight gradient is 6e-3 from its float64 one, and with 2% pixel noise
// added 66 and 78 of its 191 float32 gradients are beyond 1e-3 of float64
// (docs/parity.md). So a float32 gradient beyond kGradTol is accepted only
// when the float64 run proves both sides compute the same gradient and the
// float32 difference stays under kRoundingCap; and overall the C++ float32
// gradients must be about as close to the exact ones as PyTorch's are.
void check_training_parity(const MonoIndoorConfig& cfg, const std::string& name) {
  Step s32 = run_step(cfg, DType::F32, name + "_f32");
  if (::testing::Test::HasFatalFailure()) return;
  Report r32 = compare(s32, name + "_f32", kOutputTol, kGradTol);
  if (!device_has_fp64()) {
    for (const auto& p : r32.over)
      ADD_FAILURE() << name << ": gradient of " << p << " differs by "
                    << rel_norm(s32.cpp.at("grad." + p), s32.ref.at("grad." + p))
                    << " and the device has no fp64 to show it is rounding";
    return;
  }
  Step s64 = run_step(cfg, DType::F64, name + "_f64");
  if (::testing::Test::HasFatalFailure()) return;
  Report r64 = compare(s64, name + "_f64", kF64OutputTol, kF64GradTol);
  EXPECT_TRUE(r64.over.empty()) << name << ": in float64 the gradients of " << r64.over.size()
                                << " parameters differ, first " << (r64.over.empty() ? "" : r64.over[0]);

  // Distance of each side's float32 gradients from the exact ones.
  std::vector<double> cpp_err, torch_err;
  size_t torch_over = 0;
  for (const auto& p : s32.with_grad) {
    const std::string k = "grad." + p;
    if (p == kZeroGradient || !s64.ref.count(k) || !s32.ref.count(k)) continue;
    cpp_err.push_back(rel_norm(s32.cpp.at(k), s64.ref.at(k)));
    torch_err.push_back(rel_norm(s32.ref.at(k), s64.ref.at(k)));
    if (torch_err.back() > kGradTol) ++torch_over;
  }
  double cpp_median = median(cpp_err), torch_median = median(torch_err);
  std::printf(
      "[parity %s] float32 against float64: C++ median %.3g, PyTorch median %.3g; PyTorch float32 beyond %.0e of "
      "float64 on %zu of %zu gradients\n",
      name.c_str(), cpp_median, torch_median, kGradTol, torch_over, torch_err.size());
  EXPECT_LE(cpp_median, kAccuracyRatio * torch_median)
      << name << ": the C++ float32 gradients are much further from float64 than PyTorch's";
  EXPECT_LE(cpp_median, kGradTol) << name;

  for (const auto& p : r32.over) {
    const std::string k = "grad." + p;
    double e32 = rel_norm(s32.cpp.at(k), s32.ref.at(k)), e64 = rel_norm(s64.cpp.at(k), s64.ref.at(k));
    EXPECT_TRUE(e32 <= kRoundingCap && e64 <= kF64GradTol)
        << name << ": gradient of " << p << " differs by " << e32 << " in float32 and " << e64 << " in float64";
    std::printf("[parity %s] %s: float32 %.3g (C++ %.3g and PyTorch %.3g from float64), float64 %.3g\n",
                name.c_str(), p.c_str(), e32, rel_norm(s32.cpp.at(k), s64.ref.at(k)),
                rel_norm(s32.ref.at(k), s64.ref.at(k)), e64);
  }
}

// The training steps compile every kernel of the training graph twice, in
// float and in double (minutes from empty kernel caches on 2 cores): long
// tests (ctest label long). The default suite compares the depth and scale
// networks' inference (all switches on).
TEST(ParityLong, TrainingStepAllSwitchesOn) {
  CLG_REQUIRE_TORCH("parity with the PyTorch reference");
  MonoIndoorConfig cfg = tiny(MonoIndoorConfig{});
  ASSERT_TRUE(cfg.residual_pose && cfg.depth_factorization && cfg.coord_encoding && cfg.depth_consistency &&
              cfg.scale.attention && cfg.scale.probabilistic);
  check_training_parity(cfg, "monoindoor");
}

TEST(ParityLong, TrainingStepMonodepth2) {
  CLG_REQUIRE_TORCH("parity with the PyTorch reference");
  check_training_parity(tiny(MonoIndoorConfig::monodepth2()), "monodepth2");
}

// The coarse photometric term (not in the papers) at 1/4 on the Monodepth2
// step: its downsampling, scaled intrinsics and automasked minimum.
TEST(ParityLong, TrainingStepMonodepth2CoarsePhotometric) {
  CLG_REQUIRE_TORCH("parity with the PyTorch reference");
  MonoIndoorConfig cfg = tiny(MonoIndoorConfig::monodepth2());
  cfg.coarse_photometric_scale = 2;
  cfg.coarse_photometric_weight = 0.7;
  check_training_parity(cfg, "monodepth2_coarse");
}

// Three steps of the training run (data loader, warm-up schedule, Adam and its
// state) against torch_reference.py --mode train-steps on the batches that
// --dump-steps writes: the loss of steps 2 and 3 depends on both sides'
// optimizer updates, which the single-step tests do not exercise. A long
// test (ctest label long) beside the single steps: PyTorch trains too. The
// default suite checks Adam against a plain C++ reference over five steps
// (test_graph) and the schedule itself (test_learning).
TEST(ParityLong, TrainingRunThreeSteps) {
  CLG_REQUIRE_TORCH("parity with the PyTorch reference");
  TempDir dir("train_steps");
  TrainOptions o;
  o.model = tiny(MonoIndoorConfig::monodepth2());
  o.synthetic_frames = 8;
  o.steps = 3;
  o.lr = 1e-3;
  o.warmup_steps = 2;
  o.evaluate = false;
  o.progress = false;
  o.out_dir = dir / "run";
  o.dump_dir = dir / "dump";
  std::ostringstream out;
  const TrainResult res = train(runtime(), o, out);
  ASSERT_EQ(res.losses.size(), 3u);
  run_reference("--mode train-steps --steps-dir " + o.dump_dir + " --steps 3 --lr 1e-3 --warmup-steps 2 --out-log " +
                    (dir / "ref.jsonl"),
                dir / "ref.log");
  if (HasFatalFailure()) return;
  std::ifstream f(dir / "ref.jsonl");
  std::vector<double> ref, lr;
  for (std::string line; std::getline(f, line);) {
    const auto j = nlohmann::json::parse(line);
    ref.push_back(j.at("loss").get<double>());
    lr.push_back(j.at("lr").get<double>());
  }
  ASSERT_EQ(ref.size(), 3u);
  // Adam's first updates are about lr * sign(g), so float32 rounding of
  // gradients near zero already moves step 3's loss by ~5e-4 (PyTorch
  // float32 against float64: 1e-4); a learning rate 10% off moves step 2's
  // by 7e-3.
  const double tol[3] = {kOutputTol, 1e-3, 2e-3};
  for (size_t i = 0; i < 3; ++i) {
    EXPECT_NEAR(lr[i], learning_rate(o, static_cast<int64_t>(i + 1), 0, o.steps), 1e-12) << "step " << i + 1;
    EXPECT_LE(std::fabs(res.losses[i] - ref[i]), tol[i] * ref[i])
        << "step " << i + 1 << ": clgraph loss " << res.losses[i] << ", PyTorch " << ref[i];
  }
  std::printf("[parity train-steps] losses %.6f %.6f %.6f, PyTorch %.6f %.6f %.6f\n", res.losses[0], res.losses[1],
              res.losses[2], ref[0], ref[1], ref[2]);
}

// The depth and scale networks in eval mode (BN running statistics, no
// dropout) on one image batch, all switches on.
TEST(Parity, InferenceDepthNetwork) {
  CLG_REQUIRE_TORCH("parity with the PyTorch reference");
  TempDir dir("infer");
  MonoIndoorConfig cfg = tiny(MonoIndoorConfig{});
  cfg.scale.dropout = 0.5;  // eval mode: dropout must be the identity on both sides
  Graph g;
  auto nets = models::make_monoindoor_nets(g, cfg);
  Tensor image = g.input("image", {cfg.batch, 3, cfg.height, cfg.width});
  auto p = models::predict_depth(nets, image, /*training=*/false, 1);
  StateStore store(runtime());
  Executable exe(runtime(), g, store, {{p.disp[0], p.depth[0], p.scale}});
  // Running statistics away from their (0, 1) initial values, so that eval
  // mode visibly uses them.
  auto names = model_tensor_names(g, store);
  uint64_t k = 0;
  for (const auto& n : names) {
    if (n.ends_with(".running_mean"))
      store.write(n, random_values(numel(store.shape(n)), -0.2, 0.2, 100 + k++));
    else if (n.ends_with(".running_var"))
      store.write(n, random_values(numel(store.shape(n)), 0.5, 2.0, 100 + k++));
  }
  save_state(dir / "weights.safetensors", store, names, {});
  Scene sc = make_scene(cfg.batch, cfg.height, cfg.width, 5);
  exe.set_input(image, sc.color[0]);
  SafeTensors img;
  img.tensors["image"] = StoredTensor::from_doubles(sc.color[0], image.shape(), DType::F32);
  write_safetensors(dir / "image.safetensors", img);
  {
    std::ofstream c(dir / "config.json");
    c << cfg.to_json().dump(2);
  }
  exe.run();
  run_reference("--mode infer --weights " + (dir / "weights.safetensors") + " --image " + (dir / "image.safetensors") +
                    " --config " + (dir / "config.json") + " --out " + (dir / "ref.safetensors"),
                dir / "ref.log");
  if (HasFatalFailure()) return;
  auto ref = read_all(dir / "ref.safetensors", nullptr);
  auto disp = exe.read(p.disp[0]);
  double disp_err = 0;
  for (size_t i = 0; i < disp.size(); ++i) disp_err = std::max(disp_err, std::fabs(disp[i] - ref["disp_0"].at(i)));
  EXPECT_LT(disp_err, 1e-4);
  double depth_err = rel_max(exe.read(p.depth[0]), ref["depth"]);
  EXPECT_LT(depth_err, 1e-4);
  double scale_err = rel_max(exe.read(p.scale), ref["scale"]);
  EXPECT_LT(scale_err, 1e-4);
  // The disparity must vary, or the comparison says little.
  auto [lo, hi] = std::minmax_element(ref["disp_0"].begin(), ref["disp_0"].end());
  EXPECT_GT(*hi - *lo, 1e-3);
  std::printf("[parity infer] disp_0 max abs err %.3g (range %.4f..%.4f), depth rel err %.3g, scale rel err %.3g\n",
              disp_err, *lo, *hi, depth_err, scale_err);
}

}  // namespace
}  // namespace clg::test
