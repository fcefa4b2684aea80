// Graph dumps: DOT is accepted by Graphviz, JSON parses and its totals match
// the graph and the memory plan.
#include <gtest/gtest.h>

#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>

#include "graph/autodiff.h"
#include "graph/dump.h"
#include "graph/executor.h"
#include "graph/op.h"
#include "graph/ops.h"
#include "graph/ops/conv.h"
#include "graph/plan.h"
#include "train/memory_report.h"
#include "train/optimizer.h"
#include "op_test_util.h"

namespace clg {
namespace {

struct Built {
  Graph g;
  Tensor loss;
};

void build(Built& b, bool with_backward) {
  Graph& g = b.g;
  Tensor x = g.input("x", {4, 3, 5, 7});
  Tensor w = g.param("layer.weight", {1, 3, 1, 1}, Init::uniform(-1, 1, 1));
  Tensor bias = g.param("layer.bias", {1, 3, 1, 1}, Init::zeros());
  {
    Graph::Scope s(g, "layer");
    Tensor h = tanh(x * w + bias);
    Graph::Scope l(g, "loss");
    b.loss = mean(square(h));
  }
  if (with_backward) {
    auto gr = backward(b.loss);
    Optimizer opt({"adam", 1e-3});
    opt.build(g, gr);
  }
}

bool have_dot() { return std::system("command -v dot >/dev/null 2>&1") == 0; }

TEST(Dump, DotIsAcceptedByGraphviz) {
  for (bool bwd : {false, true}) {
    Built b;
    build(b, bwd);
    DumpOptions o;
    o.include_gradients = bwd;
    std::string dot = to_dot(b.g, o);
    EXPECT_NE(dot.find("digraph"), std::string::npos);
    EXPECT_NE(dot.find("layer.weight"), std::string::npos);
    EXPECT_NE(dot.find("[4,3,5,7]"), std::string::npos);
    EXPECT_EQ(dot.find("fbd3d3") != std::string::npos, bwd) << "gradient nodes are styled apart";
    EXPECT_NE(dot.find("ffe9a8"), std::string::npos) << "parameter nodes are styled apart";
    if (!have_dot()) GTEST_SKIP() << "graphviz 'dot' is not installed (scripts/setup.sh installs it)";
    auto dir = std::filesystem::temp_directory_path();
    std::string in = (dir / "clgraph_dump_test.dot").string(), out = (dir / "clgraph_dump_test.svg").string();
    std::ofstream(in) << dot;
    int rc = std::system(("dot -Tsvg " + in + " -o " + out + " 2>/dev/null").c_str());
    EXPECT_EQ(rc, 0) << "dot rejected the graph";
    EXPECT_GT(std::filesystem::file_size(out), 500u);
  }
}

TEST(Dump, JsonTotalsMatchTheGraph) {
  Built b;
  build(b, true);
  std::vector<int> outs = {b.loss.id()};
  auto sched = schedule_nodes(b.g, outs);
  auto plan = plan_memory(b.g, sched, outs, 256);
  auto j = nlohmann::json::parse(to_json(b.g, {}, &plan).dump());
  ASSERT_TRUE(j.contains("totals"));
  EXPECT_EQ(j["nodes"].size(), b.g.num_nodes());
  double flops = 0, bytes = 0;
  for (const auto& n : b.g.nodes()) {
    flops += n.def->flops(b.g, n);
    bytes += n.def->bytes(b.g, n);
  }
  EXPECT_DOUBLE_EQ(j["totals"]["flops"].get<double>(), flops);
  EXPECT_DOUBLE_EQ(j["totals"]["bytes"].get<double>(), bytes);
  EXPECT_EQ(j["totals"]["parameters"].get<int64_t>(), 6);
  EXPECT_EQ(j["totals"]["planned_peak_bytes"].get<size_t>(), plan.arena_bytes);
  EXPECT_EQ(j["totals"]["naive_bytes"].get<size_t>(), plan.naive_bytes);
  EXPECT_LE(plan.arena_bytes, plan.naive_bytes);
  EXPECT_GT(j["totals"]["gradient_bytes"].get<size_t>(), 0u);
  int grads = 0, planned = 0;
  for (const auto& t : j["tensors"]) {
    EXPECT_TRUE(t.contains("shape") && t.contains("dtype") && t.contains("buffer"));
    if (t["buffer"].is_object() && t["buffer"].value("pool", "") == "gradients") ++grads;
    if (t["buffer"].is_object() && t["buffer"].value("pool", "") == "activations") ++planned;
  }
  EXPECT_EQ(grads, 2) << "one gradient-arena buffer per parameter";
  EXPECT_EQ(planned, plan.planned_tensors);
  for (const auto& e : j["edges"]) {
    int from = e["from"], to = e["to"];
    EXPECT_LT(from, to) << "edges follow creation (topological) order";
  }
}

TEST(Dump, ForwardOnlyLeavesOutGradients) {
  Built b;
  build(b, true);
  DumpOptions o;
  o.include_gradients = false;
  auto j = to_json(b.g, o);
  for (const auto& n : j["nodes"]) EXPECT_FALSE(n["gradient"].get<bool>());
  EXPECT_LT(j["nodes"].size(), b.g.num_nodes());
}

// The memory breakdown's parts: 6 parameters (24 bytes), Adam's two moments
// of each (48) and its hyperparameters, gradients and activations as
// planned, the input; packed weights and workspace only once compiled.
TEST(Dump, MemoryBreakdownCountsEachPart) {
  Built b;
  build(b, true);
  std::vector<int> outs = {b.loss.id()};
  auto sched = schedule_nodes(b.g, outs, true);
  auto plan = plan_memory(b.g, sched, outs, 256);
  MemoryBreakdown m = memory_breakdown(b.g, plan);
  EXPECT_EQ(m.weights, 6 * 4);
  EXPECT_GE(m.optimizer_state, 2 * 6 * 4);
  EXPECT_LT(m.optimizer_state, 2 * 6 * 4 + 256);
  EXPECT_EQ(m.gradients, static_cast<double>(plan.grad_bytes));
  EXPECT_GT(m.gradients, 0);
  EXPECT_EQ(m.activations, static_cast<double>(plan.arena_bytes));
  EXPECT_EQ(m.inputs, 4 * 3 * 5 * 7 * 4);
  EXPECT_FALSE(m.compiled);
  EXPECT_DOUBLE_EQ(m.total(), m.weights + m.statistics + m.gradients + m.optimizer_state + m.activations + m.inputs);
  auto j = m.to_json();
  EXPECT_FALSE(j.contains("workspace_bytes"));
  EXPECT_EQ(j["weights_bytes"], 24);
  EXPECT_NE(m.to_text().find("optimizer state"), std::string::npos) << m.to_text();
}

// Once compiled, the packed weights (what they add to the arena, and all
// of them) and the workspace join the parts, which still sum to the total.
TEST(Dump, CompiledMemoryBreakdownAddsPackedWeightsAndWorkspace) {
  Graph g;
  Tensor x = g.input("x", {2, 8, 16, 16});
  Tensor w = g.param("w", {8, 8, 3, 3}, Init::uniform(-0.5, 0.5, 2));
  Tensor loss = sum(square(conv2d(tanh(conv2d(x, w, {}, 1, 1)), w, {}, 2, 1)));
  Gradients gr = backward(loss, {w});
  StateStore store(test::runtime());
  Executable exe(test::runtime(), g, store, {{loss, gr[w]}});
  MemoryBreakdown m = memory_breakdown(g, exe.plan(), &exe);
  EXPECT_TRUE(m.compiled);
  EXPECT_EQ(m.packed, static_cast<double>(exe.kept_added_bytes()));
  EXPECT_EQ(m.packed_all, static_cast<double>(exe.kept_bytes()));
  EXPECT_GT(m.packed_all, 0);
  EXPECT_EQ(m.workspace, static_cast<double>(exe.scratch_bytes()));
  EXPECT_DOUBLE_EQ(m.total(), m.weights + m.statistics + m.gradients + m.optimizer_state + m.activations + m.inputs +
                                  m.packed + m.workspace);
  auto j = m.to_json();
  EXPECT_EQ(j["packed_weight_all_bytes"], m.packed_all);
  EXPECT_NE(m.to_text().find("packed weights"), std::string::npos) << m.to_text();
}

}  // namespace
}  // namespace clg
