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
    for (size_t i = 0; i < n.inputs.size(); ++i) {
      if (!n.def->reads_input(n, i)) continue;
      int r = plan.alias_root[static_cast<size_t>(n.inputs[i])];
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

// The largest sum of the bytes live at one step (a sweep over lifetime ends).
size_t peak_live(const std::vector<Lifetime>& items, int steps) {
  std::vector<int64_t> delta(static_cast<size_t>(steps) + 2, 0);
  for (const Lifetime& it : items) {
    delta[static_cast<size_t>(it.first)] += static_cast<int64_t>(it.bytes);
    delta[static_cast<size_t>(it.last) + 1] -= static_cast<int64_t>(it.bytes);
  }
  int64_t live = 0, peak = 0;
  for (int64_t d : delta) peak = std::max(peak, live += d);
  return static_cast<size_t>(peak);
}

// A placed block of the arena: its bytes and the schedule steps it is live.
struct Placed {
  size_t offset, bytes;
  int first, last;
};

// The lowest offset at which `bytes` live over steps [first, last] overlap
// no placed block live at any of those steps.
size_t lowest_free_offset(size_t bytes, int first, int last, const std::vector<Placed>& placed,
                          std::vector<std::pair<size_t, size_t>>& busy) {
  busy.clear();
  for (const Placed& o : placed)
    if (o.first <= last && first <= o.last) busy.emplace_back(o.offset, o.offset + o.bytes);
  std::sort(busy.begin(), busy.end());
  size_t off = 0;
  for (auto [lo, hi] : busy) {
    if (off + bytes <= lo) break;
    off = std::max(off, hi);
  }
  return off;
}

// Greedy by size: each tensor takes the lowest offset that does not overlap
// any already placed tensor whose lifetime intersects its own. Then the
// extras, largest first, in what the tensors leave free.
void place_reusing(const std::vector<Lifetime>& items, const std::vector<ArenaExtra>& extras, MemoryPlan& plan) {
  std::vector<size_t> order(items.size());
  std::iota(order.begin(), order.end(), 0);
  std::stable_sort(order.begin(), order.end(), [&](size_t a, size_t b) { return items[a].bytes > items[b].bytes; });
  std::vector<Placed> placed;
  std::vector<std::pair<size_t, size_t>> busy;
  for (size_t idx : order) {
    const Lifetime& it = items[idx];
    size_t off = lowest_free_offset(it.bytes, it.first, it.last, placed, busy);
    plan.arena_offset[static_cast<size_t>(it.tensor)] = static_cast<int64_t>(off);
    plan.arena_bytes = std::max(plan.arena_bytes, off + it.bytes);
    placed.push_back({off, it.bytes, it.first, it.last});
  }
  order.resize(extras.size());
  std::iota(order.begin(), order.end(), 0);
  std::stable_sort(order.begin(), order.end(), [&](size_t a, size_t b) { return extras[a].bytes > extras[b].bytes; });
  size_t end = plan.arena_bytes;
  for (size_t idx : order) {
    const ArenaExtra& e = extras[idx];
    const size_t bytes = plan.aligned(e.bytes);
    size_t off = lowest_free_offset(bytes, e.first, e.last, placed, busy);
    plan.extra_offset[idx] = static_cast<int64_t>(off);
    end = std::max(end, off + bytes);
    placed.push_back({off, bytes, e.first, e.last});
  }
  plan.extra_bytes = end - plan.arena_bytes;
}

}  // namespace

MemoryPlan plan_memory(const Graph& g, const std::vector<int>& schedule, const std::vector<int>& outputs,
                       size_t alignment, bool reuse, size_t guard, const std::vector<ArenaExtra>& extras) {
  MemoryPlan plan;
  size_t nt = g.num_tensors();
  plan.arena_offset.assign(nt, -1);
  plan.grad_offset.assign(nt, -1);
  plan.extra_offset.assign(extras.size(), -1);
  plan.alignment = alignment;
  plan.guard_bytes = guard ? plan.aligned(guard) : 0;
  reuse = reuse && !guard;
  find_alias_roots(g, schedule, plan);
  place_parameter_gradients(g, schedule, plan);
  std::vector<Lifetime> items = lifetimes(g, schedule, outputs, plan);
  plan.planned_tensors = static_cast<int>(items.size());
  plan.peak_live_bytes = peak_live(items, static_cast<int>(schedule.size()));
  if (reuse) {
    place_reusing(items, extras, plan);
    return plan;
  }
  size_t off = items.empty() ? 0 : plan.guard_bytes;
  for (auto& it : items) {
    plan.arena_offset[static_cast<size_t>(it.tensor)] = static_cast<int64_t>(off);
    off += it.bytes + plan.guard_bytes;
  }
  plan.arena_bytes = off;
  for (size_t i = 0; i < extras.size(); ++i) {
    plan.extra_offset[i] = static_cast<int64_t>(off);
    off += plan.aligned(extras[i].bytes) + plan.guard_bytes;
  }
  plan.extra_bytes = off - plan.arena_bytes;
  return plan;
}

}  // namespace clg
