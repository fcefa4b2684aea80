#pragma once
// The op interface. Each op is defined in one place (graph/ops/<family>.cpp,
// with its kernels in kernels/<family>.cl): shape rule, forward launches,
// gradient (as more graph), FLOP and byte counts. CLG_REGISTER_OP adds it.
#include <CL/cl.h>

#include <cstring>
#include <functional>
#include <map>
#include <set>
#include <memory>
#include <string>
#include <vector>

#include "graph/graph.h"
#include "runtime/buffer_pool.h"

namespace clg {

class Runtime;

struct TensorType {
  Shape shape;
  DType dtype;
};

class InferContext {
 public:
  InferContext(const Graph& g, const std::string& op, const std::string& label, const std::vector<int>& inputs,
               const Attrs& attrs)
      : g_(g), op_(op), label_(label), inputs_(inputs), attrs_(attrs) {}
  size_t num_inputs() const { return inputs_.size(); }
  const Shape& shape(size_t i) const { return g_.tensor(inputs_.at(i)).shape; }
  DType dtype(size_t i) const { return g_.tensor(inputs_.at(i)).dtype; }
  const Attrs& attrs() const { return attrs_; }
  const std::string& op() const { return op_; }
  // Throws a GraphError naming the op, its label and every input shape.
  [[noreturn]] void fail(const std::string& expected) const;
  void expect(bool ok, const std::string& expected) const {
    if (!ok) fail(expected);
  }
  void expect_inputs(size_t n) const;
  void expect_same_dtype() const;

 private:
  const Graph& g_;
  const std::string& op_;
  const std::string& label_;
  const std::vector<int>& inputs_;
  const Attrs& attrs_;
};

// A kernel argument recorded with a launch.
struct KernelArg {
  enum Kind { Mem, Value, Local } kind = Value;
  cl_mem mem = nullptr;
  std::vector<unsigned char> value;
  size_t local_bytes = 0;

  static KernelArg buffer(cl_mem m) { return {Mem, m, {}, 0}; }
  static KernelArg local(size_t bytes) { return {Local, nullptr, {}, bytes}; }
  template <typename T>
  static KernelArg of(const T& v) {
    KernelArg a;
    a.value.resize(sizeof(T));
    std::memcpy(a.value.data(), &v, sizeof(T));
    return a;
  }
  static KernelArg i32(int64_t v);
  // A scalar in the kernel's precision (the OpenCL type `real`).
  static KernelArg real(double v, DType t);
};

// Binds args to k's arguments in order, after check_kernel_signature;
// errors name `what`.
void set_kernel_args(cl_kernel k, const std::vector<KernelArg>& args, const std::string& what);
// The host's arguments against the kernel's parameter list as the driver
// reports it: their count, and where the driver keeps argument information,
// each one's kind (buffer, local memory or value) and a scalar's size. A
// mismatch is a GraphError naming the kernel, the argument and both sides.
void check_kernel_signature(cl_kernel k, const std::vector<KernelArg>& args, const std::string& what);

// The specialised build of a launch's kernel, recorded beside the generic
// build the launch runs until the runtime has compiled this one
// (EmitContext::kernel with generic options; ColdStart::stage_builds).
struct SpecialisedKernel {
  std::string family, kernel, options;
  std::vector<KernelArg> args;
  size_t global[3] = {1, 1, 1};
  std::string name, profile;  // the launch's, once swapped in
};

// Which kernels with a generic build an executable launches (Runtime::
// stage_builds): the collecting pass lists both builds of each, the
// recording pass takes the generic ones where `staged`.
struct KernelStaging {
  bool staged = false;
  std::vector<std::pair<std::string, std::string>> generic, specialised;  // (family, options)
};

// One recorded command. A step is a list of these, recorded once with bound
// arguments and replayed every run.
struct Launch {
  enum Kind { Kernel, Copy, Fill, Host } kind = Kernel;
  std::string name;     // "node label:kernel", for errors
  std::string profile;  // "op:kernel", the row of the profile table
  cl_kernel kernel = nullptr;
  cl_uint dims = 1;
  size_t global[3] = {1, 1, 1};
  size_t local[3] = {0, 0, 0};  // all zero: let the driver choose
  cl_mem src = nullptr, dst = nullptr;
  size_t src_offset = 0, dst_offset = 0, bytes_moved = 0;
  std::function<void(cl_command_queue)> host;  // enqueues work itself (CLBlast)
  double flops = 0;
  double bytes = 0;
  std::shared_ptr<const SpecialisedKernel> specialised;  // to swap in for `kernel`
  // Reads only parameters and state and writes only kept memory (a
  // parameter's packed weights): an executable that updates no persistent
  // tensor leaves it out of a run while the state store is unchanged since
  // its last run (Executable::run).
  bool param_derived = false;
};

// Private device memory of nodes. Nodes run one after another on an
// in-order queue, so every node's scratch starts at offset 0 of one shared
// buffer, sized in the collecting pass to the largest node's need.
struct ScratchArena {
  size_t alignment = 256;
  size_t needed = 0;         // collecting pass: the largest node's total
  cl_mem mem = nullptr;      // recording pass: the shared buffer
  size_t cursor = 0;         // this node's next free byte
  std::vector<cl_mem>* sub_buffers = nullptr;  // released by the owner
  // Memory kept under a key, produced by the first node that asks and read
  // by later ones (weights packed once per step for all the nodes that use
  // them). The collecting pass gives each key an offset in a buffer of its
  // own (kept_bytes in all) and the schedule positions of its first and
  // last user; the executor may move it into the activation arena, which
  // then holds it only between those nodes.
  std::map<std::string, std::pair<size_t, size_t>> kept;  // key -> (offset, bytes)
  std::map<std::string, std::pair<int, int>> kept_span;  // key -> (first, last) position
  int position = 0;                           // collecting pass: the node's position in the schedule
  size_t kept_bytes = 0;
  cl_mem kept_mem = nullptr;                  // recording pass
  size_t kept_base = 0;                       // recording pass: the offset of kept memory in kept_mem
  std::set<std::string> kept_produced;        // keys produced so far in this pass
};

// Every buffer the executor binds to a kernel (activation and gradient
// arenas, inputs, constants, the state store: SlackBuffer, executor.h) has
// at least this many bytes before and after it that may be read, never
// written: kernels whose vector loads run over a flattened image (conv2d
// reading its input in place) need not bound the loads of their first and
// last tiles, whose extra lanes are dropped. (A multiple of every device's
// sub-buffer alignment.)
constexpr size_t kReadSlackBytes = 4096;

class EmitContext {
 public:
  EmitContext(Runtime& rt, const Graph& g, const Node& n, std::function<cl_mem(int)> buffer_of, bool collect_only,
              std::vector<Launch>* out, std::vector<std::pair<std::string, std::string>>* programs,
              ScratchArena* scratch);
  Runtime& runtime() { return rt_; }
  const Graph& graph() const { return g_; }
  const Node& node() const { return n_; }
  const Attrs& attrs() const { return n_.attrs; }
  const TensorInfo& in(size_t i) const { return g_.tensor(n_.inputs.at(i)); }
  const TensorInfo& out(size_t i = 0) const { return g_.tensor(n_.outputs.at(i)); }
  const TensorInfo& mutated(size_t i) const { return g_.tensor(n_.mutates.at(i)); }
  cl_mem in_buf(size_t i) const { return buffer_of_(n_.inputs.at(i)); }
  cl_mem out_buf(size_t i = 0) const { return buffer_of_(n_.outputs.at(i)); }
  cl_mem mutated_buf(size_t i) const { return buffer_of_(n_.mutates.at(i)); }

  // Build options selecting the precision of `real` for this dtype.
  std::string dtype_options(DType t) const;
  // A kernel from kernels/<family>.cl. In the collecting pass this only
  // records the program to prebuild and returns nullptr.
  cl_kernel kernel(const std::string& family, const std::string& name, const std::string& options);
  // The same, for a kernel that also builds without its specialising
  // constants: generic_options must build the same code, taking the same
  // arguments and giving the same results, only slower to run and quicker
  // to compile. A cold start launches that build until the specialised one
  // is compiled (set_staging).
  // generic_name: the generic build's kernel where it is another kernel of
  // the family (one that loops where `name` unrolls, taking the same
  // arguments and summing in the same order).
  cl_kernel kernel(const std::string& family, const std::string& name, const std::string& options,
                   const std::string& generic_options, const std::string& generic_name = "");
  // The executor's staging (both passes); without it kernels with a
  // generic build launch their specialised one.
  void set_staging(KernelStaging* s) { staging_ = s; }
  // Records a kernel launch. `global` is rounded up to a multiple of `local`
  // when local is given; kernels guard their own bounds. generic_global:
  // the global size of a generic build (kernel() with generic options)
  // where it differs from the specialised build's.
  void launch(cl_kernel k, std::vector<size_t> global, std::vector<size_t> local, std::vector<KernelArg> args,
              double flops = -1, double bytes = -1, std::vector<size_t> generic_global = {});
  void copy(cl_mem src, size_t src_offset, cl_mem dst, size_t dst_offset, size_t bytes);
  void fill_zero(cl_mem dst, size_t offset, size_t bytes);
  void host(const std::string& what, std::function<void(cl_command_queue)> fn, double flops = -1, double bytes = -1);
  // Device memory for this node's private use during its own launches
  // (shared with other nodes' scratch, which runs at other times).
  cl_mem scratch(size_t bytes);
  // Memory under `key` that lives for the whole run. *produce is true for
  // the first node of the run that asks (it must write the contents), false
  // for later ones (which read what it wrote). Only for contents that do not
  // change during a run before their last reader.
  cl_mem kept(const std::string& key, size_t bytes, bool* produce);
  // While one lives, the context's launches are Launch::param_derived:
  // they compute kept memory from parameters and state alone.
  class ParamDerived {
   public:
    ParamDerived(EmitContext& c, bool on) : c_(c), was_(c.param_derived_) { c.param_derived_ = was_ || on; }
    ~ParamDerived() { c_.param_derived_ = was_; }
    ParamDerived(const ParamDerived&) = delete;
    ParamDerived& operator=(const ParamDerived&) = delete;

   private:
    EmitContext& c_;
    bool was_;
  };
  bool collecting() const { return collect_only_; }
  // Largest work-group size usable with this kernel on this device.
  size_t max_work_group(cl_kernel k) const;

 private:
  void push(Launch l, double flops, double bytes);
  Runtime& rt_;
  const Graph& g_;
  const Node& n_;
  std::function<cl_mem(int)> buffer_of_;
  bool collect_only_;
  std::vector<Launch>* out_;
  std::vector<std::pair<std::string, std::string>>* programs_;
  ScratchArena* scratch_;
  KernelStaging* staging_ = nullptr;
  bool param_derived_ = false;
  std::map<cl_kernel, SpecialisedKernel> specialised_of_;  // generic kernels made by this context
};

class GradContext {
 public:
  GradContext(Graph& g, const Node& n, std::vector<Tensor> grad_outputs, std::vector<bool> needs)
      : g_(g), n_(n), grad_outputs_(std::move(grad_outputs)), needs_(std::move(needs)) {}
  Graph& graph() { return g_; }
  const Node& node() const { return n_; }
  const Attrs& attrs() const { return n_.attrs; }
  Tensor input(size_t i) { return Tensor(&g_, n_.inputs.at(i)); }
  Tensor output(size_t i = 0) { return Tensor(&g_, n_.outputs.at(i)); }
  // The incoming gradient of output i; invalid when nothing downstream needs it.
  Tensor grad_output(size_t i = 0) const { return grad_outputs_.at(i); }
  // The incoming gradient, materialised as zeros when absent.
  Tensor grad_output_or_zeros(size_t i = 0);
  bool needs_grad(size_t i) const { return needs_.at(i); }

 private:
  Graph& g_;
  const Node& n_;
  std::vector<Tensor> grad_outputs_;
  std::vector<bool> needs_;
};

class OpDef {
 public:
  virtual ~OpDef() = default;
  virtual const char* name() const = 0;
  virtual std::vector<TensorType> infer(const InferContext& c) const = 0;
  virtual void emit(EmitContext& c) const = 0;
  // Gradients with respect to each input (invalid where none is needed).
  virtual std::vector<Tensor> gradient(GradContext& c) const;
  virtual bool differentiable() const { return true; }
  virtual double flops(const Graph& g, const Node& n) const;
  // Default: every input and output read or written once.
  virtual double bytes(const Graph& g, const Node& n) const;
  // >= 0: output 0 is a view of that input's memory (no kernel runs).
  virtual int alias_input() const { return -1; }
  // false: the node's kernels never read input i's bytes, only its shape,
  // so the memory planner does not keep the input live for this node.
  virtual bool reads_input(const Node& n, size_t i) const {
    (void)n;
    (void)i;
    return true;
  }
};

const OpDef* find_op(const std::string& name);
const OpDef& get_op(const std::string& name);  // throws GraphError listing known ops
std::vector<std::string> registered_ops();
void register_op(std::unique_ptr<OpDef> def);

struct OpRegistrar {
  explicit OpRegistrar(std::unique_ptr<OpDef> def) { register_op(std::move(def)); }
};

}  // namespace clg

#define CLG_CONCAT_INNER(a, b) a##b
#define CLG_CONCAT(a, b) CLG_CONCAT_INNER(a, b)
// Registers an OpDef subclass (or an instance expression) at static-init time.
#define CLG_REGISTER_OP(expr) \
  static const ::clg::OpRegistrar CLG_CONCAT(clg_op_registrar_, __LINE__)(std::unique_ptr<::clg::OpDef>(expr))
