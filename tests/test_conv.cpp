// conv2d and reflect_pad2d against plain C++ references on awkward shapes,
// gradients against a reference backward and against central differences
// (double), float versus double, and shape errors.
#include <algorithm>
#include <cstring>
#include <cmath>
#include <cstdlib>
#include <map>
#include <optional>
#include <set>
#include <sstream>
#include <string>

#include "graph/ops/conv.h"
#include "graph/ops/launch.h"
#include "op_reference.h"
#include "op_test_util.h"
#include "runtime/cl_error.h"
#include "runtime/settings.h"

namespace clg::test {
namespace {

struct ConvCase {
  int64_t N, C, K, H, W, kh, kw;
  int stride, pad;
  PaddingMode mode;
  bool bias;
  std::string str() const {
    return "N" + std::to_string(N) + " C" + std::to_string(C) + " K" + std::to_string(K) + " " + std::to_string(H) +
           "x" + std::to_string(W) + " k" + std::to_string(kh) + "x" + std::to_string(kw) + " s" +
           std::to_string(stride) + " p" + std::to_string(pad) + (mode == PaddingMode::Reflect ? " reflect" : " zeros") +
           (bias ? " bias" : "");
  }
  int64_t hout() const { return (H + 2 * pad - kh) / stride + 1; }
  int64_t wout() const { return (W + 2 * pad - kw) / stride + 1; }
};

// conv_fwd_t reading its source in place (one pixel tile per row): 3x3 on
// rows as wide as the tile (10), with a partial second block of 32 output
// channels and an input gradient of 35 channels through the same kernel;
// on rows narrower than it (5 of 6), and 5x5 (7 of 8, its row loop
// rolled; the input gradient's 6 channels through conv_fwd).
const ConvCase kLanesDirect3x3 = {2, 35, 33, 7, 10, 3, 3, 1, 1, PaddingMode::Zeros, true};
const ConvCase kLanesDirectNarrow = {2, 33, 40, 4, 5, 3, 3, 1, 1, PaddingMode::Zeros, false};
const ConvCase kLanesDirect5x5 = {1, 6, 32, 8, 7, 5, 5, 1, 2, PaddingMode::Zeros, false};
// A 3x3 conv in place on a map conv_fwd's pixel vectors would fill (9x37:
// 94%), with 32 channels in and out: forward and input gradient through
// conv_fwd_t, four pixel tiles a row, the last moved back to end at the
// row's end.
const ConvCase kLanesDirectWide = {1, 32, 32, 9, 37, 3, 3, 1, 1, PaddingMode::Zeros, true};
// A stride-2 conv whose forward and weight gradient read x in place with
// the stride (conv_fwd_t and conv_wgrad_t: 32+ output channels), its input
// gradient reading dy in place in pairs of phases (an even map).
const ConvCase kStridedInPlace = {2, 8, 40, 12, 14, 3, 3, 2, 1, PaddingMode::Zeros, true};
// A 1x1 stride-2 conv with 128 input channels, read in place by conv_fwd_t:
// two pixel tiles of 8 a row of 13, the second moved back over the first.
const ConvCase kStrided1x1InPlace = {1, 128, 32, 6, 26, 1, 1, 2, 0, PaddingMode::Zeros, true};
// 7x7 stride-2 stems read in place (conv_fwd_t with the stride, the
// weight gradient's several taps a pass, conv_wgrad_t): 3 channels and 40
// output channels (4 taps a pass), rows of 19 in two overlapping pixel
// tiles whose first and last pixels' outer taps fall outside; one channel
// (12 taps a pass), with rows where only some of a pass's taps are inside.
const ConvCase kStemInPlace = {1, 3, 40, 9, 37, 7, 7, 2, 3, PaddingMode::Zeros, true};
const ConvCase kStemOneChannel = {1, 1, 32, 11, 16, 7, 7, 2, 3, PaddingMode::Zeros, false};
// Other kernels read in place with a stride: 5x5 (its weight gradient, 5
// channels, through conv_wgrad on a gather of its own) and 4x4 over 2
// channels (6 taps a weight-gradient pass, an even kernel).
const ConvCase kInPlace5x5 = {1, 5, 32, 11, 13, 5, 5, 2, 2, PaddingMode::Zeros, true};
const ConvCase kInPlace4x4 = {1, 2, 33, 10, 12, 4, 4, 2, 1, PaddingMode::Zeros, false};
// The pixel-vector kernel (fewer than 32 output channels) on a larger map.
const ConvCase kLargeMapPixelVectors = {2, 32, 24, 15, 19, 3, 3, 1, 1, PaddingMode::Zeros, true};

// Kernel sizes 1/3/5/7 and a non-square one, strides 1 and 2, both padding
// modes, channel counts that are no multiple of the register tiles (8 output
// channels, 16 pixels), 1 to 3 output channels (the narrow tiles), and a
// padding larger than the kernel (the input gradient then crops).
const std::vector<ConvCase> kCases = {
    {2, 3, 7, 9, 13, 3, 3, 1, 1, PaddingMode::Zeros, true},
    {2, 5, 16, 9, 13, 5, 5, 2, 2, PaddingMode::Reflect, false},
    {2, 8, 16, 11, 7, 7, 7, 2, 3, PaddingMode::Zeros, false},
    {2, 3, 16, 13, 9, 7, 7, 1, 3, PaddingMode::Reflect, true},
    {1, 8, 1, 9, 13, 3, 3, 1, 1, PaddingMode::Reflect, true},
    {2, 5, 2, 9, 13, 1, 1, 2, 0, PaddingMode::Zeros, false},
    {3, 16, 3, 13, 9, 3, 3, 2, 1, PaddingMode::Zeros, true},
    {2, 19, 37, 17, 23, 3, 3, 1, 1, PaddingMode::Zeros, true},
    {2, 4, 9, 10, 12, 3, 5, 1, 1, PaddingMode::Reflect, false},
    {2, 6, 5, 8, 11, 1, 1, 1, 1, PaddingMode::Zeros, true},
    {2, 7, 11, 12, 10, 4, 4, 2, 1, PaddingMode::Zeros, false},
    // Kernels smaller than the stride: only the phase planes a tap reads
    // are gathered (one of four for 1x1 stride 2).
    {2, 9, 12, 11, 13, 1, 1, 2, 0, PaddingMode::Zeros, true},
    {2, 5, 10, 11, 14, 1, 3, 2, 1, PaddingMode::Zeros, false},
    {1, 4, 9, 13, 11, 2, 2, 3, 1, PaddingMode::Reflect, true},
    // Output channels in the lanes (conv_fwd_t: 32+ output channels on a
    // small map, or a kernel over 3x3): a 33rd channel, a row narrower than
    // the pixel tile (7x7 stride 2 -> 4 wide), strided input gradients whose
    // phases share one gather of dy, one with phases without taps (1x1
    // stride 2) and stride 3.
    {2, 37, 40, 7, 9, 3, 3, 1, 1, PaddingMode::Zeros, true},
    {2, 40, 33, 9, 11, 3, 3, 2, 1, PaddingMode::Zeros, false},
    {1, 6, 35, 13, 12, 5, 5, 2, 2, PaddingMode::Reflect, true},
    {1, 4, 34, 9, 7, 7, 7, 2, 3, PaddingMode::Zeros, false},
    {2, 33, 40, 9, 11, 1, 1, 2, 0, PaddingMode::Zeros, true},
    {1, 32, 32, 13, 11, 2, 2, 3, 1, PaddingMode::Zeros, false},
    kLanesDirect3x3,
    kLanesDirectNarrow,
    kLanesDirect5x5,
    kStridedInPlace,
    kLanesDirectWide,
    kStrided1x1InPlace,
    // conv1's weight-gradient tile (3 channels x 2 taps, 49 taps' sums in
    // private memory: 77 KiB per work-item in double precision).
    {1, 3, 64, 12, 14, 7, 7, 2, 3, PaddingMode::Zeros, false},
    // The pose encoders' stem (8 channels, 7x7 stride 2) through the same
    // kernel: two blocks of 6 input channels, the second partial, and the
    // 49 taps' sums of 24 vectors in private memory (150 KiB in double).
    {1, 8, 64, 12, 14, 7, 7, 2, 3, PaddingMode::Zeros, false},
    // A map tall enough for dy's channels-last copy (the weight gradient's
    // conv_dy_channels_last, there with 13 input channels: two blocks of
    // 12) to take two runs of rows, the second shorter.
    {1, 13, 32, 50, 18, 3, 3, 1, 1, PaddingMode::Zeros, false},
    // 80 output channels: dy's channels-last copy in two panels of 64
    // (the weight gradient's 4 x 6 tile), the second with 16 real ones.
    {2, 7, 80, 9, 11, 3, 3, 1, 1, PaddingMode::Zeros, true},
    // Paired input-gradient phases (conv_igrad_pair) over 10 channels of
    // dx: the last block of 4 has 2, whose other lanes read channel 9's
    // weights.
    {1, 10, 12, 8, 10, 3, 3, 2, 1, PaddingMode::Zeros, false},
    kStemInPlace,
    kStemOneChannel,
    kInPlace5x5,
    kInPlace4x4,
    // Paired phases on dy rows of 11 (9x11, 99 positions): the interleaved
    // vectors across row ends go out in two masked stores, and the last
    // tile's past the map's end not at all.
    {2, 9, 16, 18, 22, 3, 3, 2, 1, PaddingMode::Zeros, false},
    // A 1x1 stride-2 input gradient through conv_fwd (20 channels of dx) on
    // an even dx of 18x34: its phase's 9x17 outputs interleaved with zeros
    // into dx, vectors across row ends and past the map's end.
    {2, 20, 24, 18, 34, 1, 1, 2, 0, PaddingMode::Zeros, true},
    // Stride 6: 36 input-gradient phases, more than the merge's bit mask.
    {1, 3, 4, 20, 19, 3, 3, 6, 1, PaddingMode::Zeros, true},
    // A direct 3x3 conv on rows narrower than a vector (10 columns): tiles
    // away from the top and bottom whose vectors span two or three rows.
    {1, 5, 11, 40, 10, 3, 3, 1, 1, PaddingMode::Zeros, true},
    // 3x3 stride 2 on even maps (ResNet's downsampling convs): the input
    // gradient's four phases read dy in place (three through masked lanes,
    // the 1-tap one as a plain 1x1 conv), with 6 and 16 input channels,
    // the second over several rows of pixel tiles.
    {2, 6, 10, 12, 10, 3, 3, 2, 1, PaddingMode::Zeros, true},
    {2, 16, 24, 32, 20, 3, 3, 2, 1, PaddingMode::Zeros, false},
    // 1x1 without padding, stride 1: every pass reads its source in place
    // (no gather; the last tile's vectors run into the executor's read
    // slack), with pixel vectors and with channels in the lanes.
    {2, 6, 9, 7, 11, 1, 1, 1, 0, PaddingMode::Zeros, true},
    {1, 12, 35, 5, 7, 1, 1, 1, 0, PaddingMode::Zeros, false},
};

// The cases of kCases that the default suite checks; the Conv2d*Long tests
// (ctest label long) check the others. Between them these build every kind
// of program that all of kCases build (CoreCasesBuildEveryKindOfProgram):
// they are the cases that ConvsReadTheirSourceInPlaceWhereTheyCan names,
// the 5x5 reflected stride-2 conv (1), conv_fwd_t on strided and small maps
// (15, 16, 19), and awkward ones besides: 1 and 3 output channels (4, 6), a
// padding larger than the kernel (9) and a stride of 6 (37). In two lists,
// for two tests that run side by side: the second holds the cases named
// for reading their source in place.
const std::vector<size_t> kCoreIndices = {0, 1, 4, 6, 7, 9, 11, 14, 15, 16, 19, 37};
const std::vector<size_t> kCoreInPlaceIndices = {20, 21, 22, 23, 24, 25, 31, 32, 33, 34, 39, 40, 41, 42};

// The cases of `all` that are not among `these`.
std::vector<ConvCase> except(const std::vector<ConvCase>& all, const std::vector<ConvCase>& these) {
  std::set<std::string> drop;
  for (const ConvCase& k : these) drop.insert(k.str());
  std::vector<ConvCase> rest;
  for (const ConvCase& k : all)
    if (!drop.count(k.str())) rest.push_back(k);
  return rest;
}

std::vector<ConvCase> cases_at(const std::vector<size_t>& indices) {
  std::vector<ConvCase> v;
  for (size_t i : indices) v.push_back(kCases.at(i));
  return v;
}

std::vector<ConvCase> core_cases() {
  std::vector<ConvCase> v = cases_at(kCoreIndices), in_place = cases_at(kCoreInPlaceIndices);
  v.insert(v.end(), in_place.begin(), in_place.end());
  return v;
}

std::vector<ConvCase> other_cases() { return except(kCases, core_cases()); }


int64_t reflect(int64_t i, int64_t n) { return i < 0 ? -i : (i >= n ? 2 * (n - 1) - i : i); }

// The source pixel a padded position reads, or -1 for a zero.
int64_t source(int64_t i, int64_t n, int pad, PaddingMode mode) {
  int64_t s = i - pad;
  if (mode == PaddingMode::Reflect) return reflect(s, n);
  return s >= 0 && s < n ? s : -1;
}

struct Ref {
  std::vector<double> y, dx, dw, db;
};

// Forward, and the gradients of sum(y * g).
Ref reference(const ConvCase& k, const std::vector<double>& x, const std::vector<double>& w,
              const std::vector<double>& b, const std::vector<double>& g) {
  int64_t Ho = k.hout(), Wo = k.wout();
  Ref r;
  r.y.assign(static_cast<size_t>(k.N * k.K * Ho * Wo), 0.0);
  r.dx.assign(x.size(), 0.0);
  r.dw.assign(w.size(), 0.0);
  r.db.assign(static_cast<size_t>(k.K), 0.0);
  for (int64_t n = 0; n < k.N; ++n)
    for (int64_t o = 0; o < k.K; ++o)
      for (int64_t oy = 0; oy < Ho; ++oy)
        for (int64_t ox = 0; ox < Wo; ++ox) {
          size_t yi = static_cast<size_t>(((n * k.K + o) * Ho + oy) * Wo + ox);
          double acc = k.bias ? b[static_cast<size_t>(o)] : 0.0;
          double gv = g.empty() ? 0.0 : g[yi];
          for (int64_t c = 0; c < k.C; ++c)
            for (int64_t ky = 0; ky < k.kh; ++ky) {
              int64_t iy = source(oy * k.stride + ky, k.H, k.pad, k.mode);
              if (iy < 0) continue;
              for (int64_t kx = 0; kx < k.kw; ++kx) {
                int64_t ix = source(ox * k.stride + kx, k.W, k.pad, k.mode);
                if (ix < 0) continue;
                size_t xi = static_cast<size_t>(((n * k.C + c) * k.H + iy) * k.W + ix);
                size_t wi = static_cast<size_t>(((o * k.C + c) * k.kh + ky) * k.kw + kx);
                acc += x[xi] * w[wi];
                r.dx[xi] += gv * w[wi];
                r.dw[wi] += gv * x[xi];
              }
            }
          r.y[yi] = acc;
          r.db[static_cast<size_t>(o)] += gv;
        }
  return r;
}

std::vector<double> floats(int64_t n, double lo, double hi, uint64_t seed) {
  auto v = random_values(n, lo, hi, seed);
  for (auto& e : v) e = static_cast<float>(e);
  return v;
}

Tensor build_conv(const ConvCase& k, const std::vector<Tensor>& in) {
  return conv2d(in[0], in[1], k.bias ? in[2] : Tensor(), k.stride, k.pad, k.mode);
}

std::vector<InputSpec> specs(const ConvCase& k) {
  std::vector<InputSpec> s = {{{k.N, k.C, k.H, k.W}, -1, 1}, {{k.K, k.C, k.kh, k.kw}, -0.5, 0.5}};
  if (k.bias) s.push_back({{k.K}, -1, 1});
  return s;
}

// keep_intermediates: whether the weight gradient reads the input as the
// forward pass gathered it (GraphOptions), or gathers it itself.
void check_against_reference(DType dtype, const std::vector<ConvCase>& cases, double tol,
                             bool keep_intermediates = true) {
  for (const auto& k : cases) {
    SCOPED_TRACE(k.str() + " " + dtype_name(dtype) + (keep_intermediates ? "" : " without kept gathers"));
    auto x = floats(k.N * k.C * k.H * k.W, -1, 1, 1);
    auto w = floats(k.K * k.C * k.kh * k.kw, -0.5, 0.5, 2);
    auto b = floats(k.K, -1, 1, 3);
    auto gw = floats(k.N * k.K * k.hout() * k.wout(), -1, 1, 4);
    Graph g(dtype);
    std::vector<Tensor> ins = {g.input("x", {k.N, k.C, k.H, k.W}), g.input("w", {k.K, k.C, k.kh, k.kw})};
    if (k.bias) ins.push_back(g.input("b", {k.K}));
    Tensor y = build_conv(k, ins);
    ASSERT_EQ(y.shape(), (Shape{k.N, k.K, k.hout(), k.wout()}));
    Tensor loss = sum(mul(y, g.constant("g", y.shape(), gw)));
    g.options().keep_intermediates = keep_intermediates;
    Gradients gr = backward(loss, ins);
    // The weight gradient reads the forward's gather wherever it keeps one
    // (a placeholder of one element where the forward reads x in place).
    int64_t kept_gather = 0;
    for (const Node& n : g.nodes())
      if (n.op == "conv2d") kept_gather = numel(g.tensor(n.outputs[1]).shape);
    int weight_gradients = 0;
    for (const Node& n : g.nodes())
      if (n.op == "conv2d_grad_weight") {
        ++weight_gradients;
        EXPECT_EQ(n.inputs.size(), keep_intermediates && kept_gather > 1 ? 3u : 2u) << "weight gradient inputs";
      }
    EXPECT_EQ(weight_gradients, 1);
    std::vector<Tensor> outs = {y, gr[ins[0]], gr[ins[1]]};
    if (k.bias) outs.push_back(gr[ins[2]]);
    StateStore store(runtime());
    Executable exe(runtime(), g, store, {outs});
    exe.set_input(ins[0], x);
    exe.set_input(ins[1], w);
    if (k.bias) exe.set_input(ins[2], b);
    exe.run();
    Ref r = reference(k, x, w, b, gw);
    EXPECT_LE(max_rel_error(exe.read(y), r.y), tol) << "forward";
    EXPECT_LE(max_rel_error(exe.read(gr[ins[0]]), r.dx), tol) << "input gradient";
    EXPECT_LE(max_rel_error(exe.read(gr[ins[1]]), r.dw), 2 * tol) << "weight gradient";
    if (k.bias) {
      EXPECT_LE(max_rel_error(exe.read(gr[ins[2]]), r.db), tol) << "bias gradient";
    }
  }
}

// f throws a clg error (GraphError or Error) whose message holds every part.
void expect_error(const std::function<void()>& f, const std::vector<std::string>& parts) {
  try {
    f();
    ADD_FAILURE() << "no error";
  } catch (const std::runtime_error& e) {
    std::string msg = e.what();
    for (const auto& p : parts) EXPECT_NE(msg.find(p), std::string::npos) << "'" << p << "' missing in: " << msg;
  }
}

// The names in an algorithm description (conv_algorithms): its words of
// lower-case letters and underscores.
std::set<std::string> algorithm_names_in(const std::string& description) {
  std::set<std::string> names;
  std::string word;
  for (char ch : description + " ") {
    if ((ch >= 'a' && ch <= 'z') || ch == '_') {
      word += ch;
    } else {
      if (word.find('_') != std::string::npos) names.insert(word);
      word.clear();
    }
  }
  return names;
}

// Every algorithm, forced through CLGRAPH_CONV_ALGORITHMS, runs on some
// case (as conv_algorithms reports) and computes the reference's results
// on every case, whether it ran there or the pass fell back to its own
// choice.
TEST(Conv2d, EveryForcedAlgorithmRunsAndMatchesTheReference) {
  const std::vector<ConvCase> cases = {kLanesDirect3x3, kStridedInPlace, kStrided1x1InPlace, kCases[0], kCases[1],
                                       kCases[15]};
  std::map<std::string, int> ran;
  for (const std::string& name : conv_algorithm_names()) {
    SCOPED_TRACE("CLGRAPH_CONV_ALGORITHMS=" + name);
    ScopedSetting forced("CLGRAPH_CONV_ALGORITHMS", name);
    for (const ConvCase& k : cases) {
      ConvAlgorithmChoice choice =
          conv_algorithms({k.N, k.C, k.H, k.W}, {k.K, k.C, k.kh, k.kw}, k.stride, k.pad, k.mode);
      for (const std::string* pass : {&choice.forward, &choice.input_grad, &choice.weight_grad})
        if (algorithm_names_in(*pass).count(name)) ++ran[name];
    }
    check_against_reference(DType::F32, cases, 2e-6);
  }
  for (const std::string& name : conv_algorithm_names()) EXPECT_GT(ran[name], 0) << name << " never ran when forced";
}

TEST(Conv2d, AlgorithmsAreReportedAndAnUnknownOneNamesTheSetting) {
  const ConvCase& k = kStridedInPlace;
  ConvAlgorithmChoice choice = conv_algorithms({k.N, k.C, k.H, k.W}, {k.K, k.C, k.kh, k.kw}, k.stride, k.pad, k.mode);
  EXPECT_EQ(choice.forward, "lanes_strided_in_place");
  EXPECT_EQ(choice.input_grad, "igrad_phase_pairs");
  EXPECT_EQ(choice.weight_grad, "wgrad_channels_last");
  auto report = [&] { conv_algorithms({k.N, k.C, k.H, k.W}, {k.K, k.C, k.kh, k.kw}, k.stride, k.pad, k.mode); };
  {
    ScopedSetting forced("CLGRAPH_CONV_ALGORITHMS", "pixels_gathered,no_such_algorithm");
    expect_error(report, {"CLGRAPH_CONV_ALGORITHMS", "no_such_algorithm", "lanes_in_place"});
  }
  ScopedSetting two("CLGRAPH_CONV_ALGORITHMS", "pixels_gathered,wgrad_channels_first,lanes_gathered");
  expect_error(report, {"pixels_gathered and lanes_gathered"});
}

TEST(Conv2d, ForwardAndGradientsMatchReference) { check_against_reference(DType::F32, cases_at(kCoreIndices), 2e-6); }
TEST(Conv2d, ForwardAndGradientsReadingInPlaceMatchReference) {
  check_against_reference(DType::F32, cases_at(kCoreInPlaceIndices), 2e-6);
}
TEST(Conv2dLong, ForwardAndGradientsMatchReference) { check_against_reference(DType::F32, other_cases(), 2e-6); }

// Cases (all of kCases by default) in one graph, forward and all gradients.
struct AllCasesGraph {
  struct Item {
    ConvCase k;
    std::vector<Tensor> ins;
    Tensor y;
    std::vector<double> x, w, b, gw;
  };
  Graph g;
  std::vector<Item> items;
  Gradients gr;
  std::vector<Tensor> outs;

  explicit AllCasesGraph(DType t, const std::vector<ConvCase>& cases = kCases) : g(t) {
    Tensor loss;
    for (size_t i = 0; i < cases.size(); ++i) {
      const ConvCase& k = cases[i];
      Item it{k, {}, {}, floats(k.N * k.C * k.H * k.W, -1, 1, 1), floats(k.K * k.C * k.kh * k.kw, -0.5, 0.5, 2),
              floats(k.K, -1, 1, 3), floats(k.N * k.K * k.hout() * k.wout(), -1, 1, 4)};
      std::string s = std::to_string(i);
      it.ins = {g.input("x" + s, {k.N, k.C, k.H, k.W}), g.input("w" + s, {k.K, k.C, k.kh, k.kw})};
      if (k.bias) it.ins.push_back(g.input("b" + s, {k.K}));
      it.y = build_conv(k, it.ins);
      Tensor l = sum(mul(it.y, g.constant("g" + s, it.y.shape(), it.gw)));
      loss = i == 0 ? l : loss + l;
      items.push_back(std::move(it));
    }
    std::vector<Tensor> wrt;
    for (const auto& it : items) wrt.insert(wrt.end(), it.ins.begin(), it.ins.end());
    gr = backward(loss, wrt);
    for (const auto& it : items) {
      outs.push_back(it.y);
      for (const auto& in : it.ins) outs.push_back(gr[in]);
    }
  }
  void set_inputs(Executable& exe) const {
    for (const auto& it : items) {
      exe.set_input(it.ins[0], it.x);
      exe.set_input(it.ins[1], it.w);
      if (it.k.bias) exe.set_input(it.ins[2], it.b);
    }
  }
  void check(Executable& exe, double tol) const {
    for (const auto& it : items) {
      SCOPED_TRACE(it.k.str());
      Ref r = reference(it.k, it.x, it.w, it.b, it.gw);
      EXPECT_LE(max_rel_error(exe.read(it.y), r.y), tol) << "forward";
      EXPECT_LE(max_rel_error(exe.read(gr[it.ins[0]]), r.dx), tol) << "input gradient";
      EXPECT_LE(max_rel_error(exe.read(gr[it.ins[1]]), r.dw), 2 * tol) << "weight gradient";
      if (it.k.bias) {
        EXPECT_LE(max_rel_error(exe.read(gr[it.ins[2]]), r.db), tol) << "bias gradient";
      }
    }
  }
};

// Cases in one graph, on a runtime of its own (nothing built yet): the
// graph's many kernel variants build as bundles (Runtime::prebuild), whose
// copies of the kernels must compute what the programs of one variant do.
void check_bundles(const std::vector<ConvCase>& cases) {
  std::optional<Runtime> bundling;
  {
    ScopedSetting bundles("CLGRAPH_BUNDLES", "1");  // whatever the driver
    bundling.emplace();
  }
  Runtime& rt = *bundling;
  AllCasesGraph all(DType::F32, cases);
  StateStore store(rt);
  Executable exe(rt, all.g, store, {all.outs});
  EXPECT_GE(rt.cache_stats().bundled_variants, static_cast<long>(PoclColdStart::kMinBundle));
  all.set_inputs(exe);
  exe.run();
  all.check(exe, 2e-6);
}

// Two cases of 10 variants between them, one or more of every kernel that
// bundles hold: conv_fwd (a stride-2 conv's phases), conv_fwd_t,
// conv_igrad_pair, conv_wgrad and conv_wgrad_t.
TEST(Conv2d, CasesInOneGraphBuildAsBundles) { check_bundles({kCases[6], kCases[23]}); }
TEST(Conv2dBuildsLong, AllCasesInOneGraphBuildAsBundles) { check_bundles(kCases); }

// Staged builds (a cold start, ColdStart::stage_builds): the first run
// launches the forward kernels' generic builds (taps as arguments, one
// pixel tile for conv_fwd_t), a later run their specialised builds, swapped
// in between the runs. Both sum in the same order: every output of every
// case is bit-identical across the swap.
void check_staged_builds(DType t, const std::vector<ConvCase>& cases) {
  RuntimeOptions o;
  o.staging = Staging::Always;  // no helper: the swap comes at the second run
  Runtime rt(o);
  if (t == DType::F64 && !rt.device().has_fp64) GTEST_SKIP() << "device has no fp64 support";
  SCOPED_TRACE(dtype_name(t));
  AllCasesGraph all(t, cases);
  StateStore store(rt);
  Executable exe(rt, all.g, store, {all.outs});
  ASSERT_TRUE(exe.staged());
  long generic = 0;
  for (const auto& l : exe.launches()) generic += l.specialised ? 1 : 0;
  EXPECT_GE(generic, static_cast<long>(cases.size())) << "every case's forward and input gradient";
  all.set_inputs(exe);
  exe.run();
  all.check(exe, t == DType::F64 ? 1e-10 : 2e-6);
  std::vector<std::vector<double>> first;
  for (Tensor out : all.outs) first.push_back(exe.read(out));
  exe.run();
  EXPECT_FALSE(exe.staged());
  EXPECT_EQ(exe.specialised_swaps(), generic);
  for (const auto& l : exe.launches()) EXPECT_FALSE(l.specialised) << l.name;
  for (size_t i = 0; i < all.outs.size(); ++i) {
    auto again = exe.read(all.outs[i]);
    ASSERT_EQ(again.size(), first[i].size());
    size_t differ = 0;
    for (size_t j = 0; j < again.size(); ++j) differ += std::memcmp(&again[j], &first[i][j], sizeof(double)) != 0;
    EXPECT_EQ(differ, 0u) << all.outs[i].name();
  }
}

// One case of each forward kernel's kinds (pixel and channel vectors, each
// read in place, strided phases, a 7x7 row loop); the long test has every
// other case, and these in double.
const std::vector<ConvCase> kStagedCases = {kCases[0], kCases[2], kCases[15], kCases[16]};

TEST(Conv2d, StagedBuildsGiveTheSameBitsBeforeAndAfterTheSwap) { check_staged_builds(DType::F32, kStagedCases); }
TEST(Conv2dBuildsLong, StagedBuildsGiveTheSameBitsBeforeAndAfterTheSwap) {
  check_staged_builds(DType::F32, except(kCases, kStagedCases));
  check_staged_builds(DType::F64, kStagedCases);
}

TEST(Conv2d, WithoutKeptGathersMatchesReference) {
  check_against_reference(DType::F32, cases_at(kCoreIndices), 2e-6, false);
}
TEST(Conv2d, ReadingInPlaceWithoutKeptGathersMatchesReference) {
  check_against_reference(DType::F32, cases_at(kCoreInPlaceIndices), 2e-6, false);
}
TEST(Conv2dLong, WithoutKeptGathersMatchesReference) {
  check_against_reference(DType::F32, other_cases(), 2e-6, false);
}

// The vectors that cross a row end (or the plane's) are stored lane by lane
// where the device has no masked stores (kernels/common.cl,
// store16_lanes): the pixel-vector kernel's cases (fewer than 32 output
// channels, or a large map) with that path forced, in both precisions, and
// conv_fwd_t's runs of a row's pixels (rows narrower than the tile, a tile
// moved back over its neighbour).
std::vector<ConvCase> lane_by_lane_cases() {
  std::vector<ConvCase> cases;
  for (const ConvCase& k : kCases)
    if (k.K < 32) cases.push_back(k);
  cases.push_back(kLargeMapPixelVectors);
  cases.push_back(kLanesDirectNarrow);
  cases.push_back(kStrided1x1InPlace);
  return cases;
}

// Of lane_by_lane_cases(), one or more for each kernel that stores lane by
// lane, read in place and gathered (CoreCasesBuildEveryKindOfProgram):
// strided phases of conv_fwd and conv_igrad_pair, and the gather (kCases[30]),
// conv_fwd in place, conv_fwd_t in place and not. (Lane-by-lane builds of
// conv_fwd compile slowly: 10 s and more each on PoCL.)
const std::vector<ConvCase> kLaneByLaneCore = {kCases[30], kLanesDirectNarrow, kStrided1x1InPlace};

void check_lane_by_lane(const std::vector<ConvCase>& f32, const std::vector<ConvCase>& f64) {
  ScopedMaskedStores lane_by_lane(false);
  check_against_reference(DType::F32, f32, 2e-6);
  if (runtime().device().has_fp64) check_against_reference(DType::F64, f64, 1e-12);
}

TEST(Conv2d, LaneByLaneStoresMatchReference) { check_lane_by_lane(kLaneByLaneCore, {}); }
TEST(Conv2dLanesLong, LaneByLaneStoresMatchReference) {
  const auto cases = lane_by_lane_cases();
  ASSERT_GE(cases.size(), 10u);
  check_lane_by_lane(except(cases, kLaneByLaneCore), {kCases[0], kLargeMapPixelVectors, kLanesDirectNarrow});
}

// The kept gather holds exactly what the weight gradient would gather: the
// weight gradients agree bit for bit (stride 1 and 2, both paddings).
TEST(Conv2d, KeptGatherGivesTheSameWeightGradient) {
  for (const ConvCase& k : {kCases[0], kCases[1], kCases[6], kCases[16]}) {
    SCOPED_TRACE(k.str());
    auto x = floats(k.N * k.C * k.H * k.W, -1, 1, 41);
    auto w = floats(k.K * k.C * k.kh * k.kw, -0.5, 0.5, 42);
    auto gy = floats(k.N * k.K * k.hout() * k.wout(), -1, 1, 43);
    std::vector<double> dw[2];
    for (int keep = 0; keep < 2; ++keep) {
      Graph g(DType::F32);
      g.options().keep_intermediates = keep == 1;
      Tensor xi = g.input("x", {k.N, k.C, k.H, k.W}), wi = g.input("w", {k.K, k.C, k.kh, k.kw});
      Tensor y = conv2d(xi, wi, Tensor(), k.stride, k.pad, k.mode);
      Gradients gr = backward(sum(mul(y, g.constant("g", y.shape(), gy))), {wi});
      StateStore store(runtime());
      Executable exe(runtime(), g, store, {{gr[wi]}});
      exe.set_input(xi, x);
      exe.set_input(wi, w);
      exe.run();
      dw[keep] = exe.read(gr[wi]);
    }
    EXPECT_EQ(dw[0], dw[1]);
  }
}

// The passes whose gather would be a plain copy launch none: the forward
// and weight gradient of a 1x1 stride-1 conv without padding, and the input
// gradient of a 1x1 stride-2 conv (a 1x1 conv of dy into one phase). Nor do
// the direct passes of a zero-padded stride-1 conv centred on each pixel
// (the forward and input gradient through conv_fwd, the weight gradient
// through conv_wgrad_t), which leave the padding out by lane masks; with
// direct convs off they gather. Without kept gathers, so that the weight
// gradient would gather x itself.
TEST(Conv2d, ConvsReadTheirSourceInPlaceWhereTheyCan) {
  struct Want {
    ConvCase k;
    bool direct;
    int fwd, dx, dw;  // gathers launched by each pass
  };
  // dw: x's gather (none in place) and, without the lanes kernel (K < 32),
  // dy's gather onto x's grid. kCases[7] and [14] (3x3, 37 and 40 output
  // channels) take conv_fwd and conv_wgrad_t; kCases[0] (7 output
  // channels) conv_wgrad, whose gathered x it makes itself.
  for (const Want& c : {Want{kCases[kCases.size() - 2], true, 0, 0, 1}, Want{kCases.back(), true, 0, 0, 0},
                        Want{kCases[11], true, 1, 0, 2}, Want{kCases[0], true, 0, 0, 2},
                        Want{kCases[7], true, 0, 0, 0}, Want{kCases[14], true, 0, 0, 0},
                        Want{kCases[kCases.size() - 4], true, 1, 0, 2},
                        Want{kCases[kCases.size() - 3], true, 1, 0, 2},
                        Want{kCases[0], false, 1, 1, 2}, Want{kCases[7], false, 1, 1, 1},
                        Want{kCases[kCases.size() - 4], false, 1, 1, 2},
                        Want{kCases[kCases.size() - 3], false, 1, 1, 2}, Want{kLanesDirect3x3, true, 0, 0, 0},
                        Want{kLanesDirectNarrow, true, 0, 0, 0}, Want{kLanesDirect5x5, true, 0, 0, 0},
                        Want{kLanesDirect3x3, false, 1, 1, 1}, Want{kStridedInPlace, true, 0, 0, 0},
                        Want{kLanesDirectWide, true, 0, 0, 0}, Want{kStrided1x1InPlace, true, 0, 0, 0},
                        Want{kStemInPlace, true, 0, 1, 0}, Want{kStemOneChannel, true, 0, 1, 0},
                        Want{kStemInPlace, false, 1, 1, 1}, Want{kInPlace5x5, true, 0, 1, 2},
                        Want{kInPlace4x4, true, 0, 1, 0}}) {
    const ConvCase& k = c.k;
    SCOPED_TRACE(k.str() + (c.direct ? "" : " direct convs off"));
    std::optional<ScopedSetting> direct_setting(std::in_place, "CLGRAPH_DIRECT_CONVS", c.direct ? "1" : "0");
    Graph g(DType::F32);
    g.options().keep_intermediates = false;
    Tensor x = g.input("x", {k.N, k.C, k.H, k.W}), w = g.input("w", {k.K, k.C, k.kh, k.kw});
    Tensor y = conv2d(x, w, Tensor(), k.stride, k.pad, k.mode);
    Gradients gr = backward(sum(mul(y, g.constant("g", y.shape(), floats(y.numel(), -1, 1, 5)))), {x, w});
    StateStore store(runtime());
    Executable exe(runtime(), g, store, {{y, gr[x], gr[w]}});
    std::map<std::string, std::string> op_of;
    for (const Node& n : g.nodes()) op_of[n.label] = n.op;
    std::map<std::string, int> gathers, input_grad_kernels, lanes_kernels;
    for (const Launch& l : exe.launches()) {
      const std::string op = op_of[l.name.substr(0, l.name.rfind(':'))], kernel = l.name.substr(l.name.rfind(':') + 1);
      if (kernel == "conv_gather") ++gathers[op];
      if (kernel == "conv_fwd_t") ++lanes_kernels[op];
      if (op == "conv2d_grad_input") ++input_grad_kernels[kernel];
    }
    direct_setting.reset();
    // In place, a 3x3 stride-1 conv whose 32+ channels fill the lanes takes
    // conv_fwd_t, forward and input gradient alike.
    if (c.direct && k.stride == 1 && k.kh * k.kw == 9 && k.K % 32 == 0) {
      EXPECT_EQ(lanes_kernels["conv2d"], 1);
    }
    if (c.direct && k.stride == 1 && k.kh * k.kw == 9 && k.C % 32 == 0) {
      EXPECT_EQ(lanes_kernels["conv2d_grad_input"], 1);
    }
    EXPECT_EQ(gathers["conv2d"], c.fwd);
    EXPECT_EQ(gathers["conv2d_grad_input"], c.dx);
    EXPECT_EQ(gathers["conv2d_grad_weight"], c.dw);
    // A stride-2 input gradient reading dy in place with 8+ channels of dx
    // (the second even case) pairs its column phases: no merge.
    const bool paired = c.direct && k.stride == 2 && k.C >= 8 && c.dx == 0 && k.H % 2 == 0 && k.W % 2 == 0 &&
                        k.kh == 3;
    EXPECT_EQ(input_grad_kernels["conv_igrad_pair"], paired ? 2 : 0);
    // Paired phases read the forward's packing of w, which an input (no
    // parameter: nothing kept) has them make themselves.
    if (paired) {
      EXPECT_EQ(input_grad_kernels["conv_repack_phases"], 0);
      EXPECT_EQ(input_grad_kernels["conv_repack"], 1);
    }
    // Nor does one whose phases have dx's channels in the lanes (conv_fwd_t
    // stores straight into dx's columns), nor a 1x1 stride-2 one on an even
    // dx with rows of 16+ (its one phase interleaved with zeros into dx).
    const bool zero_gaps = k.stride == 2 && k.kh == 1 && k.kw == 1 && k.pad == 0 && k.H % 2 == 0 && k.W % 2 == 0 &&
                           k.W >= 16;
    if (k.stride > 1) {
      EXPECT_EQ(input_grad_kernels["conv_merge_phases"],
                paired || zero_gaps || input_grad_kernels["conv_fwd_t"] > 0 ? 0 : 1);
    }
    if (zero_gaps) {
      EXPECT_EQ(input_grad_kernels["fill"], 0) << "dx zero-filled";
    }
  }
}

// Reading x in place gives the bits of the gathered path: the forward and
// input gradient make the same FMAs in the same order (a masked lane keeps
// its sum where the gathered path adds zero times the weight), the weight
// gradient leaves out the padding's zero products (equal sums; only the
// sign of a zero could differ, which == ignores). In float and in double.
void check_direct_against_gathered(const std::vector<ConvCase>& f32, const std::vector<ConvCase>& f64) {
  auto run = [](const ConvCase& k, DType dtype, bool direct) {
    std::optional<ScopedSetting> direct_setting(std::in_place, "CLGRAPH_DIRECT_CONVS", direct ? "1" : "0");
    Graph g(dtype);
    std::vector<Tensor> ins = {g.input("x", {k.N, k.C, k.H, k.W}), g.input("w", {k.K, k.C, k.kh, k.kw})};
    if (k.bias) ins.push_back(g.input("b", {k.K}));
    Tensor y = build_conv(k, ins);
    Gradients gr = backward(sum(mul(y, g.constant("g", y.shape(), floats(y.numel(), -1, 1, 4)))), ins);
    StateStore store(runtime());
    Executable exe(runtime(), g, store, {{y, gr[ins[0]], gr[ins[1]]}});
    direct_setting.reset();
    exe.set_input(ins[0], floats(k.N * k.C * k.H * k.W, -1, 1, 1));
    exe.set_input(ins[1], floats(k.K * k.C * k.kh * k.kw, -0.5, 0.5, 2));
    if (k.bias) exe.set_input(ins[2], floats(k.K, -1, 1, 3));
    exe.run();
    int gathers = 0;
    for (const Launch& l : exe.launches()) gathers += l.name.find(":conv_gather") != std::string::npos;
    return std::make_pair(std::vector<std::vector<double>>{exe.read(y), exe.read(gr[ins[0]]), exe.read(gr[ins[1]])},
                          gathers);
  };
  int direct_cases = 0;
  for (DType dtype : {DType::F32, DType::F64}) {
    if (dtype == DType::F64 && !device_has_fp64()) continue;
    const std::vector<ConvCase>& cases = dtype == DType::F32 ? f32 : f64;
    for (const ConvCase& k : cases) {
      SCOPED_TRACE(k.str() + " " + dtype_name(dtype));
      auto [gathered, gathered_count] = run(k, dtype, false);
      auto [direct, direct_count] = run(k, dtype, true);
      direct_cases += direct_count < gathered_count;
      EXPECT_EQ(direct[0], gathered[0]) << "forward";
      EXPECT_EQ(direct[1], gathered[1]) << "input gradient";
      EXPECT_EQ(direct[2], gathered[2]) << "weight gradient";
    }
  }
  EXPECT_GE(direct_cases, 3) << "cases that read x in place";
}

// Cases that build every kind of program of kCases, read in place and
// gathered (CoreCasesBuildEveryKindOfProgram), in float, and one
// in double (3x3, 37 output channels: conv_fwd and conv_wgrad_t in place);
// the long test has the others, and more in double (the paired and 1x1 ones).
const std::vector<ConvCase> kDirectCases = {kCases[0],  kCases[1],  kCases[6],  kCases[15], kCases[16], kCases[19],
                                            kCases[22], kCases[23], kCases[24], kCases[25], kCases[31]};
const std::vector<ConvCase> kDirectInDouble = {kCases[0], kCases[7], kCases[14], kCases[9], kCases[kCases.size() - 4],
                                               kCases[kCases.size() - 3]};

TEST(Conv2d, DirectConvsGiveTheBitsOfTheGatheredOnes) { check_direct_against_gathered(kDirectCases, {kCases[7]}); }
TEST(Conv2dDirectLong, DirectConvsGiveTheBitsOfTheGatheredOnes) {
  check_direct_against_gathered(except(kCases, kDirectCases), except(kDirectInDouble, {kCases[7]}));
}

// The build options of every conv program that a case's forward pass and
// gradients build, as the executor's collecting pass lists them: nothing
// is compiled.
std::vector<std::string> conv_program_options(const ConvCase& k, DType dtype) {
  Graph g(dtype);
  std::vector<Tensor> ins = {g.input("x", {k.N, k.C, k.H, k.W}), g.input("w", {k.K, k.C, k.kh, k.kw})};
  if (k.bias) ins.push_back(g.input("b", {k.K}));
  Tensor y = build_conv(k, ins);
  backward(sum(mul(y, g.constant("g", y.shape(), floats(y.numel(), -1, 1, 4)))), ins);
  std::vector<std::pair<std::string, std::string>> programs;
  std::vector<cl_mem> sub_buffers;
  ScratchArena arena;
  arena.sub_buffers = &sub_buffers;
  for (const Node& n : g.nodes()) {
    if (n.op.rfind("conv2d", 0) != 0) continue;
    arena.cursor = 0;
    EmitContext ctx(runtime(), g, n, [](int) -> cl_mem { return nullptr; }, true, nullptr, &programs, &arena);
    n.def->emit(ctx);
  }
  std::vector<std::string> options;
  for (const auto& [family, o] : programs)
    if (family == "conv") options.push_back(o);
  return options;
}

// A conv program's kind: the names of its build options (what
// kernels/conv.cl tests with #ifdef), with the values it branches on (more
// than 9 taps, TTP == 1) and whether its strides are 1. Programs of one
// kind differ only in sizes and tiles.
std::string program_kind(const std::string& options) {
  std::map<std::string, std::string> d;
  std::istringstream in(options);
  for (std::string t; in >> t;)
    if (t.rfind("-D", 0) == 0) {
      size_t eq = t.find('=');
      d[t.substr(2, eq == std::string::npos ? std::string::npos : eq - 2)] =
          eq == std::string::npos ? "" : t.substr(eq + 1);
    }
  std::string kind;
  for (const auto& [name, value] : d) kind += name + " ";
  if (d.count("KH") && d.count("KW")) kind += std::stoi(d["KH"]) * std::stoi(d["KW"]) > 9 ? "taps>9 " : "taps<=9 ";
  if (d.count("TTP")) kind += d["TTP"] == "1" ? "TTP==1 " : "TTP>1 ";
  for (const char* stride : {"STRIDE", "DIRECT_S"})
    if (d.count(stride)) kind += std::string(stride) + (d[stride] == "1" ? "==1 " : ">1 ");
  return kind;
}

// Coarser: the kernel, and whether it reads its source in place.
std::string program_kernel(const std::string& options) {
  std::set<std::string> names;
  std::istringstream in(options);
  for (std::string t; in >> t;)
    if (t.rfind("-D", 0) == 0) names.insert(t.substr(2, t.find('=') == std::string::npos ? std::string::npos : t.find('=') - 2));
  std::string kernel = names.count("FKV")   ? "conv_fwd_t"
                       : names.count("PKB") ? "conv_igrad_pair"
                       : names.count("KB")  ? "conv_fwd"
                       : names.count("TKV") ? "conv_wgrad_t"
                       : names.count("WKB") ? "conv_wgrad"
                                            : "the plain kernels";
  if (names.count("DIRECT") || names.count("WDIRECT_S")) kernel += " in place";
  return kernel;
}

std::set<std::string> program_kinds(const std::vector<ConvCase>& cases, DType dtype, bool coarse = false) {
  std::set<std::string> kinds;
  for (const ConvCase& k : cases)
    for (const std::string& o : conv_program_options(k, dtype)) kinds.insert(coarse ? program_kernel(o) : program_kind(o));
  return kinds;
}

std::vector<ConvCase> joined(std::initializer_list<std::vector<ConvCase>> lists) {
  std::vector<ConvCase> all;
  for (const auto& l : lists) all.insert(all.end(), l.begin(), l.end());
  return all;
}

// Few input channels and 64+ output channels on large maps
// (WeightGradientOverAllInputChannelBlocksMatchesReference).
const std::vector<ConvCase> kWeightGradientOverAllBlocks = {
    {2, 13, 70, 67, 63, 3, 3, 1, 1, PaddingMode::Zeros, false},
    {1, 20, 64, 90, 101, 3, 3, 1, 1, PaddingMode::Reflect, true},
    {2, 20, 64, 129, 131, 1, 1, 2, 0, PaddingMode::Zeros, false},
    // 1x1 over more channels (12 blocks of 6), in chunks of 280 positions
    {2, 70, 130, 40, 42, 1, 1, 2, 0, PaddingMode::Zeros, false},
    {2, 100, 128, 23, 29, 1, 1, 1, 0, PaddingMode::Zeros, true}};

// In double the kernels must agree with the reference to rounding.
// {1, 8, 40, 51, 50, ...} takes the channels-last weight gradient's two
// equal chunks that start inside a row; {1, 120, 64, 6, 10, ...}
// conv_fwd_t's two rows of tiles (in double, 120 channels read 270 KiB of
// weights per block); {1, 10, 12, 8, 10, ...} the paired input-gradient
// phases with a partial block of dx channels; kStemInPlace a 7x7 stem read
// in place. With the finite-difference cases they take every kernel in
// double, read in place and gathered, that the long tests' cases take
// (CoreCasesBuildEveryKindOfProgram); in float the kinds of programs are
// the reference tests'.
const std::vector<ConvCase> kDoubleCases = {{1, 8, 40, 51, 50, 3, 3, 1, 1, PaddingMode::Zeros, false},
                                            {1, 120, 64, 6, 10, 3, 3, 1, 1, PaddingMode::Zeros, false},
                                            {1, 10, 12, 8, 10, 3, 3, 2, 1, PaddingMode::Zeros, false},
                                            kStemInPlace};
// {2, 7, 37, ...} takes the channels-last weight gradient (K >= 32, C >=
// 6); {2, 13, 70, 67, 63, ...} every block of input channels in one
// weight-gradient work-item.
const std::vector<ConvCase> kDoubleLongCases = {kCases[0],
                                                kCases[1],
                                                {2, 3, 4, 9, 7, 3, 3, 2, 1, PaddingMode::Reflect, true},
                                                {2, 7, 37, 9, 11, 3, 3, 1, 1, PaddingMode::Zeros, true},
                                                kCases[kCases.size() - 2],
                                                kCases.back(),
                                                kWeightGradientOverAllBlocks[0]};

TEST(Conv2d, DoubleMatchesReferenceClosely) {
  CLG_REQUIRE_FP64();
  check_against_reference(DType::F64, kDoubleCases, 1e-12);
}
TEST(Conv2dLong, DoubleMatchesReferenceClosely) {
  CLG_REQUIRE_FP64();
  check_against_reference(DType::F64, kDoubleLongCases, 1e-12);
}

// Many output pixels: several forward tiles per row and several weight-
// gradient chunks (the two-pass reduction), with 64 channels as in ResNet.
TEST(Conv2d, LargerShapesMatchReference) {
  const std::vector<ConvCase> cases = {
      {2, 24, 40, 30, 37, 3, 3, 1, 1, PaddingMode::Zeros, false},
      {3, 16, 24, 33, 29, 3, 3, 2, 1, PaddingMode::Reflect, true},
      // Enough pixel tiles for 4 output-channel blocks per forward
      // work-item (the first case has 2), the last work-item's 1 block.
      {2, 8, 36, 40, 48, 3, 3, 1, 1, PaddingMode::Zeros, true},
      // The same for the paired stride-2 input gradient (5 blocks of 4 dx
      // channels).
      {2, 20, 8, 96, 80, 3, 3, 2, 1, PaddingMode::Zeros, false},
      // The channels-last weight gradient with 64-channel vectors, a tail of
      // 6 channels and stride 2.
      {2, 8, 70, 40, 44, 3, 3, 2, 1, PaddingMode::Zeros, false},
      // A stride-2 forward reading x in place over two pixel tiles per row
      // of an odd-width map: the first tile's first pixel and the last
      // tile's last pixel each have a tap on the padding.
      {1, 6, 33, 14, 47, 3, 3, 2, 1, PaddingMode::Zeros, false},
      // A gather with a work-item per channel plane (stride 2, rows of 64
      // and more) on an odd-sized map with reflections.
      {1, 5, 9, 35, 67, 3, 3, 2, 1, PaddingMode::Reflect, false},
      // The channels-last weight gradient with channels x taps tiles (conv1:
      // 3 channels, 7x7 stride 2, two chunks; 1 channel, 5x5 reflect).
      {2, 3, 33, 80, 90, 7, 7, 2, 3, PaddingMode::Zeros, true},
      {1, 1, 32, 20, 24, 5, 5, 1, 2, PaddingMode::Reflect, false},
      // Weight-gradient chunks of equal length that start inside a row:
      // 3 of 1634 positions at 70x70 (dy transposed in the kernel), 2 of
      // 1275 at 51x50 (dy's channels-last copy).
      {1, 3, 32, 70, 70, 7, 7, 1, 3, PaddingMode::Zeros, false},
      {1, 8, 40, 51, 50, 3, 3, 1, 1, PaddingMode::Zeros, false},
      // 232 channels: 261 KiB of weights per block of 32 output channels,
      // so conv_fwd_t's work-items take two rows of tiles each, in the
      // forward and the input gradient.
      {1, 232, 232, 6, 10, 3, 3, 1, 1, PaddingMode::Zeros, false},
      // A 1x1 conv with 2 of its 5 output-channel blocks per work-item (the
      // last work-item gets one).
      {2, 8, 40, 30, 30, 1, 1, 1, 0, PaddingMode::Zeros, true},
  };
  for (const auto& k : cases) {
    SCOPED_TRACE(k.str());
    auto x = floats(k.N * k.C * k.H * k.W, -1, 1, 5);
    auto w = floats(k.K * k.C * k.kh * k.kw, -0.5, 0.5, 6);
    auto b = floats(k.K, -1, 1, 7);
    auto gw = floats(k.N * k.K * k.hout() * k.wout(), -1, 1, 8);
    Graph g(DType::F32);
    std::vector<Tensor> ins = {g.input("x", {k.N, k.C, k.H, k.W}), g.input("w", {k.K, k.C, k.kh, k.kw})};
    if (k.bias) ins.push_back(g.input("b", {k.K}));
    Tensor y = build_conv(k, ins);
    Tensor loss = sum(mul(y, g.constant("g", y.shape(), gw)));
    Gradients gr = backward(loss, {ins[0], ins[1]});
    StateStore store(runtime());
    Executable exe(runtime(), g, store, {{y, gr[ins[0]], gr[ins[1]]}});
    exe.set_input(ins[0], x);
    exe.set_input(ins[1], w);
    if (k.bias) exe.set_input(ins[2], b);
    exe.run();
    Ref r = reference(k, x, w, b, gw);
    EXPECT_LE(max_rel_error(exe.read(y), r.y), 2e-6) << "forward";
    EXPECT_LE(max_rel_error(exe.read(gr[ins[0]]), r.dx), 2e-6) << "input gradient";
    EXPECT_LE(max_rel_error(exe.read(gr[ins[1]]), r.dw), 4e-6) << "weight gradient";
  }
}

// Few input channels and 64+ output channels on a large map: each
// conv_wgrad_t work-item takes every block of input channels, so dy is
// transposed in the kernel once (no conv_dy_channels_last), with at least 8
// chunks. 3 blocks (6, 6, 1) and two of 64 output channels, in place; 4
// blocks over a reflected map (x gathered, the grid wider than the output,
// chunks that start inside rows); a 1x1 stride-2 conv.

TEST(Conv2d, WeightGradientOverAllInputChannelBlocksMatchesReference) {
  const std::vector<ConvCase>& cases = kWeightGradientOverAllBlocks;
  for (const ConvCase& k : cases) {
    SCOPED_TRACE(k.str());
    Graph g(DType::F32);
    Tensor x = g.input("x", {k.N, k.C, k.H, k.W}), w = g.input("w", {k.K, k.C, k.kh, k.kw});
    Tensor y = conv2d(x, w, Tensor(), k.stride, k.pad, k.mode);
    Gradients gr = backward(sum(mul(y, g.constant("g", y.shape(), floats(y.numel(), -1, 1, 5)))), {w});
    StateStore store(runtime());
    Executable exe(runtime(), g, store, {{gr[w]}});
    int transposes = 0, wgrads = 0;
    for (const Launch& l : exe.launches()) {
      transposes += l.name.find(":conv_dy_channels_last") != std::string::npos;
      wgrads += l.name.find(":conv_wgrad_t") != std::string::npos;
    }
    EXPECT_EQ(transposes, 0) << "dy's channels-last copy";
    EXPECT_EQ(wgrads, 1) << "conv_wgrad_t launches";
  }
  check_against_reference(DType::F32, cases, 2e-6);
}

// In double, layer 1's 11 blocks x 9 taps of accumulators take 304 KiB of
// private memory per work-item.
TEST(Conv2dLong, WeightGradientOverAllInputChannelBlocksMatchesReferenceInDouble) {
  CLG_REQUIRE_FP64();
  check_against_reference(DType::F64,
                          {kWeightGradientOverAllBlocks[0], kWeightGradientOverAllBlocks[2],
                           kWeightGradientOverAllBlocks[3], {2, 64, 64, 64, 64, 3, 3, 1, 1, PaddingMode::Zeros, false}},
                          1e-12);
}

// Central differences in double, one input at a time, on awkward shapes:
// each pass of 3x3, 5x5, 7x7 and 1x1 convs, strides 1 and 2, reflected,
// read in place and gathered; the long test has the others.
const std::vector<ConvCase> kFiniteDifferenceCases = {
    {2, 3, 4, 9, 7, 3, 3, 2, 1, PaddingMode::Reflect, true},
    {1, 2, 3, 11, 10, 7, 7, 2, 3, PaddingMode::Zeros, false},
    {1, 4, 3, 8, 18, 1, 1, 2, 0, PaddingMode::Zeros, false},  // its input gradient straight into dx with zeros
    {1, 32, 33, 5, 6, 3, 3, 2, 1, PaddingMode::Zeros, true},  // channels in the lanes, shared dy gather
    {2, 4, 5, 5, 7, 1, 1, 1, 0, PaddingMode::Zeros, true},    // 1x1 passes reading their source in place
    {1, 8, 3, 6, 8, 3, 3, 2, 1, PaddingMode::Zeros, false},   // stride-2 input gradient, paired phases
    {1, 2, 32, 9, 10, 7, 7, 2, 3, PaddingMode::Zeros, false}, // a stem in place, 6 taps a weight-gradient pass
    {1, 7, 32, 9, 8, 5, 5, 2, 2, PaddingMode::Zeros, false},  // 25 taps in place, a partial channel block
};
const std::vector<ConvCase> kFiniteDifferenceLongCases = {
    {2, 3, 5, 7, 9, 3, 3, 1, 1, PaddingMode::Zeros, true},
    {2, 4, 1, 6, 7, 5, 5, 1, 2, PaddingMode::Reflect, true},
    {2, 5, 9, 5, 6, 1, 1, 2, 0, PaddingMode::Zeros, true},
    {1, 6, 32, 4, 5, 3, 3, 1, 1, PaddingMode::Zeros, false},  // channels-last weight gradient
    {1, 2, 32, 6, 7, 3, 3, 2, 1, PaddingMode::Zeros, false},  // weight gradient tile of channels x taps
    {1, 6, 33, 4, 5, 1, 1, 1, 0, PaddingMode::Zeros, false},  // 1x1 in place with channels in the lanes
    {1, 8, 3, 18, 22, 3, 3, 2, 1, PaddingMode::Zeros, false}, // paired phases, stores across dy's rows of 11
    {1, 4, 32, 5, 30, 3, 3, 1, 1, PaddingMode::Zeros, true},  // in place, channels in the lanes, 3 tiles a row
    // every block of input channels in one weight-gradient work-item
    {2, 13, 70, 67, 63, 3, 3, 1, 1, PaddingMode::Zeros, false},
    {1, 70, 128, 64, 64, 1, 1, 2, 0, PaddingMode::Zeros, false},  // the same for a 1x1 over 12 blocks
};

void check_finite_differences(const std::vector<ConvCase>& cases) {
  for (const auto& k : cases) {
    auto sp = specs(k);
    // One input at a time, the others constants: expect_gradients_match reads
    // the analytic gradient of input i after the finite-difference runs of
    // the inputs before it (from the last perturbed run), and dx depends on w,
    // dw on x.
    for (size_t which = 0; which < sp.size(); ++which) {
      SCOPED_TRACE(k.str() + " wrt input " + std::to_string(which));
      auto build = [&](Graph& g, const std::vector<Tensor>& in) {
        std::vector<Tensor> all;
        for (size_t i = 0; i < sp.size(); ++i)
          all.push_back(i == which ? in[0]
                                   : g.constant("fixed" + std::to_string(i), sp[i].shape,
                                                random_values(numel(sp[i].shape), sp[i].lo, sp[i].hi, 50 + i)));
        return build_conv(k, all);
      };
      expect_gradients_match(build, {sp[which]}, {1e-6, 1e-6, 1e-8, 20, 7});
    }
  }
}

TEST(Conv2d, GradientsMatchFiniteDifferences) { check_finite_differences(kFiniteDifferenceCases); }
TEST(Conv2dLong, GradientsMatchFiniteDifferences) { check_finite_differences(kFiniteDifferenceLongCases); }

void check_float_against_double(const std::vector<ConvCase>& cases) {
  for (const auto& k : cases) {
    SCOPED_TRACE(k.str());
    expect_f32_matches_f64([&](Graph&, const std::vector<Tensor>& in) { return build_conv(k, in); }, specs(k), 1e-5);
  }
}

// The reference tests hold float to 2e-6 of the double reference already;
// the long test compares the builds on larger sums.
TEST(Conv2d, FloatMatchesDouble) { check_float_against_double({kLargeMapPixelVectors}); }
TEST(Conv2dLong, FloatMatchesDouble) {
  check_float_against_double({
      {2, 8, 16, 21, 17, 7, 7, 2, 3, PaddingMode::Reflect, false},
      {2, 12, 40, 11, 13, 3, 3, 2, 1, PaddingMode::Zeros, false},
      {2, 33, 36, 7, 9, 3, 3, 2, 1, PaddingMode::Reflect, true},
      {2, 12, 40, 12, 14, 3, 3, 2, 1, PaddingMode::Zeros, false},  // paired input-gradient phases
      {2, 13, 70, 67, 63, 3, 3, 1, 1, PaddingMode::Zeros, false},  // all input-channel blocks per weight-gradient item
      {2, 70, 130, 40, 42, 1, 1, 2, 0, PaddingMode::Zeros, false},  // the same for a 1x1 over 12 blocks
  });
}

// What the default suite leaves to the long tests are only more sizes of
// the kinds of programs that it checks: its cases build every kind that the
// long tests' cases build, read in place and gathered; in double and with
// lane-by-lane stores (the same sources with other types or stores), every
// kernel read in place and gathered.
TEST(Conv2d, CoreCasesBuildEveryKindOfProgram) {
  struct Set {
    const char* what;
    DType dtype;
    bool masked, coarse;
    std::vector<bool> direct;
    std::vector<ConvCase> all, core;
  };
  const std::vector<Set> sets = {
      {"reference", DType::F32, true, false, {true, false}, kCases, core_cases()},
      {"in place against gathered", DType::F32, true, false, {true, false}, kCases, kDirectCases},
      {"lane by lane", DType::F32, false, true, {true, false}, lane_by_lane_cases(), kLaneByLaneCore},
      {"in double", DType::F64, true, true, {true},
       joined({kDoubleCases, kDoubleLongCases, kFiniteDifferenceCases, kFiniteDifferenceLongCases, kDirectInDouble}),
       joined({kDoubleCases, kFiniteDifferenceCases, {kCases[7]}})},
  };
  for (const Set& set : sets)
    for (bool direct : set.direct) {
      SCOPED_TRACE(std::string(set.what) + (direct ? "" : ", direct convs off"));
      ScopedSetting direct_convs("CLGRAPH_DIRECT_CONVS", direct ? "1" : "0");
      ScopedMaskedStores masked(set.masked);
      const auto all = program_kinds(set.all, set.dtype, set.coarse);
      const auto core = program_kinds(set.core, set.dtype, set.coarse);
      EXPECT_GE(core.size(), 4u);
      for (const std::string& kind : all) EXPECT_TRUE(core.count(kind)) << "built by the long tests only: " << kind;
    }
}

// Convolutions of one weight parameter (same K, C, kernel; any input
// sizes and strides), compiled into one step with the gradients of every
// input and of the weight, run twice with the weight changed in between:
// outputs and gradients against the reference each time.
// kernel_launches, if given, gets the number of launches of each kernel.
void check_convs_of_one_weight(const std::vector<ConvCase>& cases, uint64_t seed, DType dtype = DType::F32,
                               std::map<std::string, int>* kernel_launches = nullptr) {
  const ConvCase& k0 = cases.front();
  // Double precision agrees with the reference to rounding.
  const double tol = dtype == DType::F64 ? 1e-10 : 2e-5;
  Graph g(dtype);
  Tensor w = g.param("w", {k0.K, k0.C, k0.kh, k0.kw}, Init::uniform(-0.5, 0.5, 3));
  std::vector<Tensor> xs, ys;
  std::vector<std::vector<double>> xv, gv;
  Tensor loss;
  for (size_t i = 0; i < cases.size(); ++i) {
    const ConvCase& k = cases[i];
    std::string id = std::to_string(i);
    xs.push_back(g.input("x" + id, {k.N, k.C, k.H, k.W}));
    ys.push_back(conv2d(xs.back(), w, {}, k.stride, k.pad));
    xv.push_back(floats(k.N * k.C * k.H * k.W, -1, 1, seed + 2 * i));
    gv.push_back(floats(k.N * k.K * k.hout() * k.wout(), -1, 1, seed + 2 * i + 1));
    Tensor term = sum(mul(ys.back(), g.constant("g" + id, ys.back().shape(), gv.back())));
    loss = i == 0 ? term : loss + term;
  }
  std::vector<Tensor> wrt = xs;
  wrt.push_back(w);
  Gradients gr = backward(loss, wrt);
  std::vector<Tensor> outs = ys;
  for (Tensor t : wrt) outs.push_back(gr[t]);
  StateStore store(runtime());
  Executable exe(runtime(), g, store, {outs});
  EXPECT_GT(exe.kept_bytes(), 0u);
  if (kernel_launches)
    for (const Launch& l : exe.launches()) ++(*kernel_launches)[l.name.substr(l.name.rfind(':') + 1)];
  for (size_t i = 0; i < cases.size(); ++i) exe.set_input(xs[i], xv[i]);
  for (int run = 0; run < 2; ++run) {
    SCOPED_TRACE("run " + std::to_string(run));
    auto wv = floats(k0.K * k0.C * k0.kh * k0.kw, -0.5, 0.5, seed + 100 + static_cast<uint64_t>(run));
    store.write("w", wv);
    exe.run();
    std::vector<double> dw;
    for (size_t i = 0; i < cases.size(); ++i) {
      SCOPED_TRACE(cases[i].str());
      Ref r = reference(cases[i], xv[i], wv, {}, gv[i]);
      EXPECT_LE(max_rel_error(exe.read(ys[i]), r.y), tol) << "y" << i;
      EXPECT_LE(max_rel_error(exe.read(gr[xs[i]]), r.dx), tol) << "dx" << i;
      if (dw.empty()) dw.assign(r.dw.size(), 0.0);
      for (size_t j = 0; j < dw.size(); ++j) dw[j] += r.dw[j];
    }
    EXPECT_LE(max_rel_error(exe.read(gr[w]), dw), 2.5 * tol) << "dw";
  }
}

// A parameter's packed weights are made once per run and read by every
// conv that uses it: two convolutions of one weight (stride 1 and stride 2,
// so both the plain and the phase-split transposed packings are shared).
TEST(Conv2d, SharedParameterWeightsArePackedOncePerRun) {
  check_convs_of_one_weight({{2, 6, 40, 11, 13, 3, 3, 1, 1, PaddingMode::Zeros, false},
                             {2, 6, 40, 12, 9, 3, 3, 2, 1, PaddingMode::Zeros, false}},
                            21);
}

// A 1x1 stride-2 input gradient on an even dx writes all of dx, the zeros
// between its pixels included, with no fill and no merge of phase planes:
// with dx's memory full of NaNs before a run, it comes out as before. Its
// one phase through conv_fwd (20 channels of dx, rows of 17 outputs) and
// through conv_fwd_t (128, channels in the lanes).
TEST(Conv2d, StridedOneByOneInputGradientWritesAllOfDx) {
  for (const ConvCase& k : {ConvCase{2, 20, 24, 18, 34, 1, 1, 2, 0, PaddingMode::Zeros, false}, kStrided1x1InPlace}) {
    SCOPED_TRACE(k.str());
    Graph g(DType::F32);
    Tensor x = g.input("x", {k.N, k.C, k.H, k.W}), w = g.input("w", {k.K, k.C, 1, 1});
    Tensor y = conv2d(x, w, Tensor(), k.stride, k.pad, k.mode);
    Gradients gr = backward(sum(mul(y, g.constant("g", y.shape(), floats(y.numel(), -1, 1, 5)))), {x});
    StateStore store(runtime());
    Executable exe(runtime(), g, store, {{gr[x]}});
    std::map<std::string, int> kernels;
    for (const Launch& l : exe.launches())
      if (l.name.find("conv2d_grad_input") != std::string::npos) ++kernels[l.name.substr(l.name.rfind(':') + 1)];
    EXPECT_EQ(kernels["conv_merge_phases"], 0);
    EXPECT_EQ(kernels["fill"], 0);
    EXPECT_EQ(kernels[k.C >= 32 ? "conv_fwd_t" : "conv_fwd"], 1);
    exe.set_input(x, floats(k.N * k.C * k.H * k.W, -1, 1, 1));
    exe.set_input(w, floats(k.K * k.C, -0.5, 0.5, 2));
    exe.run();
    const std::vector<double> clean = exe.read(gr[x]);
    ASSERT_NE(std::count(clean.begin(), clean.end(), 0.0), 0) << "dx has its zeros between the pixels";
    const std::vector<float> nans(clean.size(), NAN);
    runtime().write(exe.buffer(gr[x]), 0, nans.size() * sizeof(float), nans.data(), "dx filled with NaNs");
    exe.run();
    const std::vector<double> again = exe.read(gr[x]);
    EXPECT_EQ(std::count_if(again.begin(), again.end(), [](double v) { return std::isnan(v); }), 0);
    EXPECT_EQ(again, clean);
  }
}

// A stride-2 input gradient whose phases pair (an even map, 8+ channels of
// dx: conv_igrad_pair) reads the forward's packed weights of the parameter:
// one packing in all, renewed each run (the runs' weights differ), here
// with a partial block of dx channels (10 = 4 + 4 + 2).
TEST(Conv2d, PairedInputGradientReadsTheForwardsPacking) {
  std::map<std::string, int> launches;
  check_convs_of_one_weight({{2, 10, 40, 12, 14, 3, 3, 2, 1, PaddingMode::Zeros, false}}, 61, DType::F32, &launches);
  EXPECT_EQ(launches["conv_igrad_pair"], 2);
  EXPECT_EQ(launches["conv_repack"], 1);
  EXPECT_EQ(launches["conv_repack_phases"], 0);
}

// The input gradients' weight packings (conv_repack_phases: every phase of
// a stride-2 conv in one pass, 16 output channels at a time through a
// register transpose, the rest element by element): 37 input channels (two
// whole groups of 16 and a remainder), two stride-2 convs of one shape (the
// second reads the first one's packings) and one of another shape (an even
// map, whose paired phases read the forward's packing), a stride-1 conv
// beside them; in float and in double (the transpose's shuffles over
// double16).
TEST(Conv2d, PhasePackingsServeEveryInputGradientOfTheWeight) {
  const ConvCase b{2, 37, 18, 12, 9, 3, 3, 2, 1, PaddingMode::Zeros, false};
  const std::vector<ConvCase> cases = {b, b, {1, 37, 18, 24, 30, 3, 3, 2, 1, PaddingMode::Zeros, false},
                                       {1, 37, 18, 9, 11, 3, 3, 1, 1, PaddingMode::Zeros, false}};
  for (DType t : {DType::F32, DType::F64}) {
    SCOPED_TRACE(dtype_name(t));
    check_convs_of_one_weight(cases, 41, t);
  }
}

TEST(Conv2d, BadShapesGiveClearErrors) {
  Graph g;
  Tensor x = g.input("x", {2, 3, 9, 13});
  Tensor w = g.input("w", {8, 4, 3, 3});
  Tensor w3 = g.input("w3", {8, 3, 3, 3});
  expect_error([&] { conv2d(x, w); }, {"op conv2d", "[2,3,9,13]", "[8,4,3,3]", "channels"});
  expect_error([&] { conv2d(g.input("x3", {3, 9, 13}), w3); }, {"op conv2d", "rank 4", "[3,9,13]"});
  expect_error([&] { conv2d(x, w3, g.input("b", {7})); }, {"op conv2d", "bias", "[7]"});
  expect_error([&] { conv2d(x, w3, {}, 0, 1); }, {"op conv2d", "stride"});
  expect_error([&] { conv2d(x, g.input("w11", {8, 3, 11, 11})); }, {"op conv2d", "kernel", "[8,3,11,11]"});
  expect_error([&] { conv2d(x, w3, {}, 1, 9, PaddingMode::Reflect); }, {"op conv2d", "reflect"});
  expect_error([&] { reflect_pad2d(x, 9); }, {"op reflect_pad2d", "[2,3,9,13]", "pad"});
  expect_error([&] { reflect_pad2d(g.input("v", {5}), 1); }, {"op reflect_pad2d", "rank"});
  // A gathered input of the wrong size for the weight gradient.
  Tensor dy = g.input("dy", {2, 8, 9, 13});
  expect_error([&] {
    g.apply("conv2d_grad_weight", {dy, x, g.input("xq", {100})},
            {{"stride", int64_t{1}}, {"padding", int64_t{1}}, {"kh", int64_t{3}}, {"kw", int64_t{3}}});
  }, {"op conv2d_grad_weight", "gathered x", "[100]"});
  // A 1x1 stride-1 conv without padding reads x in place: it has no
  // gathered x to pass.
  expect_error([&] {
    g.apply("conv2d_grad_weight", {dy, x, g.input("xq1", {100})},
            {{"stride", int64_t{1}}, {"padding", int64_t{0}}, {"kh", int64_t{1}}, {"kw", int64_t{1}}});
  }, {"op conv2d_grad_weight", "in place"});
  // What is valid is accepted and has PyTorch's output size.
  EXPECT_EQ(conv2d(x, w3, {}, 2, 1).shape(), (Shape{2, 8, 5, 7}));
  EXPECT_EQ(reflect_pad2d(x, 3).shape(), (Shape{2, 3, 15, 19}));
}

TEST(ReflectPad2d, MatchesReference) {
  struct Case {
    Shape s;
    int pad;
  };
  for (const auto& c : std::vector<Case>{{{2, 3, 9, 13}, 1}, {{2, 3, 9, 13}, 4}, {{5, 7, 6}, 5}, {{4, 2}, 1}, {{3, 3, 17, 2}, 1}}) {
    SCOPED_TRACE(shape_str(c.s) + " pad " + std::to_string(c.pad));
    auto x = floats(numel(c.s), -1, 1, 9);
    auto y = run_op(DType::F32, [&](Graph&, const std::vector<Tensor>& in) { return reflect_pad2d(in[0], c.pad); }, {c.s},
                    {x});
    int64_t H = c.s[c.s.size() - 2], W = c.s.back();
    EXPECT_EQ(y, ref_reflect_pad(x, numel(c.s) / (H * W), H, W, c.pad));
  }
}

TEST(ReflectPad2d, GradientsMatchFiniteDifferences) {
  // Pads up to H-1 make each pixel appear up to three times per axis.
  for (int pad : {1, 3, 4}) {
    SCOPED_TRACE(pad);
    expect_gradients_match([&](Graph&, const std::vector<Tensor>& in) { return reflect_pad2d(in[0], pad); },
                           {{{2, 3, 5, 7}, -1, 1}}, {1e-6, 1e-6, 1e-8, 64, 3});
  }
}

TEST(ReflectPad2d, FloatMatchesDouble) {
  expect_f32_matches_f64([&](Graph&, const std::vector<Tensor>& in) { return reflect_pad2d(in[0], 2); },
                         {{{3, 4, 11, 9}, -1, 1}}, 1e-6);
}

}  // namespace
}  // namespace clg::test
