// tools/convert_monodepth2.py on synthetic checkpoints in Monodepth2's
// released layout (and a torchvision resnet18), written by torch in the test:
// names and shapes against the C++ graph, values, the pose encoder's conv1
// construction, errors, and inference parity of a converted checkpoint in
// the C++ depth network against the PyTorch reference. Skipped when
// /usr/bin/python3 has no torch.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <unistd.h>

#include "graph/executor.h"
#include "graph/safetensors.h"
#include "models/monoindoor.h"
#include "models/scale_regressor.h"
#include "op_test_util.h"
#include "train/weights_file.h"

namespace clg::test {
namespace {

namespace fs = std::filesystem;
using models::MonoIndoorConfig;


// Writes Monodepth2-layout checkpoints with random weights (the layout of
// its networks/*.py: ResnetEncoder keeps torchvision's fc; the decoder is
// the ModuleList of ConvBlock(Conv3x3) and Conv3x3 in upconv(4,0) ...
// dispconv(3) order; the pose encoder's conv1 takes 6 channels; encoder.pth
// carries height/width/use_stereo) plus a torchvision resnet18 state_dict,
// broken variants, and originals.safetensors with every tensor under
// "<file>:<key>" for the value checks. Written independently of
// tools/torch_reference.py so that a layout mistake there would show.
const char* kMakeCheckpoints = R"PY(
import sys, torch, torchvision
sys.dont_write_bytecode = True
sys.path.insert(0, sys.argv[3])
import safetensors_io
out = sys.argv[1]
torch.manual_seed(int(sys.argv[2]))
originals = {}

def randomise(sd):
    for k, v in sd.items():
        if k.endswith("running_var"): sd[k] = torch.rand_like(v) + 0.5
        elif k.endswith("running_mean"): sd[k] = 0.1 * torch.randn_like(v)
        elif k.endswith("num_batches_tracked"): sd[k] = torch.tensor(12345)
        elif "bn" in k or "downsample.1" in k: sd[k] = (1.0 if k.endswith("weight") else 0.0) + 0.1 * torch.randn_like(v)
    return sd

def save(sd, name):
    torch.save(sd, f"{out}/{name}")
    for k, v in sd.items():
        if torch.is_tensor(v) and v.is_floating_point(): originals[f"{name}:{k}"] = v.numpy()

enc = {"encoder." + k: v for k, v in randomise(torchvision.models.resnet18().state_dict()).items()}
enc.update(height=192, width=640, use_stereo=False)
save(enc, "encoder.pth")

ENC, DEC = [64, 64, 128, 256, 512], [16, 32, 64, 128, 256]
dec, i = {}, 0
for l in range(4, -1, -1):
    for cin in (ENC[4] if l == 4 else DEC[l + 1], DEC[l] + (ENC[l - 1] if l > 0 else 0)):
        for k, v in torch.nn.Conv2d(cin, DEC[l], 3).state_dict().items(): dec[f"decoder.{i}.conv.conv.{k}"] = v
        i += 1
for s in range(4):
    for k, v in torch.nn.Conv2d(DEC[s], 1, 3).state_dict().items(): dec[f"decoder.{i}.conv.{k}"] = v
    i += 1
save(dec, "depth.pth")

pe = randomise(torchvision.models.resnet18().state_dict())
pe["conv1.weight"] = torch.nn.Conv2d(6, 64, 7, 2, 3, bias=False).weight.detach().clone()
save({"encoder." + k: v for k, v in pe.items()}, "pose_encoder.pth")

pd = {}
for j, (cin, cout, ks) in enumerate([(512, 256, 1), (256, 256, 3), (256, 256, 3), (256, 12, 1)]):
    for k, v in torch.nn.Conv2d(cin, cout, ks).state_dict().items(): pd[f"net.{j}.{k}"] = v
save(pd, "pose.pth")

save(randomise(torchvision.models.resnet18().state_dict()), "resnet18.pth")

bad = dict(dec); bad["decoder.0.conv.conv.weight"] = torch.zeros(16, 512, 3, 3)
torch.save(bad, f"{out}/bad_depth.pth")
bp = {"encoder." + k: v for k, v in pe.items()}; bp["encoder.conv1.weight"] = torch.zeros(64, 9, 7, 7)
torch.save(bp, f"{out}/bad_pose_encoder.pth")
safetensors_io.write(f"{out}/originals.safetensors", originals)
)PY";

struct Workdir {
  fs::path path;
  Workdir() {
    path = fs::temp_directory_path() / ("clgraph_convert_" + std::to_string(::getpid()));
    fs::remove_all(path);
    fs::create_directories(path);
  }
  ~Workdir() {
    if (!std::getenv("CLGRAPH_KEEP_PARITY")) fs::remove_all(path);
  }
  std::string operator/(const std::string& f) const { return (path / f).string(); }
};

// Runs a command, returning its exit status and its output.
int run(const std::string& cmd, std::string* output) {
  std::string log = (fs::temp_directory_path() / ("clgraph_convert_log_" + std::to_string(::getpid()))).string();
  int rc = std::system((cmd + " > " + log + " 2>&1").c_str());
  std::ifstream f(log);
  *output = std::string((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  fs::remove(log);
  return rc;
}

std::string tools() { return (fs::path(source_dir()) / "tools").string(); }

// The checkpoints are made once per process (torch start-up is seconds).
const Workdir& checkpoints() {
  static Workdir d;  // removed at exit
  static const bool made = [] {
    std::ofstream(d / "make.py") << kMakeCheckpoints;
    std::string out;
    int rc = run(std::string(kPython) + " " + (d / "make.py") + " " + d.path.string() + " 7 " + tools(), &out);
    if (rc != 0) ADD_FAILURE() << "making the synthetic checkpoints failed:\n" << out;
    return rc == 0;
  }();
  (void)made;
  return d;
}

int convert(const std::string& args, std::string* output) {
  return run(std::string(kPython) + " " + tools() + "/convert_monodepth2.py " + args, output);
}

std::map<std::string, StoredTensor> read(const std::string& path) { return read_safetensors(path).tensors; }

std::vector<double> values(const std::map<std::string, StoredTensor>& m, const std::string& k) {
  auto it = m.find(k);
  if (it == m.end()) {
    ADD_FAILURE() << "no tensor '" << k << "'";
    return {};
  }
  return it->second.to_doubles();
}

// Parameters and BN statistics of the model, name -> shape.
std::map<std::string, Shape> model_tensors(const MonoIndoorConfig& cfg) {
  Graph g;
  models::make_monoindoor_nets(g, cfg);
  std::map<std::string, Shape> m;
  for (const auto& t : g.tensors())
    if (t.kind == TensorKind::Param || (t.kind == TensorKind::State && t.name.find(".running_") != std::string::npos))
      m[t.name] = t.shape;
  return m;
}

bool under(const std::string& name, const std::string& module) { return name.rfind(module + ".", 0) == 0; }

// conv1 of the pose encoder [64, C, 7, 7]: the slice of input channels [c0, c1).
std::vector<double> channels(const std::vector<double>& w, int64_t C, int64_t c0, int64_t c1) {
  std::vector<double> out;
  for (int64_t o = 0; o < 64; ++o)
    for (int64_t c = c0; c < c1; ++c)
      for (int64_t i = 0; i < 49; ++i) out.push_back(w[static_cast<size_t>((o * C + c) * 49 + i)]);
  return out;
}

std::vector<double> scaled(std::vector<double> v, double s) {
  for (double& x : v) x *= s;
  return v;
}

double max_diff(const std::vector<double>& a, const std::vector<double>& b) {
  if (a.size() != b.size()) return INFINITY;
  double d = 0;
  for (size_t i = 0; i < a.size(); ++i) d = std::max(d, std::fabs(a[i] - b[i]));
  return d;
}

TEST(Convert, Monodepth2FilesToCoordinatePoseEncoder) {
  CLG_REQUIRE_TORCH("the converter");
  const auto& d = checkpoints();
  std::string out;
  ASSERT_EQ(convert("--encoder " + (d / "encoder.pth") + " --depth " + (d / "depth.pth") + " --pose-encoder " +
                        (d / "pose_encoder.pth") + " --pose " + (d / "pose.pth") + " --out " + (d / "md2.safetensors"),
                    &out),
            0)
      << out;
  SafeTensors st = read_safetensors(d / "md2.safetensors");
  auto conv = st.tensors;
  auto orig = read(d / "originals.safetensors");
  auto model = model_tensors(MonoIndoorConfig{});  // all switches on: 8-channel pose input
  // Names and shapes are the C++ graph's; whole modules, nothing else.
  for (const auto& [name, t] : conv) {
    ASSERT_TRUE(model.count(name)) << "'" << name << "' is not a tensor of the C++ model";
    EXPECT_EQ(t.shape, model[name]) << name;
    EXPECT_EQ(t.dtype, "F32") << name;
  }
  size_t expected = 0;
  for (const auto& [name, shape] : model)
    if (under(name, "encoder") || under(name, "decoder") || under(name, "pose_encoder") || under(name, "pose")) {
      ++expected;
      EXPECT_TRUE(conv.count(name)) << "the converted file lacks '" << name << "'";
    }
  EXPECT_EQ(conv.size(), expected) << "pose_residual and scale are not in Monodepth2's files";
  EXPECT_EQ(st.metadata["monodepth2_height"], "192");
  EXPECT_EQ(st.metadata["monodepth2_width"], "640");
  // Values copied as they are (float32 on both sides: exact).
  EXPECT_EQ(values(conv, "encoder.layer3.1.conv2.weight"), values(orig, "encoder.pth:encoder.layer3.1.conv2.weight"));
  EXPECT_EQ(values(conv, "encoder.bn1.running_var"), values(orig, "encoder.pth:encoder.bn1.running_var"));
  EXPECT_EQ(values(conv, "decoder.13.conv.bias"), values(orig, "depth.pth:decoder.13.conv.bias"));
  EXPECT_EQ(values(conv, "decoder.9.conv.conv.weight"), values(orig, "depth.pth:decoder.9.conv.conv.weight"));
  EXPECT_EQ(values(conv, "pose.net.3.weight"), values(orig, "pose.pth:net.3.weight"));
  EXPECT_EQ(values(conv, "pose_encoder.encoder.layer4.0.downsample.1.running_mean"),
            values(orig, "pose_encoder.pth:encoder.layer4.0.downsample.1.running_mean"));
  // conv1: the 6 RGB channels as they are, then two zero coordinate kernels.
  auto w = values(conv, "pose_encoder.encoder.conv1.weight");
  ASSERT_EQ(w.size(), 64u * 8 * 49);
  EXPECT_EQ(channels(w, 8, 0, 6), values(orig, "pose_encoder.pth:encoder.conv1.weight"));
  EXPECT_EQ(max_diff(channels(w, 8, 6, 8), std::vector<double>(64 * 2 * 49, 0.0)), 0.0);

  // With --pose-residual-from-pose the residual decoder starts as the pose decoder.
  ASSERT_EQ(convert("--pose " + (d / "pose.pth") + " --pose-residual-from-pose --out " + (d / "res.safetensors"), &out), 0)
      << out;
  auto res = read(d / "res.safetensors");
  EXPECT_EQ(res.size(), 16u);
  EXPECT_EQ(values(res, "pose_residual.net.1.weight"), values(orig, "pose.pth:net.1.weight"));
}

TEST(Convert, ImageNetResNetInitialisesBothEncoders) {
  CLG_REQUIRE_TORCH("the converter");
  const auto& d = checkpoints();
  auto orig = read(d / "originals.safetensors");
  auto w3 = values(orig, "resnet18.pth:conv1.weight");
  std::string out;
  // 8 channels, zero coordinate kernels.
  ASSERT_EQ(convert("--imagenet " + (d / "resnet18.pth") + " --out " + (d / "in8.safetensors"), &out), 0) << out;
  auto c8 = read(d / "in8.safetensors");
  auto model = model_tensors(MonoIndoorConfig{});
  for (const auto& [name, t] : c8) {
    ASSERT_TRUE(model.count(name)) << name;
    EXPECT_EQ(t.shape, model[name]) << name;
    EXPECT_TRUE(under(name, "encoder") || under(name, "pose_encoder")) << name;
  }
  EXPECT_FALSE(c8.count("encoder.fc.weight"));
  EXPECT_EQ(values(c8, "encoder.conv1.weight"), w3);
  EXPECT_EQ(values(c8, "encoder.layer2.0.downsample.0.weight"), values(orig, "resnet18.pth:layer2.0.downsample.0.weight"));
  EXPECT_EQ(values(c8, "pose_encoder.encoder.layer1.1.bn2.bias"), values(orig, "resnet18.pth:layer1.1.bn2.bias"));
  auto p8 = values(c8, "pose_encoder.encoder.conv1.weight");
  ASSERT_EQ(p8.size(), 64u * 8 * 49);
  // Spec 1.3/2.5: the ImageNet kernel repeated for both images and halved.
  EXPECT_LE(max_diff(channels(p8, 8, 0, 3), scaled(w3, 0.5)), 1e-7);
  EXPECT_LE(max_diff(channels(p8, 8, 3, 6), scaled(w3, 0.5)), 1e-7);
  EXPECT_EQ(max_diff(channels(p8, 8, 6, 8), std::vector<double>(64 * 2 * 49, 0.0)), 0.0);

  // 6 channels (coordinates off), from the model configuration.
  {
    std::ofstream c(d / "md2.json");
    c << MonoIndoorConfig::monodepth2().to_json().dump();
  }
  ASSERT_EQ(convert("--imagenet " + (d / "resnet18.pth") + " --config " + (d / "md2.json") + " --out " +
                        (d / "in6.safetensors"),
                    &out),
            0)
      << out;
  auto p6 = values(read(d / "in6.safetensors"), "pose_encoder.encoder.conv1.weight");
  ASSERT_EQ(p6.size(), 64u * 6 * 49);
  EXPECT_LE(max_diff(channels(p6, 6, 3, 6), scaled(w3, 0.5)), 1e-7);

  // Random coordinate kernels: N(0, sqrt(2 / fan_out)), seeded, RGB part unchanged.
  auto random_coords = [&](int seed) {
    std::string o;
    std::string f = d / ("rnd" + std::to_string(seed) + ".safetensors");
    EXPECT_EQ(convert("--imagenet " + (d / "resnet18.pth") + " --coord-init random --seed " + std::to_string(seed) +
                          " --out " + f,
                      &o),
              0)
        << o;
    return values(read(f), "pose_encoder.encoder.conv1.weight");
  };
  auto r1 = random_coords(1), r2 = random_coords(2);
  ASSERT_EQ(r1.size(), 64u * 8 * 49);
  EXPECT_EQ(channels(r1, 8, 0, 6), channels(p8, 8, 0, 6));
  auto k1 = channels(r1, 8, 6, 8);
  double ss = 0;
  for (double v : k1) ss += v * v;
  double std_dev = std::sqrt(ss / static_cast<double>(k1.size())), want = std::sqrt(2.0 / (64 * 49));
  EXPECT_NEAR(std_dev, want, 0.1 * want);
  EXPECT_GT(max_diff(k1, channels(r2, 8, 6, 8)), 0.0) << "the seed must change the draw";
}

TEST(Convert, RefusesMismatchedFiles) {
  CLG_REQUIRE_TORCH("the converter");
  const auto& d = checkpoints();
  std::string out;
  EXPECT_NE(convert("--depth " + (d / "bad_depth.pth") + " --out " + (d / "bad.safetensors"), &out), 0);
  EXPECT_NE(out.find("decoder.0.conv.conv.weight"), std::string::npos) << out;
  EXPECT_NE(out.find("[16, 512, 3, 3]"), std::string::npos) << out;
  EXPECT_NE(convert("--pose-encoder " + (d / "bad_pose_encoder.pth") + " --out " + (d / "bad.safetensors"), &out), 0);
  EXPECT_NE(out.find("9 input channels"), std::string::npos) << out;
  // A Monodepth2 encoder passed as the ImageNet network.
  EXPECT_NE(convert("--imagenet " + (d / "encoder.pth") + " --out " + (d / "bad.safetensors"), &out), 0);
  EXPECT_NE(out.find("--encoder"), std::string::npos) << out;
  EXPECT_FALSE(fs::exists(d / "bad.safetensors"));
}

// Spec issue #5 item 4: a converted Monodepth2 checkpoint in the C++ depth
// network (eval mode) gives PyTorch's disparity.
TEST(Convert, ConvertedMonodepth2InferenceMatchesPyTorch) {
  CLG_REQUIRE_TORCH("the converter");
  const auto& d = checkpoints();
  std::string out;
  ASSERT_EQ(convert("--encoder " + (d / "encoder.pth") + " --depth " + (d / "depth.pth") + " --out " +
                        (d / "depth_only.safetensors"),
                    &out),
            0)
      << out;
  MonoIndoorConfig cfg = MonoIndoorConfig::monodepth2();
  cfg.height = 64;
  cfg.width = 96;
  cfg.batch = 2;
  Graph g;
  auto nets = models::make_monoindoor_nets(g, cfg);
  Tensor image = g.input("image", {cfg.batch, 3, cfg.height, cfg.width});
  auto p = models::predict_depth(nets, image, /*training=*/false, 1);
  StateStore store(runtime());
  Executable exe(runtime(), g, store, {{p.disp[0], p.depth[0]}});
  LoadReport rep = load_state(d / "depth_only.safetensors", store, /*strict=*/false);
  EXPECT_TRUE(rep.missing.empty()) << "first missing: " << rep.missing.front();
  // Only disp_0 is computed, so the coarser dispconvs (decoder.11-13) are
  // not part of this executable.
  for (const auto& n : rep.unused)
    EXPECT_TRUE(n.rfind("decoder.11.", 0) == 0 || n.rfind("decoder.12.", 0) == 0 || n.rfind("decoder.13.", 0) == 0) << n;
  EXPECT_EQ(rep.unused.size(), 6u);
  EXPECT_EQ(rep.loaded.size(), store.names().size());

  // A smooth image with some texture, values in (0, 1).
  std::vector<double> img(static_cast<size_t>(image.numel()));
  for (size_t i = 0; i < img.size(); ++i) {
    double x = static_cast<double>(i % 96), y = static_cast<double>((i / 96) % 64), c = static_cast<double>(i / 6144);
    img[i] = 0.5 + 0.4 * std::sin(0.21 * x + 0.9 * c) * std::cos(0.17 * y - 0.5 * c) + 0.05 * std::sin(1.3 * x + 0.7 * y);
  }
  exe.set_input(image, img);
  exe.run();
  SafeTensors in;
  in.tensors["image"] = StoredTensor::from_doubles(img, image.shape(), DType::F32);
  write_safetensors(d / "image.safetensors", in);
  {
    std::ofstream c(d / "infer.json");
    c << cfg.to_json().dump();
  }
  ASSERT_EQ(run(std::string(kPython) + " " + tools() + "/torch_reference.py --mode infer --weights " +
                    (d / "depth_only.safetensors") + " --image " + (d / "image.safetensors") + " --config " +
                    (d / "infer.json") + " --out " + (d / "infer_ref.safetensors"),
                &out),
            0)
      << out;
  auto ref = read(d / "infer_ref.safetensors");
  auto disp_ref = values(ref, "disp_0");
  auto disp = exe.read(p.disp[0]);
  double err = max_diff(disp, disp_ref);
  EXPECT_LT(err, 1e-4);
  auto depth_ref = values(ref, "depth");
  double depth_scale = 0;
  for (double v : depth_ref) depth_scale = std::max(depth_scale, std::fabs(v));
  double depth_err = max_diff(exe.read(p.depth[0]), depth_ref) / depth_scale;
  EXPECT_LT(depth_err, 1e-4);
  auto [lo, hi] = std::minmax_element(disp_ref.begin(), disp_ref.end());
  EXPECT_GT(*hi - *lo, 1e-2) << "a flat disparity would make the comparison weak";
  std::printf("[convert infer] disp_0 max abs err %.3g (range %.4f..%.4f), depth max err / max depth %.3g\n", err, *lo,
              *hi, depth_err);
}

// The converted file records the model configuration its tensors make, so
// that eval and infer need no --model: Monodepth2's depth files alone run
// infer (no pose network needed).
TEST(Convert, RecordsTheModelConfiguration) {
  CLG_REQUIRE_TORCH("the converter");
  const auto& d = checkpoints();
  std::string out;
  ASSERT_EQ(convert("--encoder " + (d / "encoder.pth") + " --depth " + (d / "depth.pth") + " --out " +
                        (d / "md2_depth.safetensors"),
                    &out),
            0)
      << out;
  SafeTensors depth = read_safetensors(d / "md2_depth.safetensors");
  auto cfg = stored_config(depth, "md2_depth");
  ASSERT_TRUE(cfg.has_value());
  EXPECT_FALSE(cfg->depth_factorization || cfg->residual_pose || cfg->coord_encoding || cfg->depth_consistency);
  EXPECT_EQ(cfg->height, 192) << "encoder.pth's training size";
  EXPECT_EQ(cfg->width, 640);
  EXPECT_EQ(depth.metadata["format"], kWeightsFormat);
  ASSERT_EQ(convert("--encoder " + (d / "encoder.pth") + " --depth " + (d / "depth.pth") + " --pose-encoder " +
                        (d / "pose_encoder.pth") + " --pose " + (d / "pose.pth") + " --pose-residual-from-pose --out " +
                        (d / "md2_all.safetensors"),
                    &out),
            0)
      << out;
  cfg = stored_config(read_safetensors(d / "md2_all.safetensors"), "md2_all");
  ASSERT_TRUE(cfg.has_value());
  EXPECT_TRUE(cfg->residual_pose && cfg->coord_encoding);
  EXPECT_FALSE(cfg->depth_factorization);
  // --config gives the configuration as it is.
  MonoIndoorConfig md2 = MonoIndoorConfig::monodepth2();
  md2.height = 128;
  std::ofstream(d / "md2_128.json") << md2.to_json().dump();
  ASSERT_EQ(convert("--imagenet " + (d / "resnet18.pth") + " --config " + (d / "md2_128.json") + " --out " +
                        (d / "in_cfg.safetensors"),
                    &out),
            0)
      << out;
  cfg = stored_config(read_safetensors(d / "in_cfg.safetensors"), "in_cfg");
  ASSERT_TRUE(cfg.has_value());
  EXPECT_EQ(cfg->to_json(), md2.to_json());

  // The program: infer with the depth files alone, no --model.
  const char* bin_dir = std::getenv("CLGRAPH_BINARY_DIR");
  std::string bin = std::string(bin_dir ? bin_dir : ".") + "/clgraph";
  if (!fs::exists(bin)) GTEST_SKIP() << bin << " is not built";
  {
    std::ofstream ppm(d / "frame.ppm", std::ios::binary);
    ppm << "P6\n40 30\n255\n";
    for (int i = 0; i < 40 * 30; ++i) ppm << static_cast<char>(i % 251) << static_cast<char>(i % 13 * 19) << '\x80';
  }
  ASSERT_EQ(run(bin + " infer --weights " + (d / "md2_depth.safetensors") + " --input " + (d / "frame.ppm") +
                    " --height 64 --width 96 --out " + (d / "infer_out"),
                &out),
            0)
      << out;
  EXPECT_TRUE(fs::exists(d / "infer_out/frame_depth.png")) << out;
}

// train --init starts from converted weights: after one Adam step every
// encoder weight is within the step's size (the learning rate) of the
// ImageNet one, where a random start would differ everywhere.
TEST(Convert, TrainStartsFromConvertedImageNetWeights) {
  CLG_REQUIRE_TORCH("the converter");
  const auto& d = checkpoints();
  const char* bin_dir = std::getenv("CLGRAPH_BINARY_DIR");
  std::string bin = std::string(bin_dir ? bin_dir : ".") + "/clgraph";
  if (!fs::exists(bin)) GTEST_SKIP() << bin << " is not built";
  std::ofstream(d / "init_md2.json") << MonoIndoorConfig::monodepth2().to_json().dump();
  std::string out;
  ASSERT_EQ(convert("--imagenet " + (d / "resnet18.pth") + " --config " + (d / "init_md2.json") + " --out " +
                        (d / "init6.safetensors"),
                    &out),
            0)
      << out;
  ASSERT_EQ(run(bin + " train --monodepth2 --init " + (d / "init6.safetensors") +
                    " --height 64 --width 96 --batch 2 --steps 1 --lr 1e-4 --synthetic-frames 6 --no-eval --out " +
                    (d / "init_run"),
                &out),
            0)
      << out;
  EXPECT_NE(out.find("initialised"), std::string::npos) << out;
  auto start = read(d / "init6.safetensors"), after = read(d / "init_run/weights.safetensors");
  for (const char* name : {"encoder.conv1.weight", "encoder.layer3.1.conv2.weight", "pose_encoder.encoder.conv1.weight"})
    EXPECT_LE(max_diff(values(after, name), values(start, name)), 1.5e-4) << name;
  EXPECT_NE(run(bin + " train --monodepth2 --init " + (d / "missing.safetensors") +
                    " --height 64 --width 96 --batch 2 --steps 1 --synthetic-frames 6 --no-eval --out " +
                    (d / "init_bad"),
                &out),
            0);
  EXPECT_NE(out.find("missing.safetensors"), std::string::npos) << out;
}

// models::resample_relative_position_table is PyTorch's linear
// interpolation (align_corners=False) along the offsets, up and down.
TEST(Convert, RelativePositionTablesResampleAsPyTorchInterpolates) {
  CLG_REQUIRE_TORCH("the reference interpolation");
  const auto& d = checkpoints();
  std::ofstream(d / "interp.py") << R"PY(
import sys, torch, torch.nn.functional as F
sys.path.insert(0, sys.argv[2])
import safetensors_io
torch.manual_seed(3)
t = torch.randn(3, 64, dtype=torch.float64)
big = torch.randn(15, 64, dtype=torch.float64)
up = F.interpolate(t.T[None], size=15, mode="linear", align_corners=False)[0].T
down = F.interpolate(big.T[None], size=5, mode="linear", align_corners=False)[0].T
safetensors_io.write(sys.argv[1], {k: v.numpy().copy() for k, v in dict(t=t, big=big, up=up, down=down).items()})
)PY";
  std::string out;
  ASSERT_EQ(run(std::string(kPython) + " " + (d / "interp.py") + " " + (d / "interp.safetensors") + " " + tools(), &out), 0)
      << out;
  auto m = read(d / "interp.safetensors");
  EXPECT_LT(max_diff(models::resample_relative_position_table(values(m, "t"), 3, 64, 15), values(m, "up")), 1e-12);
  EXPECT_LT(max_diff(models::resample_relative_position_table(values(m, "big"), 15, 64, 5), values(m, "down")), 1e-12);
}

}  // namespace
}  // namespace clg::test
