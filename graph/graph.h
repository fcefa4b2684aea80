#pragma once
// The graph IR: tensors (shape, dtype, kind) and nodes (op applications).
// Nodes are appended in creation order, which is always a topological order,
// and later passes (autodiff, schedule, planner) rely on that.
#include <cstdint>
#include <deque>
#include <map>
#include <stdexcept>
#include <string>
#include <variant>
#include <vector>

namespace clg {

enum class DType { F32, F64 };
size_t dtype_size(DType t);
const char* dtype_name(DType t);

using Shape = std::vector<int64_t>;
int64_t numel(const Shape& s);
std::string shape_str(const Shape& s);

// Raised when a graph is built wrongly: names the op, its label and shapes.
class GraphError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

enum class TensorKind {
  Input,         // written by the host before a run
  Param,         // trainable, persistent across runs, owned by a StateStore
  State,         // persistent, not trainable (running statistics, optimizer moments)
  Const,         // uploaded once at compile time
  Intermediate,  // produced by a node; its memory is planned
};
const char* tensor_kind_name(TensorKind k);

// How a persistent tensor is initialised. All random draws are deterministic
// functions of the seed.
struct Init {
  enum Kind { Zeros, Constant, Uniform, Normal, Data } kind = Zeros;
  double a = 0, b = 0;  // Constant: a; Uniform: [a, b); Normal: mean a, std b
  uint64_t seed = 0;
  std::vector<double> data;  // Data
  static Init zeros() { return {}; }
  static Init constant(double v) { return {Constant, v, 0, 0, {}}; }
  static Init uniform(double lo, double hi, uint64_t seed) { return {Uniform, lo, hi, seed, {}}; }
  static Init normal(double mean, double std, uint64_t seed) { return {Normal, mean, std, seed, {}}; }
  static Init values(std::vector<double> v) { return {Data, 0, 0, 0, std::move(v)}; }
  std::vector<double> materialise(int64_t n) const;
};

using AttrValue = std::variant<int64_t, double, std::string, std::vector<int64_t>, std::vector<double>>;

class Attrs {
 public:
  Attrs() = default;
  Attrs(std::initializer_list<std::pair<const std::string, AttrValue>> init) : values_(init) {}
  bool has(const std::string& k) const { return values_.count(k) != 0; }
  int64_t i(const std::string& k) const;
  int64_t i(const std::string& k, int64_t dflt) const { return has(k) ? i(k) : dflt; }
  double f(const std::string& k) const;
  double f(const std::string& k, double dflt) const { return has(k) ? f(k) : dflt; }
  const std::string& s(const std::string& k) const;
  const std::vector<int64_t>& ints(const std::string& k) const;
  const std::vector<double>& floats(const std::string& k) const;
  void set(const std::string& k, AttrValue v) { values_[k] = std::move(v); }
  const std::map<std::string, AttrValue>& all() const { return values_; }
  std::string to_string() const;

 private:
  std::map<std::string, AttrValue> values_;
};

struct TensorInfo {
  int id = -1;
  Shape shape;
  DType dtype = DType::F32;
  std::string name;
  TensorKind kind = TensorKind::Intermediate;
  int producer = -1;      // node id, -1 for inputs, params, state and consts
  int output_index = 0;
  bool requires_grad = false;
  bool is_grad = false;   // created by autodiff
  int grad_of = -1;       // the parameter whose gradient this is, once bound
  Init init;              // Param, State, Const
  size_t bytes() const { return static_cast<size_t>(numel(shape)) * dtype_size(dtype); }
};

class OpDef;

struct Node {
  int id = -1;
  std::string op;
  std::string label;  // scope path plus op name, unique in the graph
  std::vector<int> inputs;
  std::vector<int> outputs;
  std::vector<int> mutates;  // persistent tensors this node updates in place
  Attrs attrs;
  bool is_grad = false;
  const OpDef* def = nullptr;
};

class Graph;

// A light handle to a tensor of a graph; the maths functions in graph/ops.h
// take and return these.
class Tensor {
 public:
  Tensor() = default;
  Tensor(Graph* g, int id) : g_(g), id_(id) {}
  bool valid() const { return g_ != nullptr && id_ >= 0; }
  explicit operator bool() const { return valid(); }
  int id() const { return id_; }
  Graph& graph() const;
  const TensorInfo& info() const;
  Shape shape() const { return info().shape; }
  int64_t dim(int i) const;  // negative counts from the end
  int rank() const { return static_cast<int>(shape().size()); }
  int64_t numel() const { return clg::numel(shape()); }
  DType dtype() const { return info().dtype; }
  std::string name() const { return info().name; }
  bool operator==(const Tensor& o) const { return g_ == o.g_ && id_ == o.id_; }

 private:
  Graph* g_ = nullptr;
  int id_ = -1;
};

// Choices that trade memory for speed, read by ops as they build gradients.
struct GraphOptions {
  // Ops may keep an intermediate result of their forward pass for their
  // gradient instead of computing it again: conv2d keeps its gathered
  // (padded, phase-split) input for the weight gradient, which then skips
  // its own gather. Faster training steps (a 64x80 stride-2 layer's weight
  // gradient 5.9 -> 4.7 ms), and more activation memory (MonoIndoor++ at
  // 256x320: 525 -> 704 MiB per image).
  bool keep_intermediates = true;
  // Training batch norm takes its statistics over the batches of every
  // process of a data-parallel job (graph/collective.h), as PyTorch's
  // SyncBatchNorm: the forward pass sums the batch means and variances,
  // the backward pass the two per-channel sums of its input gradient.
  bool sync_batch_norm = false;
};

class Graph {
 public:
  explicit Graph(DType default_dtype = DType::F32) : default_dtype_(default_dtype) {}
  Graph(const Graph&) = delete;
  Graph& operator=(const Graph&) = delete;

  DType default_dtype() const { return default_dtype_; }
  // Set before backward() builds the gradients.
  GraphOptions& options() { return options_; }
  const GraphOptions& options() const { return options_; }

  Tensor input(const std::string& name, const Shape& shape);
  Tensor input(const std::string& name, const Shape& shape, DType dtype);
  Tensor param(const std::string& name, const Shape& shape, const Init& init, bool trainable = true);
  Tensor state(const std::string& name, const Shape& shape, const Init& init);
  Tensor constant(const std::string& name, const Shape& shape, std::vector<double> values);

  // Applies a registered op; infers the output shapes (throwing GraphError
  // with the op, label and input shapes when they do not fit).
  std::vector<Tensor> apply(const std::string& op, const std::vector<Tensor>& inputs, const Attrs& attrs = {},
                            const std::vector<Tensor>& mutates = {});
  Tensor apply1(const std::string& op, const std::vector<Tensor>& inputs, const Attrs& attrs = {});

  const TensorInfo& tensor(int id) const { return tensors_.at(static_cast<size_t>(id)); }
  TensorInfo& tensor_mut(int id) { return tensors_.at(static_cast<size_t>(id)); }
  const Node& node(int id) const { return nodes_.at(static_cast<size_t>(id)); }
  size_t num_tensors() const { return tensors_.size(); }
  size_t num_nodes() const { return nodes_.size(); }
  // Deques: references stay valid while gradient nodes are appended.
  const std::deque<Node>& nodes() const { return nodes_; }
  const std::deque<TensorInfo>& tensors() const { return tensors_; }
  std::vector<Tensor> params(bool trainable_only = true) const;
  Tensor find(const std::string& name) const;  // by tensor name; invalid if absent

  // Names nodes and tensors below a scope ("encoder/layer1/...").
  class Scope {
   public:
    Scope(Graph& g, const std::string& name);
    ~Scope();
    Scope(const Scope&) = delete;
    Scope& operator=(const Scope&) = delete;

   private:
    Graph& g_;
  };
  std::string scope_prefix() const;

  // While set, created nodes and tensors are marked as gradient nodes.
  void set_building_gradient(bool on) { building_grad_ = on; }
  bool building_gradient() const { return building_grad_; }

 private:
  int add_tensor(TensorInfo t);
  DType default_dtype_;
  GraphOptions options_;
  std::deque<TensorInfo> tensors_;
  std::deque<Node> nodes_;
  std::vector<std::string> scopes_;
  std::map<std::string, int> label_counts_;
  std::map<std::string, int> names_;
  bool building_grad_ = false;
};

}  // namespace clg
