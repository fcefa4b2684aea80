// Graph passes: autodiff (fan-out, skipped branches, shared gradients), the
// schedule, the memory planner (reuse without overlap of live tensors), the
// gradient arena, persistent state shared between executables, optimizers.
#include <array>
#include <cmath>
#include <random>

#include "graph/ops/conv.h"
#include "graph/ops/launch.h"
#include "graph/ops/optim.h"
#include "op_test_util.h"
#include "train/optimizer.h"

namespace clg::test {
namespace {

TEST(Autodiff, FanOutAccumulates) {
  CLG_REQUIRE_FP64();
  Graph g(DType::F64);
  Tensor x = g.input("x", {5});
  Tensor loss = sum(x * x + x * 3.0 + exp(x));
  auto gr = backward(loss, {x});
  StateStore store(runtime());
  Executable exe(runtime(), g, store, {{gr[x]}});
  std::vector<double> v = {-1, -0.5, 0, 0.5, 2};
  exe.set_input(x, v);
  exe.run();
  auto d = exe.read(gr[x]);
  for (size_t i = 0; i < v.size(); ++i) EXPECT_NEAR(d[i], 2 * v[i] + 3 + std::exp(v[i]), 1e-12);
}

TEST(Autodiff, SkipsBranchesThatNeedNoGradient) {
  auto count_grad_nodes = [](const Graph& g) {
    int n = 0;
    for (const auto& node : g.nodes()) n += node.is_grad;
    return n;
  };
  Graph g1, g2;
  for (Graph* g : {&g1, &g2}) {
    Tensor x = g->input("x", {4});
    Tensor c = g->input("c", {4});
    Tensor loss = sum(mul(exp(x), log(c)));
    auto gr = g == &g1 ? backward(loss, {x}) : backward(loss, {x, c});
    EXPECT_TRUE(gr[x].valid());
    EXPECT_EQ(gr[c].valid(), g == &g2);
  }
  EXPECT_LT(count_grad_nodes(g1), count_grad_nodes(g2));
  Graph g3;
  Tensor a = g3.input("a", {3});
  Tensor b = g3.input("b", {3});
  EXPECT_TRUE(backward(sum(b), {a}).of_param.empty()) << "a loss independent of a has no gradient for it";
  EXPECT_THROW(backward(exp(a), {a}), GraphError) << "a non-scalar loss must be refused";
}

TEST(Autodiff, ParameterGradientsLiveInOneContiguousBuffer) {
  CLG_REQUIRE_FP64();
  Graph g(DType::F64);
  Tensor x = g.input("x", {3, 4});
  Tensor p1 = g.param("p1", {4}, Init::constant(0.5));
  Tensor p2 = g.param("p2", {4}, Init::constant(-1.0));
  Tensor p3 = g.param("p3", {3, 1}, Init::constant(2.0));
  // p1 + p2 makes one gradient tensor serve two parameters: the engine must
  // give each its own copy in the arena.
  Tensor loss = sum((x * p1 + p1 + p2) * p3);
  auto gr = backward(loss);
  ASSERT_EQ(gr.of_param.size(), 3u);
  StateStore store(runtime());
  Executable exe(runtime(), g, store, {{loss}});
  std::vector<double> xv(12);
  for (size_t i = 0; i < 12; ++i) xv[i] = 0.1 * static_cast<double>(i);
  exe.set_input(x, xv);
  exe.run();
  EXPECT_EQ(exe.gradient_bytes(), 3 * exe.plan().alignment) << "three small gradients, each aligned";
  std::vector<double> g1 = exe.read(gr[p1]), g2 = exe.read(gr[p2]), g3 = exe.read(gr[p3]);
  for (int j = 0; j < 4; ++j) {
    double sx = 0;
    for (int i = 0; i < 3; ++i) sx += xv[static_cast<size_t>(i * 4 + j)] * 2.0;
    EXPECT_NEAR(g1[static_cast<size_t>(j)], sx + 3 * 2.0, 1e-12);
    EXPECT_NEAR(g2[static_cast<size_t>(j)], 3 * 2.0, 1e-12);
  }
  for (int i = 0; i < 3; ++i) {
    double s = 0;
    for (int j = 0; j < 4; ++j) s += xv[static_cast<size_t>(i * 4 + j)] * 0.5 + 0.5 - 1.0;
    EXPECT_NEAR(g3[static_cast<size_t>(i)], s, 1e-12);
  }
  // The same values through the single arena buffer, each at its offset.
  std::vector<double> arena(exe.gradient_bytes() / 8);
  runtime().read(exe.gradient_buffer(), 0, exe.gradient_bytes(), arena.data(), "gradient arena");
  size_t stride = exe.plan().alignment / 8;
  std::vector<std::vector<double>*> by_param = {&g1, &g2, &g3};
  for (size_t k = 0; k < 3; ++k)
    for (size_t i = 0; i < by_param[k]->size(); ++i) EXPECT_EQ(arena[k * stride + i], (*by_param[k])[i]);
}

// A random chain-and-branch graph: every planned tensor that is live at the
// same time as another must not share bytes with it, and results must equal
// those of a plan without reuse.
TEST(MemoryPlanner, ReusesMemoryWithoutOverlappingLiveTensors) {
  for (uint64_t seed = 1; seed <= 5; ++seed) {
    Graph g;
    Tensor x = g.input("x", {64, 65});
    std::vector<Tensor> pool = {x};
    std::mt19937_64 rng(seed);
    for (int i = 0; i < 40; ++i) {
      Tensor a = pool[rng() % pool.size()];
      Tensor b = pool[rng() % pool.size()];
      switch (rng() % 4) {
        case 0: pool.push_back(a + b); break;
        case 1: pool.push_back(tanh(a)); break;
        case 2: pool.push_back(a * b * 0.5); break;
        default: pool.push_back(sum(a, {1}, true) + b); break;
      }
      if (pool.size() > 6) pool.erase(pool.begin() + static_cast<long>(rng() % (pool.size() - 1)));
    }
    Tensor out = mean(pool.back());
    std::vector<int> outs = {out.id()};
    auto sched = schedule_nodes(g, outs);
    auto plan = plan_memory(g, sched, outs, 256);
    EXPECT_LT(plan.arena_bytes, plan.naive_bytes) << "seed " << seed;
    // Lifetimes, recomputed independently.
    std::vector<int> first(g.num_tensors(), -1), last(g.num_tensors(), -1);
    for (int s = 0; s < static_cast<int>(sched.size()); ++s) {
      const Node& n = g.node(sched[static_cast<size_t>(s)]);
      for (int o : n.outputs) {
        int r = plan.alias_root[static_cast<size_t>(o)];
        if (first[static_cast<size_t>(r)] < 0) first[static_cast<size_t>(r)] = s;
        last[static_cast<size_t>(r)] = std::max(last[static_cast<size_t>(r)], s);
      }
      for (int in : n.inputs) {
        int r = plan.alias_root[static_cast<size_t>(in)];
        last[static_cast<size_t>(r)] = std::max(last[static_cast<size_t>(r)], s);
      }
    }
    last[static_cast<size_t>(out.id())] = static_cast<int>(sched.size());
    for (size_t a = 0; a < g.num_tensors(); ++a)
      for (size_t b = a + 1; b < g.num_tensors(); ++b) {
        if (plan.arena_offset[a] < 0 || plan.arena_offset[b] < 0) continue;
        bool live_together = first[a] <= last[b] && first[b] <= last[a];
        auto a0 = plan.arena_offset[a], a1 = a0 + static_cast<int64_t>(g.tensor(static_cast<int>(a)).bytes());
        auto b0 = plan.arena_offset[b], b1 = b0 + static_cast<int64_t>(g.tensor(static_cast<int>(b)).bytes());
        if (live_together) {
          EXPECT_TRUE(a1 <= b0 || b1 <= a0) << "tensors " << a << " and " << b << " overlap";
        }
      }
    std::vector<double> results[2];
    auto xv = random_values(64 * 65, -1, 1, seed);
    for (int reuse = 0; reuse < 2; ++reuse) {
      StateStore store(runtime());
      CompileOptions co{{out}, reuse == 1};
      Executable exe(runtime(), g, store, co);
      exe.set_input(x, xv);
      exe.run();
      results[reuse] = exe.read(out);
    }
    EXPECT_EQ(results[0], results[1]) << "seed " << seed;
  }
}

TEST(MemoryPlanner, ChainReusesTwoBuffers) {
  Graph g;
  Tensor x = g.input("x", {1000});
  Tensor y = x;
  for (int i = 0; i < 20; ++i) y = tanh(y);
  auto outs = std::vector<int>{y.id()};
  auto plan = plan_memory(g, schedule_nodes(g, outs), outs, 256);
  size_t one = (4000 + 255) / 256 * 256;
  EXPECT_EQ(plan.naive_bytes, 20 * one);
  EXPECT_EQ(plan.arena_bytes, 2 * one);
}

// The arena's tensors live at one step bound the arena from below; a chain
// needs no more than that.
TEST(MemoryPlanner, PeakLiveBytesBoundTheArena) {
  Graph g;
  Tensor x = g.input("x", {1000});
  Tensor a = tanh(x), b = tanh(a), c = a * b;  // a lives until c: three 4000-byte tensors at c's step
  Tensor y = c;
  for (int i = 0; i < 5; ++i) y = tanh(y);
  auto outs = std::vector<int>{y.id()};
  auto plan = plan_memory(g, schedule_nodes(g, outs), outs, 256);
  size_t one = (4000 + 255) / 256 * 256;
  EXPECT_EQ(plan.peak_live_bytes, 3 * one);
  EXPECT_EQ(plan.arena_bytes, 3 * one);
}

// Extras (kept memory) go where no tensor lives at their steps: after a
// wide tensor dies its bytes are free; while two are live they are not.
TEST(MemoryPlanner, ExtrasTakeBytesNoTensorUsesAtTheirSteps) {
  Graph g;
  Tensor x = g.input("x", {4096});
  Tensor a = tanh(x), b = tanh(a);                 // steps 0 and 1: 16 KiB each, both live at 1
  Tensor s = sum(b, {0}, true), t = tanh(s), u = tanh(t);  // steps 2-4: one alignment each
  auto outs = std::vector<int>{u.id()};
  auto sched = schedule_nodes(g, outs);
  ASSERT_EQ(sched.size(), 5u);
  const size_t wide = 4096 * 4;
  auto alone = plan_memory(g, sched, outs, 256);
  EXPECT_EQ(alone.extra_bytes, 0u);
  // Live at steps 3-4, where a's and b's bytes are free.
  auto late = plan_memory(g, sched, outs, 256, true, 0, {{wide, 3, 4}});
  EXPECT_EQ(late.arena_bytes, alone.arena_bytes) << "the tensors are placed as without extras";
  EXPECT_EQ(late.extra_bytes, 0u);
  const int64_t off = late.extra_offset.at(0);
  for (Tensor live : {t, u}) {
    const int64_t t0 = late.arena_offset[static_cast<size_t>(live.id())];
    EXPECT_TRUE(off + static_cast<int64_t>(wide) <= t0 || t0 + 256 <= off) << "the extra overlaps a live tensor";
  }
  // Live at step 1 beside a and b: the arena grows by its bytes.
  auto early = plan_memory(g, sched, outs, 256, true, 0, {{wide, 1, 1}});
  EXPECT_EQ(early.extra_bytes, wide);
  EXPECT_EQ(early.extra_offset.at(0), static_cast<int64_t>(early.arena_bytes));
  // Without reuse every extra gets bytes of its own after the tensors.
  auto own = plan_memory(g, sched, outs, 256, false, 0, {{wide, 3, 4}, {100, 0, 4}});
  EXPECT_EQ(own.extra_offset.at(0), static_cast<int64_t>(own.arena_bytes));
  EXPECT_EQ(own.extra_offset.at(1), static_cast<int64_t>(own.arena_bytes + wide));
  EXPECT_EQ(own.extra_bytes, wide + 256);
}

// Random extras beside random tensors: no two blocks live at a common step
// share a byte.
TEST(MemoryPlanner, ExtrasNeverOverlapWhatIsLiveWithThem) {
  for (uint64_t seed = 1; seed <= 5; ++seed) {
    Graph g;
    Tensor x = g.input("x", {32, 33});
    std::vector<Tensor> pool = {x};
    std::mt19937_64 rng(seed);
    for (int i = 0; i < 30; ++i) {
      Tensor a = pool[rng() % pool.size()], b = pool[rng() % pool.size()];
      pool.push_back(rng() % 2 ? a + b : tanh(a));
      if (pool.size() > 5) pool.erase(pool.begin() + static_cast<long>(rng() % (pool.size() - 1)));
    }
    Tensor out = mean(pool.back());
    std::vector<int> outs = {out.id()};
    auto sched = schedule_nodes(g, outs);
    const int steps = static_cast<int>(sched.size());
    std::vector<ArenaExtra> extras;
    for (int i = 0; i < 8; ++i) {
      int f = static_cast<int>(rng() % static_cast<uint64_t>(steps));
      extras.push_back({1000 + rng() % 9000, f, f + static_cast<int>(rng() % static_cast<uint64_t>(steps - f))});
    }
    auto plan = plan_memory(g, sched, outs, 256, true, 0, extras);
    // Blocks: (offset, bytes, first, last) of the tensors, then of the extras.
    std::vector<std::array<int64_t, 4>> blocks;
    std::vector<int> first(g.num_tensors(), -1), last(g.num_tensors(), -1);
    for (int st = 0; st < steps; ++st) {
      const Node& n = g.node(sched[static_cast<size_t>(st)]);
      for (int o : n.outputs) first[static_cast<size_t>(o)] = st, last[static_cast<size_t>(o)] = st;
      for (int in : n.inputs) last[static_cast<size_t>(in)] = std::max(last[static_cast<size_t>(in)], st);
    }
    last[static_cast<size_t>(out.id())] = steps;
    for (size_t t = 0; t < g.num_tensors(); ++t)
      if (plan.arena_offset[t] >= 0)
        blocks.push_back({plan.arena_offset[t], static_cast<int64_t>(g.tensor(static_cast<int>(t)).bytes()),
                          first[t], last[t]});
    const size_t ntensors = blocks.size();
    for (size_t i = 0; i < extras.size(); ++i) {
      blocks.push_back({plan.extra_offset[i], static_cast<int64_t>(extras[i].bytes), extras[i].first, extras[i].last});
      EXPECT_LE(static_cast<size_t>(plan.extra_offset[i]) + extras[i].bytes, plan.arena_bytes + plan.extra_bytes);
    }
    for (size_t a = ntensors; a < blocks.size(); ++a)
      for (size_t b = 0; b < blocks.size(); ++b) {
        if (a == b || blocks[a][3] < blocks[b][2] || blocks[b][3] < blocks[a][2]) continue;
        EXPECT_TRUE(blocks[a][0] + blocks[a][1] <= blocks[b][0] || blocks[b][0] + blocks[b][1] <= blocks[a][0])
            << "seed " << seed << ": extra " << a - ntensors << " overlaps block " << b;
      }
    EXPECT_LE(plan.peak_live_bytes, plan.arena_bytes);
  }
}

// A conv whose weight gradient reads the forward's gathered input does not
// keep the input itself: its bytes are reused in the backward pass, and the
// gradients equal those of a plan that reuses nothing.
TEST(MemoryPlanner, WeightGradientWithTheGatheredInputFreesTheInput) {
  Graph g;
  Tensor x0 = g.input("x0", {2, 3, 12, 12});
  Tensor w = g.param("w", {4, 3, 3, 3}, Init::uniform(-0.5, 0.5, 1));
  Tensor x = x0 * 2.0;  // an intermediate whose own gradient needs nothing
  Tensor y = conv2d(x, w, {}, 1, 1, PaddingMode::Reflect);
  Tensor loss = sum(y * y);
  Gradients gr = backward(loss, {x0, w});
  std::vector<int> outs = {loss.id(), gr[x0].id(), gr[w].id()};
  auto sched = schedule_nodes(g, outs);
  auto plan = plan_memory(g, sched, outs, 256);
  int conv_step = -1;
  for (size_t s = 0; s < sched.size(); ++s)
    if (g.node(sched[s]).op == "conv2d") conv_step = static_cast<int>(s);
  ASSERT_GE(conv_step, 0);
  const int64_t x_lo = plan.arena_offset[static_cast<size_t>(x.id())];
  const int64_t x_hi = x_lo + static_cast<int64_t>(x.numel() * 4);
  bool reused = false;
  for (size_t s = static_cast<size_t>(conv_step) + 1; s < sched.size(); ++s)
    for (int o : g.node(sched[s]).outputs) {
      const int64_t lo = plan.arena_offset[static_cast<size_t>(o)];
      reused = reused || (lo >= 0 && lo < x_hi && x_lo < lo + static_cast<int64_t>(g.tensor(o).bytes()));
    }
  EXPECT_TRUE(reused) << "nothing after the forward conv reuses x's bytes";
  auto xv = random_values(static_cast<size_t>(x0.numel()), -1, 1, 7);
  std::vector<double> results[2];
  for (int reuse = 0; reuse < 2; ++reuse) {
    StateStore store(runtime());
    CompileOptions co{{loss, gr[x0], gr[w]}, reuse == 1};
    Executable exe(runtime(), g, store, co);
    exe.set_input(x0, xv);
    exe.run();
    results[reuse] = exe.read(gr[w]);
    for (double v : exe.read(gr[x0])) results[reuse].push_back(v);
  }
  EXPECT_EQ(results[0], results[1]);
}

// Relu's gradient reads its output (positive exactly where the input is),
// so the input is free once the relu has run.
TEST(MemoryPlanner, ReluGradientKeepsTheOutputNotTheInput) {
  Graph g;
  Tensor x0 = g.param("x0", {64}, Init::uniform(-1, 1, 3));
  Tensor x = x0 * 2.0;
  Tensor y = relu(x);
  Tensor loss = sum(y * y);
  Gradients gr = backward(loss, {x0});
  int relu_grads = 0;
  for (const Node& n : g.nodes()) {
    if (n.op != "relu_grad") continue;
    ++relu_grads;
    EXPECT_EQ(n.inputs.at(0), y.id());
    for (int in : n.inputs) EXPECT_NE(in, x.id()) << "relu_grad reads relu's input";
  }
  EXPECT_EQ(relu_grads, 1);
  StateStore store(runtime());
  Executable exe(runtime(), g, store, {{gr[x0]}});
  exe.run();
  std::vector<double> xv = store.read("x0"), dx = exe.read(gr[x0]);
  for (size_t i = 0; i < xv.size(); ++i) EXPECT_EQ(dx[i], xv[i] > 0 ? 8 * xv[i] : 0.0) << i;
}

// Packed weights kept between convs share the activation arena between
// their first and last user: the same results as in a buffer of their own,
// and no more memory added than they take.
TEST(Executor, PackedWeightsShareTheActivationArena) {
  Graph g;
  Tensor x = g.input("x", {2, 8, 16, 16});
  Tensor w = g.param("w", {8, 8, 3, 3}, Init::uniform(-0.5, 0.5, 2));
  Tensor y1 = conv2d(x, w, {}, 1, 1);
  Tensor y2 = conv2d(tanh(y1), w, {}, 2, 1);
  Tensor loss = sum(y2 * y2);
  Gradients gr = backward(loss, {x, w});
  auto xv = random_values(static_cast<size_t>(x.numel()), -1, 1, 5);
  std::vector<double> results[2];
  size_t kept[2] = {0, 0}, added[2] = {0, 0};
  for (int in_arena = 0; in_arena < 2; ++in_arena) {
    StateStore store(runtime());
    CompileOptions co;
    co.outputs = {loss, gr[x], gr[w]};
    co.kept_in_arena = in_arena == 1;
    Executable exe(runtime(), g, store, co);
    exe.set_input(x, xv);
    exe.run();
    results[in_arena] = exe.read(gr[w]);
    for (double v : exe.read(gr[x])) results[in_arena].push_back(v);
    kept[in_arena] = exe.kept_bytes();
    added[in_arena] = exe.kept_added_bytes();
    if (in_arena) {
      EXPECT_EQ(added[1], exe.plan().extra_bytes);
    }
  }
  EXPECT_EQ(results[0], results[1]);
  EXPECT_GT(kept[0], 0u) << "the convs keep packed weights";
  EXPECT_EQ(kept[1], kept[0]);
  EXPECT_EQ(added[0], kept[0]) << "in a buffer of their own, all of it";
  EXPECT_LE(added[1], kept[1]);
}

TEST(Schedule, KeepsOnlyNeededNodesAndStateUpdates) {
  Graph g;
  Tensor x = g.input("x", {8});
  Tensor used = exp(x);
  Tensor unused = log(x);
  Tensor p = g.param("p", {8}, Init::zeros());
  Tensor buf = g.state("buf", {8}, Init::zeros());
  Tensor hyper = g.state("hyper", {static_cast<int64_t>(kSgdHyperSize)}, Init::zeros());
  sgd_momentum_update(p, used, buf, hyper);
  auto sched = schedule_nodes(g, {});
  ASSERT_EQ(sched.size(), 2u) << "exp and the update, not the unused log";
  EXPECT_EQ(g.node(sched[0]).op, "exp");
  EXPECT_EQ(g.node(sched[1]).op, "sgd_momentum");
  (void)unused;
}

TEST(Executor, ReadingAnOverwrittenIntermediateIsAnError) {
  Graph g;
  Tensor x = g.input("x", {8});
  Tensor a = exp(x);
  Tensor b = log(a);
  StateStore store(runtime());
  Executable exe(runtime(), g, store, {{b}});
  exe.run();
  try {
    exe.read(a);
    FAIL() << "an intermediate that is not an output was readable";
  } catch (const GraphError& e) {
    EXPECT_NE(std::string(e.what()).find("CompileOptions::outputs"), std::string::npos) << e.what();
  }
  EXPECT_THROW(exe.set_input(x, std::vector<double>(7)), GraphError);
}

// Replaying a subset of the recorded launches (what `clgraph bench conv`
// loops) recomputes exactly what the full run computed for them, and is
// refused before the first run or with an index past the list.
TEST(Executor, ReplayRecomputesTheChosenLaunches) {
  Graph g;
  Tensor x = g.input("x", {37});
  Tensor y = exp(x);
  Tensor z = y * 3.0;
  StateStore store(runtime());
  Executable exe(runtime(), g, store, {{y, z}});
  std::vector<double> xv(37);
  for (size_t i = 0; i < xv.size(); ++i) xv[i] = 0.05 * static_cast<double>(i) - 0.9;
  exe.set_input(x, xv);
  EXPECT_THROW(exe.replay({0}), GraphError);
  exe.run();
  std::vector<double> y0 = exe.read(y), z0 = exe.read(z);
  ASSERT_GE(exe.launches().size(), 2u);
  std::vector<size_t> all(exe.launches().size());
  for (size_t i = 0; i < all.size(); ++i) all[i] = i;
  exe.set_input(x, std::vector<double>(37, 0.0));
  exe.replay(all);
  std::vector<double> y1 = exe.read(y), z1 = exe.read(z);
  for (size_t i = 0; i < y1.size(); ++i) {
    EXPECT_NEAR(y1[i], 1.0, 1e-6) << i;  // recomputed from the new input
    EXPECT_NEAR(z1[i], 3.0, 1e-6) << i;
  }
  EXPECT_NE(y0, y1);
  EXPECT_THROW(exe.replay({all.size()}), GraphError);
}

// The read slack kernels may rely on (kReadSlackBytes): before and after
// every input, parameter and intermediate there are that many bytes of its
// allocation.
TEST(Executor, EveryBufferHasReadSlackAroundIt) {
  Graph g;
  Tensor x = g.input("x", {5, 7});
  Tensor p = g.param("p", {7}, Init::constant(0.5));
  Tensor k = g.constant("k", {7}, std::vector<double>(7, 2.0));
  Tensor y = exp(x) * p;
  Tensor z = log(y + 3.0) * k;
  StateStore store(runtime());
  Executable exe(runtime(), g, store, {{y, z}});
  for (Tensor t : {x, p, k, y, z}) {
    SCOPED_TRACE(t.name());
    cl_mem m = exe.buffer(t), parent = nullptr;
    size_t size = 0, offset = 0;
    ASSERT_EQ(clGetMemObjectInfo(m, CL_MEM_ASSOCIATED_MEMOBJECT, sizeof(parent), &parent, nullptr), CL_SUCCESS);
    ASSERT_NE(parent, nullptr) << "a view into a larger allocation";
    ASSERT_EQ(clGetMemObjectInfo(m, CL_MEM_OFFSET, sizeof(offset), &offset, nullptr), CL_SUCCESS);
    m = parent;
    ASSERT_EQ(clGetMemObjectInfo(m, CL_MEM_SIZE, sizeof(size), &size, nullptr), CL_SUCCESS);
    EXPECT_GE(offset, kReadSlackBytes);
    EXPECT_GE(size, offset + t.info().bytes() + kReadSlackBytes);
  }
}

TEST(StateStore, SharedBetweenExecutables) {
  Graph train, eval;
  Tensor p = train.param("w", {3}, Init::constant(1.0));
  Tensor loss = sum(p * p);
  auto gr = backward(loss);
  Optimizer opt({"sgd", 0.1, 0.9, 0.999, 1e-8, 0.0, 0.0});
  opt.build(train, gr);
  Tensor pe = eval.param("w", {3}, Init::constant(123.0));  // the store's value wins
  Tensor out = pe * 2.0;
  StateStore store(runtime());
  Executable step(runtime(), train, store, {{loss}});
  Executable infer(runtime(), eval, store, {{out}});
  opt.prepare_step(store, 1, 0.1);
  step.run();
  infer.run();
  for (double v : infer.read(out)) EXPECT_NEAR(v, 2 * (1.0 - 0.1 * 2.0), 1e-6);
  Graph bad;
  Tensor wrong = bad.param("w", {4}, Init::zeros());
  Tensor o = wrong * 1.0;
  EXPECT_THROW(Executable(runtime(), bad, store, {{o}}), GraphError);
}

// A parameter group's own learning rate reaches only its parameters: at 0
// they stay put while the others move; a rate for no group is refused.
TEST(Optimizer, AGroupTakesItsOwnLearningRate) {
  Graph g;
  Tensor held = g.param("held.w", {5}, Init::constant(1.0));
  Tensor moved = g.param("moved.w", {5}, Init::constant(1.0));
  Tensor loss = sum(held * held) + sum(moved * moved);
  auto gr = backward(loss);
  OptimizerConfig cfg{"adam", 0.1};
  cfg.groups.push_back({"still", {"held."}});
  Optimizer opt(cfg);
  opt.build(g, gr);
  StateStore store(runtime());
  Executable step(runtime(), g, store, {{loss}});
  for (int64_t s = 1; s <= 3; ++s) {
    opt.prepare_step(store, s, 0.1, {{"still", 0.0}});
    step.run();
  }
  for (double v : store.read("held.w")) EXPECT_EQ(v, 1.0);
  for (double v : store.read("moved.w")) EXPECT_NEAR(v, 1.0 - 3 * 0.1, 5e-3);  // Adam: about lr a step
  opt.prepare_step(store, 4, 0.1, {{"still", 0.1}});
  step.run();
  for (double v : store.read("held.w")) EXPECT_NEAR(v, 0.9, 1e-3);
  EXPECT_THROW(opt.prepare_step(store, 5, 0.1, {{"elsewhere", 0.0}}), GraphError);
  cfg.groups.push_back({"", {"x."}});
  EXPECT_THROW(Optimizer{cfg}, GraphError);
}

// An inference executable packs a parameter's convolution weights once and
// keeps them while nothing changes the store; a write into the store, or a
// training step updating the parameter, has the next run pack them again.
// Without reuse_param_derived every run packs them.
TEST(Executor, PackedWeightsAreKeptUntilTheStoreChanges) {
  Graph eval, train;
  Tensor x = eval.input("x", {1, 3, 6, 7});
  Tensor w = eval.param("w", {40, 3, 3, 3}, Init::uniform(-0.5, 0.5, 3));
  Tensor y = conv2d(x, w, {}, 1, 1);
  Tensor xt = train.input("x", {1, 3, 6, 7});
  Tensor wt = train.param("w", {40, 3, 3, 3}, Init::uniform(-0.5, 0.5, 3));
  Tensor loss = sum(conv2d(xt, wt, {}, 1, 1));
  Optimizer opt({"sgd", 0.1, 0.0, 0.999, 1e-8, 0.0, 0.0});
  opt.build(train, backward(loss));
  StateStore store(runtime());
  CompileOptions keep{{y}};
  keep.gradients = false;
  keep.reuse_param_derived = true;
  Executable infer(runtime(), eval, store, keep), fresh(runtime(), eval, store, {{y}, true, false});
  Executable step(runtime(), train, store, {{loss}});
  long derived = 0;
  for (const auto& l : infer.launches()) derived += l.param_derived;
  ASSERT_GT(derived, 0) << "the weight packing is marked";
  std::vector<double> xv(3 * 6 * 7);
  for (size_t i = 0; i < xv.size(); ++i) xv[i] = std::sin(0.7 * static_cast<double>(i));
  infer.set_input(x, xv);
  fresh.set_input(x, xv);
  step.set_input(xt, xv);
  auto expect_current = [&](long skipped, const char* after) {
    infer.run();
    fresh.run();
    EXPECT_EQ(infer.read(y), fresh.read(y)) << after;
    EXPECT_EQ(infer.derived_launches_skipped(), skipped) << after;
  };
  expect_current(0, "the first run");
  const std::vector<double> first = fresh.read(y);
  expect_current(derived, "a second run");
  expect_current(2 * derived, "a third run");
  std::vector<double> wv = store.read("w");
  for (double& v : wv) v = -v;
  store.write("w", wv);
  expect_current(2 * derived, "a write into the store");
  EXPECT_NE(infer.read(y), first);
  expect_current(3 * derived, "the run after");
  opt.prepare_step(store, 1, 0.1);
  step.run();
  expect_current(3 * derived, "a training step");
  step.run();
  infer.run();
  expect_current(4 * derived, "two runs after a training step");
  EXPECT_EQ(fresh.derived_launches_skipped(), 0);
}


// The executor draws the initial values of new parameters on several
// threads and fills zero-initialised ones on the device: every kind of
// Init must still land exactly as Init::materialise gives it, in float
// and double tensors of odd sizes, with the read slack after each zeroed.
TEST(StateStore, InitialValuesMatchTheirInitWhateverDrawsThem) {
  for (DType t : {DType::F32, DType::F64}) {
    Graph g(t);
    std::vector<std::pair<Tensor, Init>> params;
    for (int i = 0; i < 9; ++i) {
      int64_t n = 37 + 101 * i;
      Init init = i % 5 == 0   ? Init::normal(0.1, 0.7, 11 + i)
                  : i % 5 == 1 ? Init::uniform(-2, 3, 5 + i)
                  : i % 5 == 2 ? Init::zeros()
                  : i % 5 == 3 ? Init::constant(0.25 * i)
                               : Init::values(Init::uniform(-1, 1, 99 + i).materialise(n));
      params.emplace_back(g.param("p" + std::to_string(i), {n}, init), init);
    }
    Tensor loss = sum(params[0].first * 1.0);
    for (size_t i = 1; i < params.size(); ++i) loss = loss + sum(params[i].first * 1.0);
    StateStore store(runtime());
    Executable exe(runtime(), g, store, {{loss}});
    for (const auto& [p, init] : params) {
      std::vector<double> want = init.materialise(p.numel()), got = store.read(p.name());
      ASSERT_EQ(got.size(), want.size());
      for (size_t i = 0; i < want.size(); ++i) {
        double expect = t == DType::F32 ? static_cast<double>(static_cast<float>(want[i])) : want[i];
        ASSERT_EQ(got[i], expect) << p.name() << " element " << i << " " << dtype_name(t);
      }
    }
  }
  // A draw that fails on a helper thread is reported, not a crash.
  Graph bad;
  std::vector<Tensor> ps;
  for (int i = 0; i < 4; ++i) ps.push_back(bad.param("q" + std::to_string(i), {5}, Init::uniform(0, 1, i)));
  ps.push_back(bad.param("wrong", {5}, Init::values({1, 2, 3})));
  Tensor loss = sum(ps[0] * 1.0);
  for (size_t i = 1; i < ps.size(); ++i) loss = loss + sum(ps[i] * 1.0);
  StateStore store(runtime());
  try {
    Executable exe(runtime(), bad, store, {{loss}});
    FAIL() << "a parameter with 3 initial values for 5 elements was accepted";
  } catch (const GraphError& e) {
    EXPECT_NE(std::string(e.what()).find("3 values for a tensor of 5"), std::string::npos) << e.what();
  }
}
// torch.optim.Adam and SGD(momentum), written out in plain C++. 600
// parameters: three work-groups of 256, also folded into three rows of one
// (launch_flat's fold, exercised here on a small size).
TEST(Optimizer, AdamAndSgdMatchTheirReferences) {
  CLG_REQUIRE_FP64();
  const size_t n = 600, default_width = flat_launch_width();
  for (size_t width : {default_width, size_t{1}})
  for (std::string kind : {"adam", "sgd"}) {
    ScopedFlatLaunchWidth folded(width);
    Graph g(DType::F64);
    Tensor x = g.input("x", {static_cast<int64_t>(n)});
    Tensor p = g.param("p", {static_cast<int64_t>(n)}, Init::uniform(-1, 1, 3));
    Tensor loss = sum(square(p - x) * p);
    auto gr = backward(loss);
    OptimizerConfig cfg;
    cfg.kind = kind;
    cfg.lr = 0.05;
    cfg.weight_decay = 0.01;
    Optimizer opt(cfg);
    opt.build(g, gr);
    StateStore store(runtime());
    Executable step(runtime(), g, store, {{loss}});
    std::vector<double> pv = Init::uniform(-1, 1, 3).materialise(n), xv = random_values(n, -1, 1, 8);
    std::vector<double> m(n, 0), v(n, 0);
    step.set_input(x, xv);
    for (int t = 1; t <= 5; ++t) {
      opt.prepare_step(store, t, cfg.lr);
      step.run();
      for (size_t i = 0; i < n; ++i) {
        double d = pv[i] - xv[i];
        double grad = 2 * d * pv[i] + d * d + cfg.weight_decay * pv[i];
        if (kind == "adam") {
          m[i] = cfg.beta1 * m[i] + (1 - cfg.beta1) * grad;
          v[i] = cfg.beta2 * v[i] + (1 - cfg.beta2) * grad * grad;
          double bc1 = 1 - std::pow(cfg.beta1, t), bc2 = 1 - std::pow(cfg.beta2, t);
          pv[i] -= cfg.lr / bc1 * m[i] / (std::sqrt(v[i]) / std::sqrt(bc2) + cfg.eps);
        } else {
          m[i] = cfg.momentum * m[i] + grad;
          pv[i] -= cfg.lr * m[i];
        }
      }
      auto got = store.read("p");
      for (size_t i = 0; i < n; ++i)
        ASSERT_NEAR(got[i], pv[i], 1e-12) << kind << " step " << t << " element " << i << " launch width " << width;
    }
  }
  EXPECT_THROW(Optimizer({"adagrad"}), GraphError);
}

// The host's arguments are checked against the kernel's parameter list
// before they are bound: copy_block (kernels/shape.cl) takes seven ints and
// two buffers. Every launch of every test goes through the same check: the
// count always, the kinds and sizes where the driver keeps argument
// information (here asked for with -cl-kernel-arg-info).
TEST(KernelSignature, MismatchesNameTheKernelAndTheArgument) {
  cl_kernel k = runtime().create_kernel("shape", "copy_block", runtime().dtype_options(false) + " -cl-kernel-arg-info");
  DeviceBuffer a = runtime().alloc(64, "a"), b = runtime().alloc(64, "b");
  std::vector<KernelArg> args;
  for (int i = 0; i < 7; ++i) args.push_back(KernelArg::i32(1));
  args.push_back(KernelArg::buffer(a->mem));
  args.push_back(KernelArg::buffer(b->mem));
  EXPECT_NO_THROW(check_kernel_signature(k, args, "copy_block"));
  auto message = [&](std::vector<KernelArg> wrong) {
    try {
      check_kernel_signature(k, wrong, "copy_block");
    } catch (const GraphError& e) {
      return std::string(e.what());
    }
    return std::string("no error");
  };
  std::vector<KernelArg> short_list(args.begin(), args.end() - 1);
  EXPECT_NE(message(short_list).find("kernel copy_block takes 9 arguments, the host passes 8"), std::string::npos)
      << message(short_list);
  std::vector<KernelArg> value_for_buffer = args;
  value_for_buffer[7] = KernelArg::i32(0);
  std::string m = message(value_for_buffer);
  EXPECT_NE(m.find("argument 7"), std::string::npos) << m;
  EXPECT_NE(m.find("is a buffer"), std::string::npos) << m;
  std::vector<KernelArg> buffer_for_value = args;
  buffer_for_value[0] = KernelArg::buffer(a->mem);
  m = message(buffer_for_value);
  EXPECT_NE(m.find("argument 0 'outer'"), std::string::npos) << m;
  std::vector<KernelArg> wide_int = args;
  wide_int[1] = KernelArg::of(int64_t{1});
  m = message(wide_int);
  EXPECT_NE(m.find("is int (4 bytes), the host passes 8 bytes"), std::string::npos) << m;
  clReleaseKernel(k);
}

}  // namespace
}  // namespace clg::test
