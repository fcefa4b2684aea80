#include "graph/graph.h"

#include <cmath>
#include <random>
#include <sstream>

#include "graph/op.h"

namespace clg {

size_t dtype_size(DType t) { return t == DType::F64 ? 8 : 4; }
const char* dtype_name(DType t) { return t == DType::F64 ? "f64" : "f32"; }

int64_t numel(const Shape& s) {
  int64_t n = 1;
  for (auto d : s) n *= d;
  return n;
}

std::string shape_str(const Shape& s) {
  std::string out = "[";
  for (size_t i = 0; i < s.size(); ++i) {
    if (i) out += ',';
    out += std::to_string(s[i]);
  }
  out += ']';
  return out;
}

const char* tensor_kind_name(TensorKind k) {
  switch (k) {
    case TensorKind::Input: return "input";
    case TensorKind::Param: return "param";
    case TensorKind::State: return "state";
    case TensorKind::Const: return "const";
    case TensorKind::Intermediate: return "intermediate";
  }
  return "?";
}

std::vector<double> Init::materialise(int64_t n) const {
  std::vector<double> v(static_cast<size_t>(n), 0.0);
  switch (kind) {
    case Zeros: break;
    case Constant: std::fill(v.begin(), v.end(), a); break;
    case Uniform: {
      std::mt19937_64 rng(seed);
      // Drawn from the raw generator so that the sequence is the same with
      // every standard library (distributions are implementation-defined).
      for (auto& x : v) x = a + (b - a) * (static_cast<double>(rng() >> 11) * 0x1.0p-53);
      break;
    }
    case Normal: {
      std::mt19937_64 rng(seed);
      for (size_t i = 0; i < v.size(); i += 2) {
        double u1 = (static_cast<double>(rng() >> 11) + 1.0) * 0x1.0p-53;
        double u2 = static_cast<double>(rng() >> 11) * 0x1.0p-53;
        double r = std::sqrt(-2.0 * std::log(u1));
        v[i] = a + b * r * std::cos(2 * M_PI * u2);
        if (i + 1 < v.size()) v[i + 1] = a + b * r * std::sin(2 * M_PI * u2);
      }
      break;
    }
    case Data:
      if (static_cast<int64_t>(data.size()) != n)
        throw GraphError("initial data has " + std::to_string(data.size()) + " values for a tensor of " +
                         std::to_string(n) + " elements");
      v = data;
      break;
  }
  return v;
}

namespace {
template <typename T>
const T& attr_get(const std::map<std::string, AttrValue>& m, const std::string& k, const char* type) {
  auto it = m.find(k);
  if (it == m.end()) throw GraphError("missing attribute '" + k + "'");
  if (auto* p = std::get_if<T>(&it->second)) return *p;
  throw GraphError("attribute '" + k + "' is not of type " + type);
}
}  // namespace

int64_t Attrs::i(const std::string& k) const { return attr_get<int64_t>(values_, k, "int"); }
double Attrs::f(const std::string& k) const {
  auto it = values_.find(k);
  if (it != values_.end())
    if (auto* p = std::get_if<int64_t>(&it->second)) return static_cast<double>(*p);
  return attr_get<double>(values_, k, "float");
}
const std::string& Attrs::s(const std::string& k) const { return attr_get<std::string>(values_, k, "string"); }
const std::vector<int64_t>& Attrs::ints(const std::string& k) const {
  return attr_get<std::vector<int64_t>>(values_, k, "int list");
}
const std::vector<double>& Attrs::floats(const std::string& k) const {
  return attr_get<std::vector<double>>(values_, k, "float list");
}

std::string Attrs::to_string() const {
  std::ostringstream os;
  bool first = true;
  for (const auto& [k, v] : values_) {
    os << (first ? "" : ", ") << k << "=";
    first = false;
    std::visit(
        [&](const auto& x) {
          using T = std::decay_t<decltype(x)>;
          if constexpr (std::is_same_v<T, std::vector<int64_t>>) {
            os << shape_str(x);
          } else if constexpr (std::is_same_v<T, std::vector<double>>) {
            os << "[";
            for (size_t i = 0; i < x.size(); ++i) os << (i ? "," : "") << x[i];
            os << "]";
          } else {
            os << x;
          }
        },
        v);
  }
  return os.str();
}

Graph& Tensor::graph() const {
  if (!g_) throw GraphError("use of an empty tensor handle");
  return *g_;
}
const TensorInfo& Tensor::info() const { return graph().tensor(id_); }
int64_t Tensor::dim(int i) const {
  int r = rank();
  int j = i < 0 ? i + r : i;
  if (j < 0 || j >= r) throw GraphError("dimension " + std::to_string(i) + " of tensor '" + name() + "' with shape " +
                                        shape_str(shape()));
  return shape()[static_cast<size_t>(j)];
}

Graph::Scope::Scope(Graph& g, const std::string& name) : g_(g) { g_.scopes_.push_back(name); }
Graph::Scope::~Scope() { g_.scopes_.pop_back(); }

std::string Graph::scope_prefix() const {
  std::string p;
  for (const auto& s : scopes_) p += s + "/";
  return p;
}

int Graph::add_tensor(TensorInfo t) {
  for (auto d : t.shape)
    if (d <= 0) throw GraphError("tensor '" + t.name + "' has non-positive dimension in shape " + shape_str(t.shape));
  t.id = static_cast<int>(tensors_.size());
  t.is_grad = building_grad_;
  if (t.kind != TensorKind::Intermediate) {
    if (names_.count(t.name)) throw GraphError("tensor name '" + t.name + "' is used twice in the graph");
    names_[t.name] = t.id;
  }
  tensors_.push_back(std::move(t));
  return tensors_.back().id;
}

Tensor Graph::input(const std::string& name, const Shape& shape) { return input(name, shape, default_dtype_); }

Tensor Graph::input(const std::string& name, const Shape& shape, DType dtype) {
  TensorInfo t;
  t.shape = shape;
  t.dtype = dtype;
  t.name = name;
  t.kind = TensorKind::Input;
  return Tensor(this, add_tensor(std::move(t)));
}

Tensor Graph::param(const std::string& name, const Shape& shape, const Init& init, bool trainable) {
  TensorInfo t;
  t.shape = shape;
  t.dtype = default_dtype_;
  t.name = name;
  t.kind = trainable ? TensorKind::Param : TensorKind::State;
  t.requires_grad = trainable;
  t.init = init;
  return Tensor(this, add_tensor(std::move(t)));
}

Tensor Graph::state(const std::string& name, const Shape& shape, const Init& init) {
  return param(name, shape, init, false);
}

Tensor Graph::constant(const std::string& name, const Shape& shape, std::vector<double> values) {
  TensorInfo t;
  t.shape = shape;
  t.dtype = default_dtype_;
  t.name = name;
  t.kind = TensorKind::Const;
  t.init = Init::values(std::move(values));
  if (static_cast<int64_t>(t.init.data.size()) != numel(shape))
    throw GraphError("constant '" + name + "' of shape " + shape_str(shape) + " was given " +
                     std::to_string(t.init.data.size()) + " values");
  return Tensor(this, add_tensor(std::move(t)));
}

std::vector<Tensor> Graph::apply(const std::string& op, const std::vector<Tensor>& inputs, const Attrs& attrs,
                                 const std::vector<Tensor>& mutates) {
  const OpDef& def = get_op(op);
  Node n;
  n.id = static_cast<int>(nodes_.size());
  n.op = op;
  std::string base = scope_prefix() + op;
  int count = label_counts_[base]++;
  n.label = count ? base + "_" + std::to_string(count) : base;
  n.attrs = attrs;
  n.is_grad = building_grad_;
  n.def = &def;
  for (const auto& t : inputs) {
    if (!t.valid() || &t.graph() != this)
      throw GraphError("op " + op + " (" + n.label + ") was given a tensor from another graph or an empty handle");
    n.inputs.push_back(t.id());
  }
  for (const auto& t : mutates) {
    if (!t.valid() || &t.graph() != this) throw GraphError("op " + op + " (" + n.label + ") mutates an invalid tensor");
    auto k = tensor(t.id()).kind;
    if (k != TensorKind::Param && k != TensorKind::State)
      throw GraphError("op " + op + " (" + n.label + ") may only update params or state in place, not '" +
                       tensor(t.id()).name + "'");
    n.mutates.push_back(t.id());
  }
  InferContext ctx(*this, op, n.label, n.inputs, attrs);
  std::vector<TensorType> outs = def.infer(ctx);
  bool needs_grad = false;
  if (def.differentiable())
    for (int id : n.inputs) needs_grad = needs_grad || tensor(id).requires_grad;
  std::vector<Tensor> result;
  for (size_t i = 0; i < outs.size(); ++i) {
    TensorInfo t;
    t.shape = outs[i].shape;
    t.dtype = outs[i].dtype;
    t.name = n.label;
    if (outs.size() > 1) t.name += ":" + std::to_string(i);
    t.kind = TensorKind::Intermediate;
    t.producer = n.id;
    t.output_index = static_cast<int>(i);
    t.requires_grad = needs_grad;
    for (auto d : t.shape)
      if (d <= 0)
        throw GraphError("op " + op + " (" + n.label + ") would produce output shape " + shape_str(t.shape));
    n.outputs.push_back(add_tensor(std::move(t)));
    result.emplace_back(this, n.outputs.back());
  }
  nodes_.push_back(std::move(n));
  return result;
}

Tensor Graph::apply1(const std::string& op, const std::vector<Tensor>& inputs, const Attrs& attrs) {
  auto outs = apply(op, inputs, attrs);
  if (outs.size() != 1) throw GraphError("op " + op + " has " + std::to_string(outs.size()) + " outputs, not 1");
  return outs[0];
}

std::vector<Tensor> Graph::params(bool trainable_only) const {
  std::vector<Tensor> out;
  for (const auto& t : tensors_)
    if (t.kind == TensorKind::Param || (!trainable_only && t.kind == TensorKind::State))
      out.emplace_back(const_cast<Graph*>(this), t.id);
  return out;
}

Tensor Graph::find(const std::string& name) const {
  auto it = names_.find(name);
  if (it == names_.end()) return {};
  return Tensor(const_cast<Graph*>(this), it->second);
}

}  // namespace clg
