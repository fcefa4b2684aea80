#include "graph/dump.h"

#include <map>
#include <set>
#include <sstream>

#include "graph/op.h"

namespace clg {
namespace {

std::string escape(const std::string& s) {
  std::string o;
  for (char c : s) {
    if (c == '"' || c == '\\') o += '\\';
    o += c;
  }
  return o;
}

std::string top_scope(const std::string& label) {
  auto p = label.find('/');
  return p == std::string::npos ? "" : label.substr(0, p);
}

std::string human_bytes(double b) {
  char buf[32];
  if (b >= 1 << 20)
    std::snprintf(buf, sizeof buf, "%.1f MiB", b / (1 << 20));
  else if (b >= 1 << 10)
    std::snprintf(buf, sizeof buf, "%.1f KiB", b / (1 << 10));
  else
    std::snprintf(buf, sizeof buf, "%.0f B", b);
  return buf;
}

std::string human_flops(double f) {
  char buf[32];
  if (f >= 1e9)
    std::snprintf(buf, sizeof buf, "%.2f GFLOP", f * 1e-9);
  else if (f >= 1e6)
    std::snprintf(buf, sizeof buf, "%.2f MFLOP", f * 1e-6);
  else
    std::snprintf(buf, sizeof buf, "%.0f FLOP", f);
  return buf;
}

}  // namespace

std::vector<int> dump_nodes(const Graph& g, const DumpOptions& opts) {
  std::vector<int> out;
  for (const auto& n : g.nodes())
    if (opts.include_gradients || !n.is_grad) out.push_back(n.id);
  return out;
}

namespace {

const char* leaf_style(TensorKind kind) {
  switch (kind) {
    case TensorKind::Input: return "shape=parallelogram, style=filled, fillcolor=\"#cfe8ff\"";
    case TensorKind::Param: return "shape=ellipse, style=filled, fillcolor=\"#ffe9a8\"";
    case TensorKind::State: return "shape=ellipse, style=\"filled,dashed\", fillcolor=\"#eeeeee\"";
    case TensorKind::Const: return "shape=note, style=filled, fillcolor=\"#f4f4f4\"";
    default: return "shape=ellipse, style=filled, fillcolor=\"#e0e0e0\"";
  }
}

// Leaf tensors (inputs, params, state, consts) used by the shown nodes.
std::set<int> dot_leaves(const Graph& g, const std::vector<int>& nodes) {
  std::set<int> leaves;
  for (int nid : nodes) {
    const Node& n = g.node(nid);
    for (int t : n.inputs)
      if (g.tensor(t).producer < 0) leaves.insert(t);
    for (int t : n.mutates) leaves.insert(t);
  }
  return leaves;
}

// An op's box: gradient ops dashed and red, ops that update state green.
void dot_node(std::ostream& os, const Graph& g, const Node& n, const std::string& indent) {
  double f = n.def->flops(g, n);
  std::string out_shapes;
  for (int o : n.outputs) out_shapes += (out_shapes.empty() ? "" : " ") + shape_str(g.tensor(o).shape);
  os << indent << "n" << n.id << " [shape=box, style=\"" << (n.is_grad ? "filled,dashed" : "filled,rounded")
     << "\", fillcolor=\"" << (n.is_grad ? "#fbd3d3" : (n.mutates.empty() ? "#ffffff" : "#d8f0d0"))
     << "\", label=\"" << escape(n.op) << (n.label == n.op ? "" : "\\n" + escape(n.label))
     << (out_shapes.empty() ? "" : "\\n" + out_shapes) << (f > 0 ? "\\n" + human_flops(f) : "") << "\"];\n";
}

// The ops, in a cluster per top-level scope where asked.
void dot_clusters(std::ostream& os, const Graph& g, const std::vector<int>& nodes, const DumpOptions& opts) {
  std::map<std::string, std::vector<int>> clusters;
  for (int nid : nodes) clusters[opts.cluster_scopes ? top_scope(g.node(nid).label) : ""].push_back(nid);
  for (const auto& [scope, ids] : clusters) {
    std::string indent = "  ";
    if (!scope.empty()) {
      os << "  subgraph \"cluster_" << escape(scope) << "\" {\n    label=\"" << escape(scope)
         << "\"; style=rounded; color=\"#999999\";\n";
      indent = "    ";
    }
    for (int nid : ids) dot_node(os, g, g.node(nid), indent);
    if (!scope.empty()) os << "  }\n";
  }
}

void dot_edges(std::ostream& os, const Graph& g, const std::vector<int>& nodes) {
  std::set<int> shown(nodes.begin(), nodes.end());
  for (int nid : nodes) {
    const Node& n = g.node(nid);
    for (int t : n.inputs) {
      const auto& ti = g.tensor(t);
      if (ti.producer < 0) {
        os << "  t" << t << " -> n" << nid << ";\n";
      } else if (shown.count(ti.producer)) {
        os << "  n" << ti.producer << " -> n" << nid << " [label=\"" << shape_str(ti.shape) << "\""
           << (ti.is_grad ? ", color=\"#c03030\"" : "") << "];\n";
      }
    }
    for (int t : n.mutates) os << "  n" << nid << " -> t" << t << " [style=dashed, color=\"#208020\", label=\"update\"];\n";
  }
}

}  // namespace

std::string to_dot(const Graph& g, const DumpOptions& opts) {
  std::vector<int> nodes = dump_nodes(g, opts);
  std::ostringstream os;
  os << "digraph clgraph {\n"
     << "  rankdir=TB;\n  node [fontname=\"Helvetica\", fontsize=10];\n  edge [fontname=\"Helvetica\", fontsize=8];\n";
  std::set<int> leaves = dot_leaves(g, nodes);
  for (int t : leaves) {
    const auto& ti = g.tensor(t);
    os << "  t" << t << " [" << leaf_style(ti.kind) << ", label=\"" << escape(ti.name) << "\\n" << shape_str(ti.shape)
       << " " << dtype_name(ti.dtype) << "\"];\n";
  }
  double param_bytes = 0, flops = 0;
  for (int t : leaves)
    if (g.tensor(t).kind == TensorKind::Param) param_bytes += static_cast<double>(g.tensor(t).bytes());
  for (int nid : nodes) flops += g.node(nid).def->flops(g, g.node(nid));
  os << "  labelloc=t; label=\"" << nodes.size() << " ops, " << human_flops(flops) << ", parameters "
     << human_bytes(param_bytes) << "\";\n";
  dot_clusters(os, g, nodes, opts);
  dot_edges(os, g, nodes);
  os << "}\n";
  return os.str();
}

nlohmann::json to_json(const Graph& g, const DumpOptions& opts, const MemoryPlan* plan) {
  using nlohmann::json;
  std::vector<int> nodes = dump_nodes(g, opts);
  std::set<int> shown(nodes.begin(), nodes.end());
  json jn = json::array(), jt = json::array(), je = json::array();
  double total_flops = 0, total_bytes = 0;
  std::set<int> used;
  for (int nid : nodes) {
    const Node& n = g.node(nid);
    double f = n.def->flops(g, n), b = n.def->bytes(g, n);
    total_flops += f;
    total_bytes += b;
    json attrs = json::object();
    for (const auto& [k, v] : n.attrs.all()) std::visit([&](const auto& x) { attrs[k] = x; }, v);
    jn.push_back({{"id", n.id},
                  {"op", n.op},
                  {"label", n.label},
                  {"inputs", n.inputs},
                  {"outputs", n.outputs},
                  {"mutates", n.mutates},
                  {"attrs", attrs},
                  {"flops", f},
                  {"bytes", b},
                  {"gradient", n.is_grad}});
    for (int t : n.inputs) {
      used.insert(t);
      int p = g.tensor(t).producer;
      if (p >= 0 && shown.count(p)) je.push_back({{"from", p}, {"to", n.id}, {"tensor", t}});
    }
    for (int t : n.outputs) used.insert(t);
    for (int t : n.mutates) used.insert(t);
  }
  int64_t param_count = 0;
  size_t param_bytes = 0;
  for (int t : used) {
    const auto& ti = g.tensor(t);
    json jb;
    if (plan) {
      size_t id = static_cast<size_t>(t);
      if (ti.kind != TensorKind::Intermediate)
        jb = {{"pool", tensor_kind_name(ti.kind)}};
      else if (plan->alias_root[id] != t)
        jb = {{"pool", "view"}, {"of", plan->alias_root[id]}};
      else if (plan->grad_offset[id] >= 0)
        jb = {{"pool", "gradients"}, {"offset", plan->grad_offset[id]}};
      else if (plan->arena_offset[id] >= 0)
        jb = {{"pool", "activations"}, {"offset", plan->arena_offset[id]}};
    }
    jt.push_back({{"id", t},
                  {"name", ti.name},
                  {"kind", tensor_kind_name(ti.kind)},
                  {"shape", ti.shape},
                  {"dtype", dtype_name(ti.dtype)},
                  {"bytes", ti.bytes()},
                  {"producer", ti.producer},
                  {"gradient", ti.is_grad},
                  {"buffer", jb}});
    if (ti.kind == TensorKind::Param) {
      param_count += numel(ti.shape);
      param_bytes += ti.bytes();
    }
  }
  json totals = {{"nodes", nodes.size()},         {"tensors", used.size()},   {"flops", total_flops},
                 {"bytes", total_bytes},          {"parameters", param_count}, {"parameter_bytes", param_bytes}};
  if (plan) {
    totals["planned_peak_bytes"] = plan->arena_bytes;
    totals["naive_bytes"] = plan->naive_bytes;
    totals["gradient_bytes"] = plan->grad_bytes;
  }
  return {{"format", "clgraph-graph-1"}, {"nodes", jn}, {"tensors", jt}, {"edges", je}, {"totals", totals}};
}

}  // namespace clg
