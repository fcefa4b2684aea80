#include "graph/op.h"

#include <map>
#include <mutex>

#include "graph/ops.h"
#include "runtime/cl_error.h"
#include "runtime/runtime.h"

namespace clg {
namespace {
std::map<std::string, std::unique_ptr<OpDef>>& registry() {
  static std::map<std::string, std::unique_ptr<OpDef>> r;
  return r;
}
}  // namespace

void register_op(std::unique_ptr<OpDef> def) {
  std::string name = def->name();
  if (registry().count(name)) throw GraphError("op '" + name + "' is registered twice");
  registry()[name] = std::move(def);
}

const OpDef* find_op(const std::string& name) {
  auto it = registry().find(name);
  return it == registry().end() ? nullptr : it->second.get();
}

const OpDef& get_op(const std::string& name) {
  if (const OpDef* d = find_op(name)) return *d;
  std::string known;
  for (const auto& [k, v] : registry()) known += (known.empty() ? "" : ", ") + k;
  throw GraphError("unknown op '" + name + "'; registered ops: " + known);
}

std::vector<std::string> registered_ops() {
  std::vector<std::string> out;
  for (const auto& [k, v] : registry()) out.push_back(k);
  return out;
}

void InferContext::fail(const std::string& expected) const {
  std::string shapes;
  for (size_t i = 0; i < inputs_.size(); ++i) {
    const auto& t = g_.tensor(inputs_[i]);
    shapes += (i ? ", " : "") + t.name + " " + shape_str(t.shape) + " " + dtype_name(t.dtype);
  }
  throw GraphError("op " + op_ + " (" + label_ + "): " + expected + "; inputs: " + (shapes.empty() ? "none" : shapes));
}

void InferContext::expect_inputs(size_t n) const {
  if (inputs_.size() != n) fail("expected " + std::to_string(n) + " inputs, got " + std::to_string(inputs_.size()));
}

void InferContext::expect_same_dtype() const {
  for (size_t i = 1; i < inputs_.size(); ++i)
    if (dtype(i) != dtype(0)) fail("all inputs must have the same dtype");
}

KernelArg KernelArg::i32(int64_t v) {
  if (v > INT32_MAX || v < INT32_MIN) throw GraphError("kernel argument " + std::to_string(v) + " overflows int32");
  return of(static_cast<cl_int>(v));
}

KernelArg KernelArg::real(double v, DType t) {
  return t == DType::F64 ? of(static_cast<cl_double>(v)) : of(static_cast<cl_float>(v));
}

namespace {

std::string arg_info_string(cl_kernel k, cl_uint i, cl_kernel_arg_info param) {
  size_t n = 0;
  if (clGetKernelArgInfo(k, i, param, 0, nullptr, &n) != CL_SUCCESS || n == 0) return {};
  std::string out(n, '\0');
  if (clGetKernelArgInfo(k, i, param, n, out.data(), nullptr) != CL_SUCCESS) return {};
  while (!out.empty() && out.back() == '\0') out.pop_back();
  return out;
}

// The size of a scalar OpenCL type by name, 0 where the name is no plain
// scalar (a typedef such as `real` is resolved by the driver on some
// platforms and not on others).
size_t scalar_size(const std::string& type) {
  if (type == "int" || type == "uint" || type == "float") return 4;
  if (type == "long" || type == "ulong" || type == "double") return 8;
  if (type == "short" || type == "ushort" || type == "half") return 2;
  if (type == "char" || type == "uchar") return 1;
  return 0;
}

const char* host_kind(const KernelArg& a) {
  return a.kind == KernelArg::Mem ? "a buffer" : a.kind == KernelArg::Local ? "local memory" : "a value";
}

}  // namespace

void check_kernel_signature(cl_kernel k, const std::vector<KernelArg>& args, const std::string& what) {
  cl_uint n = 0;
  CLG_CHECK(clGetKernelInfo(k, CL_KERNEL_NUM_ARGS, sizeof n, &n, nullptr), "the arguments of " + what);
  if (n != args.size())
    throw GraphError("kernel " + what + " takes " + std::to_string(n) + " arguments, the host passes " +
                     std::to_string(args.size()));
  for (cl_uint i = 0; i < n; ++i) {
    cl_kernel_arg_address_qualifier q = 0;
    // Without the driver's argument information (OpenCL asks for
    // -cl-kernel-arg-info; PoCL keeps it anyway) only the count is checked.
    if (clGetKernelArgInfo(k, i, CL_KERNEL_ARG_ADDRESS_QUALIFIER, sizeof q, &q, nullptr) != CL_SUCCESS) return;
    const KernelArg& a = args[i];
    const std::string name = arg_info_string(k, i, CL_KERNEL_ARG_NAME);
    const std::string type = arg_info_string(k, i, CL_KERNEL_ARG_TYPE_NAME);
    const std::string arg = "argument " + std::to_string(i) + (name.empty() ? "" : " '" + name + "'") + " of kernel " + what;
    const bool buffer = q == CL_KERNEL_ARG_ADDRESS_GLOBAL || q == CL_KERNEL_ARG_ADDRESS_CONSTANT;
    const bool local = q == CL_KERNEL_ARG_ADDRESS_LOCAL;
    if (buffer && a.kind != KernelArg::Mem)
      throw GraphError(arg + " is a buffer (" + type + "), the host passes " + host_kind(a));
    if (local && a.kind != KernelArg::Local)
      throw GraphError(arg + " is local memory (" + type + "), the host passes " + host_kind(a));
    if (!buffer && !local) {
      if (a.kind != KernelArg::Value)
        throw GraphError(arg + " is a value (" + type + "), the host passes " + host_kind(a));
      const size_t want = scalar_size(type);
      if (want && want != a.value.size())
        throw GraphError(arg + " is " + type + " (" + std::to_string(want) + " bytes), the host passes " +
                         std::to_string(a.value.size()) + " bytes");
    }
  }
}

void set_kernel_args(cl_kernel k, const std::vector<KernelArg>& args, const std::string& what) {
  check_kernel_signature(k, args, what);
  for (size_t i = 0; i < args.size(); ++i) {
    const auto& a = args[i];
    cl_int err = CL_SUCCESS;
    if (a.kind == KernelArg::Mem) {
      err = clSetKernelArg(k, static_cast<cl_uint>(i), sizeof(cl_mem), &a.mem);
    } else if (a.kind == KernelArg::Local) {
      err = clSetKernelArg(k, static_cast<cl_uint>(i), a.local_bytes, nullptr);
    } else {
      err = clSetKernelArg(k, static_cast<cl_uint>(i), a.value.size(), a.value.data());
    }
    if (err != CL_SUCCESS) throw_cl_error(err, "clSetKernelArg " + std::to_string(i) + " of " + what);
  }
}

EmitContext::EmitContext(Runtime& rt, const Graph& g, const Node& n, std::function<cl_mem(int)> buffer_of,
                         bool collect_only, std::vector<Launch>* out,
                         std::vector<std::pair<std::string, std::string>>* programs, ScratchArena* scratch)
    : rt_(rt),
      g_(g),
      n_(n),
      buffer_of_(std::move(buffer_of)),
      collect_only_(collect_only),
      out_(out),
      programs_(programs),
      scratch_(scratch) {}

std::string EmitContext::dtype_options(DType t) const { return rt_.dtype_options(t == DType::F64); }

cl_kernel EmitContext::kernel(const std::string& family, const std::string& name, const std::string& options) {
  if (collect_only_) {
    if (programs_) programs_->emplace_back(family, options);
    return nullptr;
  }
  try {
    return rt_.create_kernel(family, name, options);
  } catch (const std::exception& e) {
    throw GraphError("op " + n_.op + " (" + n_.label + "): " + e.what());
  }
}

cl_kernel EmitContext::kernel(const std::string& family, const std::string& name, const std::string& options,
                              const std::string& generic_options, const std::string& generic_name) {
  if (!staging_) return kernel(family, name, options);
  if (collect_only_) {
    staging_->generic.emplace_back(family, generic_options);
    staging_->specialised.emplace_back(family, options);
    return nullptr;
  }
  if (!staging_->staged) return kernel(family, name, options);
  cl_kernel k = kernel(family, generic_name.empty() ? name : generic_name, generic_options);
  SpecialisedKernel& sp = specialised_of_[k];
  sp.family = family;
  sp.kernel = name;
  sp.options = options;
  return k;
}

size_t EmitContext::max_work_group(cl_kernel k) const {
  if (!k) return rt_.device().max_work_group_size;
  size_t wg = 0;
  CLG_CHECK(clGetKernelWorkGroupInfo(k, rt_.device().id, CL_KERNEL_WORK_GROUP_SIZE, sizeof wg, &wg, nullptr),
            n_.label);
  return wg;
}

void EmitContext::push(Launch l, double flops, double bytes) {
  if (collect_only_) return;
  l.flops = flops;
  l.bytes = bytes;
  l.param_derived = param_derived_;
  out_->push_back(std::move(l));
}

void EmitContext::launch(cl_kernel k, std::vector<size_t> global, std::vector<size_t> local,
                         std::vector<KernelArg> args, double flops, double bytes,
                         std::vector<size_t> generic_global) {
  if (collect_only_) return;
  Launch l;
  l.kind = Launch::Kernel;
  const std::string kname = kernel_name(k);
  l.name = n_.label + ":" + kname;
  l.profile = n_.op + ":" + kname;
  l.kernel = k;
  if (global.empty() || global.size() > 3) throw GraphError(l.name + ": launch needs 1 to 3 dimensions");
  if (!local.empty() && local.size() != global.size())
    throw GraphError(l.name + ": local and global sizes differ in rank");
  if (!generic_global.empty() && generic_global.size() != global.size())
    throw GraphError(l.name + ": the generic build's global size differs in rank");
  l.dims = static_cast<cl_uint>(global.size());
  auto rounded = [&](const std::vector<size_t>& sizes, size_t* out) {
    for (size_t i = 0; i < sizes.size(); ++i) {
      size_t g = std::max<size_t>(sizes[i], 1);
      if (!local.empty()) {
        size_t lo = std::max<size_t>(local[i], 1);
        g = (g + lo - 1) / lo * lo;
        l.local[i] = lo;
      }
      out[i] = g;
    }
  };
  rounded(global, l.global);
  set_kernel_args(k, args, l.name);
  auto spec = specialised_of_.find(k);
  if (spec != specialised_of_.end()) {
    SpecialisedKernel sp = spec->second;
    sp.args = args;
    sp.name = n_.label + ":" + sp.kernel;
    sp.profile = n_.op + ":" + sp.kernel;
    std::copy(l.global, l.global + 3, sp.global);
    if (!generic_global.empty()) rounded(generic_global, l.global);
    l.specialised = std::make_shared<const SpecialisedKernel>(std::move(sp));
  }
  if (rt_.cold_start().helper_running()) {
    std::vector<HelperArg> hargs(args.size());
    for (size_t i = 0; i < args.size(); ++i) {
      const auto& a = args[i];
      if (a.kind == KernelArg::Mem) {
        hargs[i].kind = HelperArg::Mem;
        clGetMemObjectInfo(a.mem, CL_MEM_SIZE, sizeof hargs[i].bytes, &hargs[i].bytes, nullptr);
        hargs[i].slack = kReadSlackBytes;
      } else if (a.kind == KernelArg::Local) {
        hargs[i].kind = HelperArg::Local;
        hargs[i].bytes = a.local_bytes;
      } else {
        hargs[i].value = a.value;
      }
    }
    if (l.specialised) {
      HelperLaunch h;
      h.family = l.specialised->family;
      h.options = l.specialised->options;
      h.kernel = l.specialised->kernel;
      h.dims = l.dims;
      for (cl_uint d = 0; d < l.dims; ++d)
        h.global[d] = l.specialised->global[d], h.local[d] = local.empty() ? 0 : l.local[d];
      h.args = hargs;
      rt_.cold_start().note_deferred_launch(std::move(h));
    }
    rt_.cold_start().note_launch(k, l.dims, l.global, local.empty() ? nullptr : l.local, std::move(hargs));
  }
  push(std::move(l), flops, bytes);
}

void EmitContext::copy(cl_mem src, size_t src_offset, cl_mem dst, size_t dst_offset, size_t bytes) {
  Launch l;
  l.kind = Launch::Copy;
  l.name = n_.label + ":copy";
  l.profile = n_.op + ":copy";
  l.src = src;
  l.dst = dst;
  l.src_offset = src_offset;
  l.dst_offset = dst_offset;
  l.bytes_moved = bytes;
  push(std::move(l), 0, 2.0 * static_cast<double>(bytes));
}

void EmitContext::fill_zero(cl_mem dst, size_t offset, size_t bytes) {
  Launch l;
  l.kind = Launch::Fill;
  l.name = n_.label + ":fill";
  l.profile = n_.op + ":fill";
  l.dst = dst;
  l.dst_offset = offset;
  l.bytes_moved = bytes;
  push(std::move(l), 0, static_cast<double>(bytes));
}

void EmitContext::host(const std::string& what, std::function<void(cl_command_queue)> fn, double flops, double bytes) {
  Launch l;
  l.kind = Launch::Host;
  l.name = n_.label + ":" + what;
  l.profile = n_.op + ":" + what;
  l.host = std::move(fn);
  push(std::move(l), flops, bytes);
}

cl_mem EmitContext::scratch(size_t bytes) {
  if (!scratch_) throw GraphError(n_.label + ": scratch memory requested outside an executable");
  size_t a = scratch_->alignment;
  size_t size = (std::max<size_t>(bytes, 4) + a - 1) / a * a;
  size_t offset = scratch_->cursor;
  scratch_->cursor += size;
  if (collect_only_) {
    scratch_->needed = std::max(scratch_->needed, scratch_->cursor);
    return nullptr;
  }
  cl_buffer_region region{offset, size};
  cl_int err = CL_SUCCESS;
  cl_mem m = clCreateSubBuffer(scratch_->mem, CL_MEM_READ_WRITE, CL_BUFFER_CREATE_TYPE_REGION, &region, &err);
  if (err != CL_SUCCESS) throw_cl_error(err, "clCreateSubBuffer of scratch for " + n_.label);
  scratch_->sub_buffers->push_back(m);
  return m;
}

cl_mem EmitContext::kept(const std::string& key, size_t bytes, bool* produce) {
  if (!scratch_) throw GraphError(n_.label + ": kept memory requested outside an executable");
  size_t a = scratch_->alignment;
  size_t size = (std::max<size_t>(bytes, 4) + a - 1) / a * a;
  auto it = scratch_->kept.find(key);
  if (it == scratch_->kept.end()) {
    if (!collect_only_) throw GraphError(n_.label + ": kept memory '" + key + "' was not requested when collecting");
    it = scratch_->kept.emplace(key, std::make_pair(scratch_->kept_bytes, size)).first;
    scratch_->kept_bytes += size;
  } else if (it->second.second != size) {
    throw GraphError(n_.label + ": kept memory '" + key + "' requested with two sizes");
  }
  *produce = scratch_->kept_produced.insert(key).second;
  if (collect_only_) {
    auto span = scratch_->kept_span.emplace(key, std::make_pair(scratch_->position, scratch_->position)).first;
    span->second.second = std::max(span->second.second, scratch_->position);
    return nullptr;
  }
  cl_buffer_region region{scratch_->kept_base + it->second.first, size};
  cl_int err = CL_SUCCESS;
  cl_mem m = clCreateSubBuffer(scratch_->kept_mem, CL_MEM_READ_WRITE, CL_BUFFER_CREATE_TYPE_REGION, &region, &err);
  if (err != CL_SUCCESS) throw_cl_error(err, "clCreateSubBuffer of kept memory for " + n_.label);
  scratch_->sub_buffers->push_back(m);
  return m;
}

Tensor GradContext::grad_output_or_zeros(size_t i) {
  if (grad_outputs_.at(i).valid()) return grad_outputs_[i];
  return zeros_like(output(i));
}

std::vector<Tensor> OpDef::gradient(GradContext& c) const {
  throw GraphError("op " + std::string(name()) + " (" + c.node().label + ") has no gradient");
}

double OpDef::flops(const Graph&, const Node&) const { return 0; }

double OpDef::bytes(const Graph& g, const Node& n) const {
  double b = 0;
  for (int id : n.inputs) b += static_cast<double>(g.tensor(id).bytes());
  for (int id : n.outputs) b += static_cast<double>(g.tensor(id).bytes());
  return b;
}

}  // namespace clg
