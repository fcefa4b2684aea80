#include "graph/plan.h"

#include <algorithm>
#include <numeric>

#include "graph/op.h"

namespace clg {

std::vector<int> schedule_nodes(const Graph& g, const std::vector<int>& outputs, bool gradients) {
  std::vector<char> needed_tensor(g.num_tensors(), 0), needed_node(g.num_nodes(), 0);
  for (int t : outputs) needed_tensor.at(static_cast<size_t>(t)) = 1;
  if (gradients)
    for (const auto& t : g.tensors())
      if (t.grad_of >= 0) needed_tensor[static_cast<size_t>(t.id)] = 1;
  for (const auto& n : g.nodes())
    if (!n.mutates.empty()) needed_node[static_cast<size_t>(n.id)] = 1;
  // Creation order is topological, so one backward sweep finds every
  // ancestor of the outputs and of the state updates.
  for (int i = static_cast<int>(g.num_nodes()) - 1; i >= 0; --i) {
    const Node& n = g.node(i);
    bool need = needed_node[static_cast<size_t>(i)] != 0;
    for (int o : n.outputs) need = need || needed_tensor[static_cast<size_t>(o)];
    if (!need) continue;
    needed_node[static_cast<size_t>(i)] = 1;
    for (int in : n.inputs) needed_tensor[static_cast<size_t>(in)] = 1;
  }
  std::vector<int> order;
  for (size_t i = 0; i < g.num_nodes(); ++i)
    if (needed_node[i]) order.push_back(static_cast<int>(i));
  return order;
}

namespace {

struct Lifetime {
  int tensor;
  size_t bytes;
  int first, last;  // schedule steps
};

// Views share the memory of their root, which then lives as long as any view.
void find_alias_roots(const Graph& g, const std::vector<int>& schedule, MemoryPlan& plan) {
  plan.alias_root.resize(g.num_tensors());
  std::iota(plan.alias_root.begin(), plan.alias_root.end(), 0);
  for (int nid : schedule) {
    const Node& n = g.node(nid);
    int a = n.def->alias_input();
    if (a >= 0)
      plan.alias_root[static_cast<size_t>(n.outputs[0])] =
          plan.alias_root[static_cast<size_t>(n.inputs[static_cast<size_t>(a)])];
  }
}

// Parameter gradients go to their own contiguous arena, in parameter order.
void place_parameter_gradients(const Graph& g, const std::vector<int>& schedule, MemoryPlan& plan) {
  std::vector<std::pair<int, int>> grads;  // (param id, grad tensor id)
  for (int nid : schedule)
    for (int o : g.node(nid).outputs)
      if (g.tensor(o).grad_of >= 0 && plan.alias_root[static_cast<size_t>(o)] == o)
        grads.emplace_back(g.tensor(o).grad_of, o);
  std::sort(grads.begin(), grads.end());
  if (!grads.empty()) plan.grad_bytes = plan.guard_bytes;
  for (auto [p, t] : grads) {
    plan.grad_offset[static_cast<size_t>(t)] = static_cast<int64_t>(plan.grad_bytes);
    plan.grad_bytes += plan.aligned(g.tensor(t).bytes()) + plan.guard_bytes;
  }
}

// The lifetimes, in schedule steps, of the intermediates the arena holds
// (alias roots outside the gradient arena); outputs live to the end.
std::vector<Lifetime> lifetimes(const Graph& g, const std::vector<int>& schedule, const std::vector<int>& outputs,
                                MemoryPlan& plan) {
  const size_t nt = g.num_tensors();
  const int end = static_cast<int>(schedule.size());
  std::vector<int> first(nt, -1), last(nt, -1);
  for (int step = 0; step < end; ++step) {
    const Node& n = g.node(schedule[static_cast<size_t>(step)]);
    for (int o : n.outputs) {
      int r = plan.alias_root[static_cast<size_t>(o)];
      if (first[static_cast<size_t>(r)] < 0) first[static_cast<size_t>(r)] = step;
      last[static_cast<size_t>(r)] = std::max(last[static_cast<size_t>(r)], step);
    }
    for (int in : n.inputs) {
      int r = plan.alias_root[static_cast<size_t>(in)];
      last[static_cast<size_t>(r)] = std::max(last[static_cast<size_t>(r)], step);
    }
  }
  for (int o : outputs) last[static_cast<size_t>(plan.alias_root[static_cast<size_t>(o)])] = end;
  std::vector<Lifetime> items;
  for (size_t t = 0; t < nt; ++t) {
    const auto& info = g.tensor(static_cast<int>(t));
    if (info.kind != TensorKind::Intermediate || plan.alias_root[t] != static_cast<int>(t)) continue;
    if (first[t] < 0 || plan.grad_offset[t] >= 0) continue;
    items.push_back({static_cast<int>(t), plan.aligned(info.bytes()), first[t], std::max(first[t], last[t])});
    plan.naive_bytes += plan.aligned(info.bytes());
  }
  return items;
}

// Greedy by size: each tensor takes the lowest offset that does not overlap
// any already placed tensor whose lifetime intersects its own.
void place_reusing(const std::vector<Lifetime>& items, MemoryPlan& plan) {
  std::vector<size_t> order(items.size());
  std::iota(order.begin(), order.end(), 0);
  std::stable_sort(order.begin(), order.end(), [&](size_t a, size_t b) { return items[a].bytes > items[b].bytes; });
  std::vector<size_t> placed;
  std::vector<std::pair<size_t, size_t>> busy;
  for (size_t idx : order) {
    const Lifetime& it = items[idx];
    busy.clear();
    for (size_t p : placed) {
      const Lifetime& o = items[p];
      if (o.first <= it.last && it.first <= o.last) {
        size_t off = static_cast<size_t>(plan.arena_offset[static_cast<size_t>(o.tensor)]);
        busy.emplace_back(off, off + o.bytes);
      }
    }
    std::sort(busy.begin(), busy.end());
    size_t off = 0;
    for (auto [lo, hi] : busy) {
      if (off + it.bytes <= lo) break;
      off = std::max(off, hi);
    }
    plan.arena_offset[static_cast<size_t>(it.tensor)] = static_cast<int64_t>(off);
    plan.arena_bytes = std::max(plan.arena_bytes, off + it.bytes);
    placed.push_back(idx);
  }
}

}  // namespace

MemoryPlan plan_memory(const Graph& g, const std::vector<int>& schedule, const std::vector<int>& outputs,
                       size_t alignment, bool reuse, size_t guard) {
  MemoryPlan plan;
  size_t nt = g.num_tensors();
  plan.arena_offset.assign(nt, -1);
  plan.grad_offset.assign(nt, -1);
  plan.alignment = alignment;
  plan.guard_bytes = guard ? plan.aligned(guard) : 0;
  reuse = reuse && !guard;
  find_alias_roots(g, schedule, plan);
  place_parameter_gradients(g, schedule, plan);
  std::vector<Lifetime> items = lifetimes(g, schedule, outputs, plan);
  plan.planned_tensors = static_cast<int>(items.size());
  if (reuse) {
    place_reusing(items, plan);
    return plan;
  }
  size_t off = items.empty() ? 0 : plan.guard_bytes;
  for (auto& it : items) {
    plan.arena_offset[static_cast<size_t>(it.tensor)] = static_cast<int64_t>(off);
    off += it.bytes + plan.guard_bytes;
  }
  plan.arena_bytes = off;
  return plan;
}

}  // namespace clg
