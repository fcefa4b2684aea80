// Matrix products: matmul (with transpose flags) and linear, forward through
// the own tiled kernel (kernels/gemm.cl) or CLBlast, gradients as more
// matmuls. See graph/ops/matmul.h for the backend choice.
#include "graph/ops/matmul.h"

#include <clblast.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <map>
#include <mutex>
#include <optional>
#include <sstream>

#include "graph/op.h"
#include "graph/ops.h"
#include "kernel_args/gemm.h"
#include "runtime/cl_error.h"
#include "runtime/runtime.h"
#include "runtime/settings.h"

namespace clg {
namespace {

// Must match TM and TN in kernels/gemm.cl.
constexpr int64_t kTileM = 6;
constexpr int64_t kTileN = 32;
constexpr int64_t kPackRows = 64;  // kernels/gemm.cl PACK_ROWS
// Products of at least this many FLOPs get K baked into their program.
constexpr double kSpecializeMinFlops = 8e6;

GemmBackend backend_from_attrs(const Attrs& attrs) {
  if (attrs.has("backend") && !attrs.s("backend").empty()) return parse_gemm_backend(attrs.s("backend"));
  return gemm_backend();
}

struct ShapeRule {
  GemmDims dims;
  Shape out;
};

// The GEMM a matmul of these shapes performs, or the reason it has none.
std::optional<ShapeRule> shape_rule(const Shape& a, const Shape& b, bool ta, bool tb, DType dtype,
                                    std::string& why) {
  if (a.size() < 2 || b.size() < 2) {
    why = "both operands need rank >= 2 (reshape a vector to [1, n] or [n, 1])";
    return std::nullopt;
  }
  const int64_t m = ta ? a[a.size() - 1] : a[a.size() - 2];
  const int64_t ka = ta ? a[a.size() - 2] : a[a.size() - 1];
  const int64_t kb = tb ? b[b.size() - 1] : b[b.size() - 2];
  const int64_t n = tb ? b[b.size() - 2] : b[b.size() - 1];
  if (ka != kb) {
    why = "inner dimensions differ: op(a) is [.., " + std::to_string(m) + ", " + std::to_string(ka) + "], op(b) is [.., " +
          std::to_string(kb) + ", " + std::to_string(n) + "]" + (ta ? " (a transposed)" : "") +
          (tb ? " (b transposed)" : "");
    return std::nullopt;
  }
  Shape ba(a.begin(), a.end() - 2), bb(b.begin(), b.end() - 2);
  if (!ba.empty() && !bb.empty() && ba != bb) {
    why = "batch dimensions " + shape_str(ba) + " and " + shape_str(bb) + " differ (they must be equal, or one operand 2-D)";
    return std::nullopt;
  }
  ShapeRule r;
  r.out = ba.empty() ? bb : ba;
  r.dims.batch = numel(r.out);
  r.out.push_back(m);
  r.out.push_back(n);
  r.dims.m = m;
  r.dims.n = n;
  r.dims.k = ka;
  r.dims.trans_a = ta;
  r.dims.trans_b = tb;
  r.dims.a_batched = !ba.empty();
  r.dims.b_batched = !bb.empty();
  r.dims.dtype = dtype;
  return r;
}

// A batch over an untransposed A against a shared B is one GEMM with
// batch*M rows: the rows of consecutive A (and C) matrices are contiguous.
GemmDims fold_batch(GemmDims d) {
  if (d.batch > 1 && d.a_batched && !d.b_batched && !d.trans_a) {
    d.m *= d.batch;
    d.batch = 1;
  }
  if (d.batch == 1) d.a_batched = d.b_batched = true;
  return d;
}

struct KernelCall {
  const char* kernel;
  std::vector<size_t> global, local;
  std::vector<KernelArg> args;
  // The pack kernel builds from the plain (dtype-only) program, so that
  // all GEMM sizes share its compiled code (PoCL generates code per program,
  // kernel and work-group size).
  bool plain_program = false;
};

std::string plain_options(const Runtime& rt, const GemmDims& d) { return rt.dtype_options(d.dtype == DType::F64); }

struct OwnPlan {
  std::string options;
  size_t packed_bytes = 0;
  std::vector<KernelCall> calls;
};

// The own kernel's launches; `packed` is scratch of packed_bytes.
OwnPlan own_plan(const Runtime& rt, const GemmDims& d, cl_mem a, cl_mem b, cl_mem c, cl_mem packed) {
  OwnPlan p;
  const int64_t npanels = (d.n + kTileN - 1) / kTileN;
  const int64_t am = d.trans_a ? 1 : d.k, ak = d.trans_a ? d.m : 1;
  const int64_t bk = d.trans_b ? 1 : d.n, bn = d.trans_b ? d.k : 1;
  const int64_t zb = d.b_batched ? d.batch : 1;
  const int64_t packed_batch = d.b_batched ? npanels * kTileN * d.k : 0;
  p.packed_bytes = static_cast<size_t>(zb * npanels * kTileN * d.k) * dtype_size(d.dtype);
  // K and ak baked in (about 10%) only where that is worth one more program
  // build and code generation (0.4 s on PoCL).
  p.options = rt.dtype_options(d.dtype == DType::F64);
  if (2.0 * static_cast<double>(d.batch * d.m * d.n * d.k) >= kSpecializeMinFlops)
    p.options += " -DGEMM_K=" + std::to_string(d.k) + " -DGEMM_AK=" + std::to_string(ak);
  auto sz = [](int64_t v) { return static_cast<size_t>(v); };
  std::vector<size_t> local;
  if (rt.device().is_cpu) local = {1, 1, 1};
  p.calls.push_back({"gemm_pack_b",
                     {sz((d.k + kPackRows - 1) / kPackRows), sz(npanels), sz(zb)},
                     local,
                     kernel_args::gemm_pack_b{.N = d.n, .K = d.k, .B = b, .bk = bk, .bn = bn,
                                              .b_batch = d.b_batched ? d.k * d.n : 0, .Bp = packed}
                         .pack(),
                     true});
  // One work-item per group on CPUs (see kernels/gemm.cl); other devices
  // choose their own group size.
  p.calls.push_back({"gemm_tile",
                     {sz((d.m + kTileM - 1) / kTileM), sz(npanels), sz(d.batch)},
                     local,
                     kernel_args::gemm_tile{.M = d.m, .N = d.n, .A = a, .apanel = kTileM * am, .am = am,
                                            .a_batch = d.a_batched ? d.m * d.k : 0, .Bp = packed,
                                            .b_batch = packed_batch, .C = c, .ldc = d.n, .c_batch = d.m * d.n,
                                            .K_arg = d.k, .ak_arg = ak}
                         .pack()});
  return p;
}

void check_clblast(clblast::StatusCode s, const GemmDims& d) {
  if (s == clblast::StatusCode::kSuccess) return;
  throw GraphError("CLBlast GEMM " + std::to_string(d.m) + "x" + std::to_string(d.n) + "x" + std::to_string(d.k) +
                   " (batch " + std::to_string(d.batch) + ") failed with status " + std::to_string(static_cast<int>(s)));
}

template <typename T>
void clblast_gemm(cl_command_queue q, const GemmDims& d, cl_mem a, cl_mem b, cl_mem c) {
  using clblast::Transpose;
  const auto ta = d.trans_a ? Transpose::kYes : Transpose::kNo;
  const auto tb = d.trans_b ? Transpose::kYes : Transpose::kNo;
  const auto m = static_cast<size_t>(d.m), n = static_cast<size_t>(d.n), k = static_cast<size_t>(d.k);
  const size_t lda = d.trans_a ? m : k, ldb = d.trans_b ? k : n;
  const size_t sa = d.a_batched ? m * k : 0, sb = d.b_batched ? k * n : 0, sc = m * n;
  if (d.batch > 1 && d.a_batched && d.b_batched) {
    check_clblast(clblast::GemmStridedBatched<T>(clblast::Layout::kRowMajor, ta, tb, m, n, k, T(1), a, 0, lda, sa, b, 0,
                                                 ldb, sb, T(0), c, 0, n, sc, static_cast<size_t>(d.batch), &q),
                  d);
    return;
  }
  // A shared operand (stride 0) goes through one call per batch entry.
  for (size_t z = 0; z < static_cast<size_t>(d.batch); ++z)
    check_clblast(clblast::Gemm<T>(clblast::Layout::kRowMajor, ta, tb, m, n, k, T(1), a, z * sa, lda, b, z * sb, ldb, T(0),
                                   c, z * sc, n, &q),
                  d);
}

void run_clblast(cl_command_queue q, const GemmDims& d, cl_mem a, cl_mem b, cl_mem c) {
  if (d.dtype == DType::F64)
    clblast_gemm<double>(q, d, a, b, c);
  else
    clblast_gemm<float>(q, d, a, b, c);
}

void set_args(cl_kernel k, const std::vector<KernelArg>& args, const char* what) {
  for (size_t i = 0; i < args.size(); ++i) {
    const auto& a = args[i];
    const auto idx = static_cast<cl_uint>(i);
    if (a.kind == KernelArg::Mem)
      CLG_CHECK(clSetKernelArg(k, idx, sizeof(cl_mem), &a.mem), what);
    else
      CLG_CHECK(clSetKernelArg(k, idx, a.value.size(), a.value.data()), what);
  }
}

// Enqueues the own kernel's launches directly (outside a graph).
class DirectOwn {
 public:
  DirectOwn(Runtime& rt, const GemmDims& d, cl_mem a, cl_mem b, cl_mem c) : rt_(rt) {
    plan_ = own_plan(rt, d, a, b, c, nullptr);
    packed_ = rt.alloc(std::max<size_t>(plan_.packed_bytes, 4), "gemm packed B");
    for (auto& call : plan_.calls)
      for (auto& arg : call.args)
        if (arg.kind == KernelArg::Mem && arg.mem == nullptr) arg.mem = packed_->mem;
    for (auto& call : plan_.calls) {
      kernels_.push_back(rt.create_kernel("gemm", call.kernel, call.plain_program ? plain_options(rt, d) : plan_.options));
      set_args(kernels_.back(), call.args, call.kernel);
    }
  }
  ~DirectOwn() {
    for (cl_kernel k : kernels_) clReleaseKernel(k);
  }
  DirectOwn(const DirectOwn&) = delete;
  DirectOwn& operator=(const DirectOwn&) = delete;
  void enqueue() {
    for (size_t i = 0; i < kernels_.size(); ++i) {
      const auto& call = plan_.calls[i];
      size_t global[3], local[3];
      for (size_t j = 0; j < 3; ++j) {
        local[j] = call.local.empty() ? 0 : call.local[j];
        global[j] = std::max<size_t>(call.global[j], 1);
        if (local[j]) global[j] = (global[j] + local[j] - 1) / local[j] * local[j];
      }
      CLG_CHECK(clEnqueueNDRangeKernel(rt_.queue(), kernels_[i], 3, nullptr, global, call.local.empty() ? nullptr : local,
                                       0, nullptr, nullptr),
                call.kernel);
    }
  }

 private:
  Runtime& rt_;
  OwnPlan plan_;
  DeviceBuffer packed_;
  std::vector<cl_kernel> kernels_;
};

std::string sanitize(std::string s) {
  for (char& ch : s)
    if (ch == ' ' || ch == '\t' || ch == '\n' || ch == '|') ch = '_';
  return s;
}

std::string auto_key(const Runtime& rt, const GemmDims& d) {
  std::ostringstream k;
  k << sanitize(rt.device().name) << '|' << sanitize(rt.device().driver_version) << '|' << dtype_name(d.dtype) << '|'
    << d.batch << '|' << d.m << '|' << d.n << '|' << d.k << '|' << (d.trans_a ? 'T' : 'N') << (d.trans_b ? 'T' : 'N')
    << '|' << (d.a_batched ? 'b' : 's') << (d.b_batched ? 'b' : 's');
  return k.str();
}

std::mutex g_auto_mu;
std::map<std::string, GemmBackend>& auto_memo() {
  static std::map<std::string, GemmBackend> m;
  return m;
}

class MatmulOp : public OpDef {
 public:
  const char* name() const override { return "matmul"; }

  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(2);
    c.expect_same_dtype();
    std::string why;
    auto r = shape_rule(c.shape(0), c.shape(1), c.attrs().i("trans_a", 0) != 0, c.attrs().i("trans_b", 0) != 0,
                        c.dtype(0), why);
    if (!r) c.fail(why);
    if (c.attrs().has("backend")) {
      try {
        parse_gemm_backend(c.attrs().s("backend"));
      } catch (const GraphError& e) {
        c.fail(e.what());
      }
    }
    return {{r->out, c.dtype(0)}};
  }

  void emit(EmitContext& c) const override {
    const GemmDims d = fold_batch(dims(c.graph(), c.node()));
    const double fl = flops(c.graph(), c.node()), by = bytes(c.graph(), c.node());
    const GemmBackend requested = backend_from_attrs(c.attrs());
    // The collecting pass only gathers programs to prebuild: timing for Auto
    // waits for the recording pass, and the own program is wanted by both.
    GemmBackend use = c.collecting() ? (requested == GemmBackend::CLBlast ? GemmBackend::CLBlast : GemmBackend::Own)
                                     : resolve_gemm_backend(c.runtime(), d, requested);
    if (use == GemmBackend::CLBlast) {
      cl_mem a = c.in_buf(0), b = c.in_buf(1), out = c.out_buf();
      c.host("clblast_gemm", [d, a, b, out](cl_command_queue q) { run_clblast(q, d, a, b, out); }, fl, by);
      return;
    }
    OwnPlan sizing = own_plan(c.runtime(), d, nullptr, nullptr, nullptr, nullptr);
    cl_mem packed = c.scratch(sizing.packed_bytes);
    OwnPlan p = own_plan(c.runtime(), d, c.in_buf(0), c.in_buf(1), c.out_buf(), packed);
    const double pack_bytes = 2.0 * static_cast<double>(p.packed_bytes);
    for (size_t i = 0; i < p.calls.size(); ++i) {
      auto& call = p.calls[i];
      cl_kernel k = c.kernel("gemm", call.kernel, call.plain_program ? plain_options(c.runtime(), d) : p.options);
      if (c.collecting()) continue;
      const bool tile = i + 1 == p.calls.size();
      c.launch(k, call.global, call.local, std::move(call.args), tile ? fl : 0, tile ? by : pack_bytes);
    }
  }

  std::vector<Tensor> gradient(GradContext& c) const override {
    Tensor g = c.grad_output(0);
    if (!g.valid()) return {Tensor(), Tensor()};
    Tensor a = c.input(0), b = c.input(1);
    const bool ta = c.attrs().i("trans_a", 0) != 0, tb = c.attrs().i("trans_b", 0) != 0;
    const std::string backend = c.attrs().has("backend") ? c.attrs().s("backend") : "";
    const int nbatch = g.rank() - 2;
    std::vector<int> batch_axes(static_cast<size_t>(nbatch));
    for (int i = 0; i < nbatch; ++i) batch_axes[static_cast<size_t>(i)] = i;
    // A shared (2-D) operand's gradient sums the batch's contributions.
    auto reduce_batch = [&](Tensor t, const Tensor& like) { return like.rank() < t.rank() ? sum(t, batch_axes) : t; };
    Tensor da, db;
    if (c.needs_grad(0)) {
      // d op(a) = g op(b)^T
      Tensor raw = ta ? matmul(b, g, tb, true, backend) : matmul(g, b, false, !tb, backend);
      da = reduce_batch(raw, a);
    }
    if (c.needs_grad(1)) {
      // d op(b) = op(a)^T g
      if (nbatch > 0 && b.rank() == 2 && !ta) {
        // The batch folds into the contracted rows: one GEMM, no reduction.
        Tensor a2 = reshape(a, {-1, a.dim(-1)});
        Tensor g2 = reshape(g, {-1, g.dim(-1)});
        db = tb ? matmul(g2, a2, true, false, backend) : matmul(a2, g2, true, false, backend);
      } else {
        Tensor raw = tb ? matmul(g, a, true, ta, backend) : matmul(a, g, !ta, false, backend);
        db = reduce_batch(raw, b);
      }
    }
    return {da, db};
  }

  double flops(const Graph& g, const Node& n) const override {
    const GemmDims d = dims(g, n);
    return 2.0 * static_cast<double>(d.batch) * static_cast<double>(d.m) * static_cast<double>(d.n) *
           static_cast<double>(d.k);
  }

  // Compulsory traffic: a shared operand is read once, whatever the batch.
  double bytes(const Graph& g, const Node& n) const override {
    return static_cast<double>(g.tensor(n.inputs[0]).bytes() + g.tensor(n.inputs[1]).bytes() +
                               g.tensor(n.outputs[0]).bytes());
  }

 private:
  static GemmDims dims(const Graph& g, const Node& n) {
    const auto& a = g.tensor(n.inputs.at(0));
    const auto& b = g.tensor(n.inputs.at(1));
    std::string why;
    auto r = shape_rule(a.shape, b.shape, n.attrs.i("trans_a", 0) != 0, n.attrs.i("trans_b", 0) != 0, a.dtype, why);
    if (!r) throw GraphError("op matmul (" + n.label + "): " + why);
    return r->dims;
  }
};

}  // namespace

CLG_REGISTER_OP(new MatmulOp());

GemmBackend gemm_backend() { return parse_gemm_backend(settings().gemm); }

GemmBackend parse_gemm_backend(const std::string& s) {
  if (s == "auto") return GemmBackend::Auto;
  if (s == "own") return GemmBackend::Own;
  if (s == "clblast") return GemmBackend::CLBlast;
  throw GraphError("unknown GEMM backend '" + s + "' (expected auto, own or clblast; the setting CLGRAPH_GEMM or an op's backend attribute)");
}

const char* gemm_backend_name(GemmBackend b) {
  switch (b) {
    case GemmBackend::Own: return "own";
    case GemmBackend::CLBlast: return "clblast";
    default: return "auto";
  }
}

GemmBackend resolve_gemm_backend(Runtime& rt, const GemmDims& dims, GemmBackend requested) {
  if (requested != GemmBackend::Auto) return requested;
  // Untuned CLBlast runs at a small fraction of the own kernel on PoCL.
  if (rt.device().is_cpu) return GemmBackend::Own;
  const GemmDims d = fold_batch(dims);
  const std::string key = auto_key(rt, d);
  std::lock_guard<std::mutex> lock(g_auto_mu);
  auto& memo = auto_memo();
  if (auto it = memo.find(key); it != memo.end()) return it->second;
  const std::string path = rt.cache_dir() + "/gemm_backend.txt";
  {
    std::ifstream in(path);
    std::string line;
    while (std::getline(in, line)) {
      std::istringstream ls(line);
      std::string k, choice;
      if (!(ls >> k >> choice) || k != key) continue;
      if (choice == "own" || choice == "clblast") {
        memo[key] = parse_gemm_backend(choice);
        return memo[key];
      }
    }
  }
  const GemmTiming own = time_gemm(rt, d, GemmBackend::Own, 3);
  const GemmTiming blas = time_gemm(rt, d, GemmBackend::CLBlast, 3);
  const GemmBackend pick = own.seconds <= blas.seconds ? GemmBackend::Own : GemmBackend::CLBlast;
  memo[key] = pick;
  std::error_code ec;
  std::filesystem::create_directories(rt.cache_dir(), ec);
  // One appended line per decision; an unwritable cache only costs a re-measurement next process.
  std::ofstream out(path, std::ios::app);
  if (out) out << key << ' ' << gemm_backend_name(pick) << ' ' << own.gflops << ' ' << blas.gflops << '\n';
  return pick;
}

GemmTiming time_gemm(Runtime& rt, const GemmDims& dims, GemmBackend backend, int repeat, bool keep_result) {
  const GemmDims d = fold_batch(dims);
  if (d.m <= 0 || d.n <= 0 || d.k <= 0 || d.batch <= 0) throw GraphError("time_gemm: every dimension must be positive");
  const GemmBackend use = resolve_gemm_backend(rt, d, backend);
  const size_t es = dtype_size(d.dtype);
  const auto na = static_cast<size_t>((d.a_batched ? d.batch : 1) * d.m * d.k);
  const auto nb = static_cast<size_t>((d.b_batched ? d.batch : 1) * d.k * d.n);
  const auto nc = static_cast<size_t>(d.batch * d.m * d.n);
  DeviceBuffer a = rt.alloc(na * es, "gemm A"), b = rt.alloc(nb * es, "gemm B"), c = rt.alloc(nc * es, "gemm C");
  auto upload = [&](const DeviceBuffer& buf, size_t n, uint64_t seed) {
    // A small LCG: deterministic operands without pulling in <random> state.
    std::vector<double> v(n);
    uint64_t s = seed;
    for (auto& x : v) {
      s = s * 6364136223846793005ULL + 1442695040888963407ULL;
      x = static_cast<double>(s >> 40) / static_cast<double>(1ULL << 24) * 2.0 - 1.0;
    }
    if (d.dtype == DType::F64) {
      rt.write(buf->mem, 0, n * es, v.data(), "gemm operand");
    } else {
      std::vector<float> f(v.begin(), v.end());
      rt.write(buf->mem, 0, n * es, f.data(), "gemm operand");
    }
  };
  upload(a, na, 1);
  upload(b, nb, 2);
  {
    // NaN in every element: a pooled C still holding another call's result
    // must not pass for this backend's output.
    std::vector<unsigned char> nan_bytes(nc * es, 0xFF);
    rt.write(c->mem, 0, nan_bytes.size(), nan_bytes.data(), "gemm C");
  }
  std::unique_ptr<DirectOwn> own;
  if (use == GemmBackend::Own) own = std::make_unique<DirectOwn>(rt, d, a->mem, b->mem, c->mem);
  auto once = [&] {
    if (own)
      own->enqueue();
    else
      run_clblast(rt.queue(), d, a->mem, b->mem, c->mem);
    rt.finish();
  };
  once();
  GemmTiming t;
  t.seconds = 1e300;
  for (int r = 0; r < std::max(1, repeat); ++r) {
    auto t0 = std::chrono::steady_clock::now();
    once();
    t.seconds = std::min(t.seconds, std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
  }
  t.gflops = 2.0 * static_cast<double>(d.batch) * static_cast<double>(d.m) * static_cast<double>(d.n) *
             static_cast<double>(d.k) / t.seconds * 1e-9;
  if (keep_result) {
    t.c.resize(nc);
    if (d.dtype == DType::F64) {
      rt.read(c->mem, 0, nc * es, t.c.data(), "gemm C");
    } else {
      std::vector<float> f(nc);
      rt.read(c->mem, 0, nc * es, f.data(), "gemm C");
      t.c.assign(f.begin(), f.end());
    }
  }
  return t;
}

Tensor matmul(Tensor a, Tensor b, bool trans_a, bool trans_b, const std::string& backend) {
  Attrs attrs{{"trans_a", int64_t{trans_a}}, {"trans_b", int64_t{trans_b}}};
  if (!backend.empty()) attrs.set("backend", backend);
  return a.graph().apply1("matmul", {a, b}, attrs);
}

Tensor matmul(Tensor a, Tensor b) { return matmul(a, b, false, false); }

Tensor linear(Tensor x, Tensor weight, Tensor bias) {
  if (weight.rank() != 2)
    throw GraphError("linear: weight '" + weight.name() + "' must be [out, in], got " + shape_str(weight.shape()));
  if (x.rank() < 1 || x.dim(-1) != weight.dim(1))
    throw GraphError("linear: input '" + x.name() + "' " + shape_str(x.shape()) + " does not end in in_features " +
                     std::to_string(weight.dim(1)) + " of weight " + shape_str(weight.shape()));
  if (bias.valid() && (bias.rank() != 1 || bias.dim(0) != weight.dim(0)))
    throw GraphError("linear: bias '" + bias.name() + "' must be [" + std::to_string(weight.dim(0)) + "], got " +
                     shape_str(bias.shape()));
  Tensor y = x.rank() == 1 ? reshape(matmul(reshape(x, {1, x.dim(0)}), weight, false, true), {weight.dim(0)})
                           : matmul(x, weight, false, true);
  return bias.valid() ? add(y, bias) : y;
}

}  // namespace clg
