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
#include <unordered_map>

#include "graph/op.h"
#include "graph/ops.h"
#include "graph/tuning.h"
#include "kernel_args/gemm.h"
#include "runtime/cl_error.h"
#include "runtime/runtime.h"
#include "runtime/settings.h"

namespace clg {
namespace {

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

struct OwnPlan {
  GemmBuild build;
  size_t packed_bytes = 0;
  std::vector<KernelCall> calls;
};

// The build options of the own kernel's programs: the defaults' as they
// have always been (the tile constants are set only where tuned), so that
// an untuned device builds and caches the same programs.
GemmBuild build_options(const Runtime& rt, const GemmDims& d, const GemmTiles& t) {
  const GemmTiles def;
  GemmBuild b;
  b.pack_options = rt.dtype_options(d.dtype == DType::F64);
  if (t.pack_rows != def.pack_rows) b.pack_options += " -DPACK_ROWS=" + std::to_string(t.pack_rows);
  b.tile_options = rt.dtype_options(d.dtype == DType::F64);
  if (t.tm != def.tm) b.tile_options += " -DTM=" + std::to_string(t.tm);
  // K and ak baked in (about 10%) only where that is worth one more program
  // build and code generation (0.4 s on PoCL).
  const int64_t ak = d.trans_a ? d.m : 1;
  if (2.0 * static_cast<double>(d.batch * d.m * d.n * d.k) >= kSpecializeMinFlops)
    b.tile_options += " -DGEMM_K=" + std::to_string(d.k) + " -DGEMM_AK=" + std::to_string(ak);
  return b;
}

// The own kernel's launches with tiles t; `packed` is scratch of packed_bytes.
OwnPlan own_plan(const Runtime& rt, const GemmDims& d, const GemmTiles& t, cl_mem a, cl_mem b, cl_mem c,
                 cl_mem packed) {
  OwnPlan p;
  const int64_t tm = t.tm, tn = t.tn, pack_rows = t.pack_rows;
  const int64_t npanels = (d.n + tn - 1) / tn;
  const int64_t am = d.trans_a ? 1 : d.k, ak = d.trans_a ? d.m : 1;
  const int64_t bk = d.trans_b ? 1 : d.n, bn = d.trans_b ? d.k : 1;
  const int64_t zb = d.b_batched ? d.batch : 1;
  const int64_t packed_batch = d.b_batched ? npanels * tn * d.k : 0;
  p.packed_bytes = static_cast<size_t>(zb * npanels * tn * d.k) * dtype_size(d.dtype);
  p.build = build_options(rt, d, t);
  auto sz = [](int64_t v) { return static_cast<size_t>(v); };
  std::vector<size_t> local;
  if (rt.device().is_cpu) local = {1, 1, 1};
  p.calls.push_back({"gemm_pack_b",
                     {sz((d.k + pack_rows - 1) / pack_rows), sz(npanels), sz(zb)},
                     local,
                     kernel_args::gemm_pack_b{.N = d.n, .K = d.k, .B = b, .bk = bk, .bn = bn,
                                              .b_batch = d.b_batched ? d.k * d.n : 0, .Bp = packed}
                         .pack(),
                     true});
  // One work-item per group on CPUs (see kernels/gemm.cl); other devices
  // choose their own group size.
  p.calls.push_back({"gemm_tile",
                     {sz((d.m + tm - 1) / tm), sz(npanels), sz(d.batch)},
                     local,
                     kernel_args::gemm_tile{.M = d.m, .N = d.n, .A = a, .apanel = tm * am, .am = am,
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
  DirectOwn(Runtime& rt, const GemmDims& d, const GemmTiles& t, cl_mem a, cl_mem b, cl_mem c) : rt_(rt) {
    plan_ = own_plan(rt, d, t, a, b, c, nullptr);
    packed_ = rt.alloc(std::max<size_t>(plan_.packed_bytes, 4), "gemm packed B");
    for (auto& call : plan_.calls)
      for (auto& arg : call.args)
        if (arg.kind == KernelArg::Mem && arg.mem == nullptr) arg.mem = packed_->mem;
    for (auto& call : plan_.calls) {
      kernels_.push_back(rt.create_kernel("gemm", call.kernel,
                                          call.plain_program ? plan_.build.pack_options : plan_.build.tile_options));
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
      apply_clblast_tuning(c.runtime(), d.dtype);
      cl_mem a = c.in_buf(0), b = c.in_buf(1), out = c.out_buf();
      c.host("clblast_gemm", [d, a, b, out](cl_command_queue q) { run_clblast(q, d, a, b, out); }, fl, by);
      return;
    }
    const GemmTiles tiles = gemm_tiles(c.runtime(), d);
    OwnPlan sizing = own_plan(c.runtime(), d, tiles, nullptr, nullptr, nullptr, nullptr);
    cl_mem packed = c.scratch(sizing.packed_bytes);
    OwnPlan p = own_plan(c.runtime(), d, tiles, c.in_buf(0), c.in_buf(1), c.out_buf(), packed);
    const double pack_bytes = 2.0 * static_cast<double>(p.packed_bytes);
    for (size_t i = 0; i < p.calls.size(); ++i) {
      auto& call = p.calls[i];
      cl_kernel k = c.kernel("gemm", call.kernel, call.plain_program ? p.build.pack_options : p.build.tile_options);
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

GemmTiming time_gemm(Runtime& rt, const GemmDims& dims, GemmBackend backend, int repeat, bool keep_result,
                     const GemmTiles* tiles) {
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
  if (use == GemmBackend::Own)
    own = std::make_unique<DirectOwn>(rt, d, tiles ? *tiles : gemm_tiles(rt, d), a->mem, b->mem, c->mem);
  else
    apply_clblast_tuning(rt, d.dtype);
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
    t.runs.push_back(std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
    t.seconds = std::min(t.seconds, t.runs.back());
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

std::string gemm_tiles_problem(const GemmTiles& t) {
  if (t.tm < 1 || t.tm > 14) return "TM=" + std::to_string(t.tm) + " (kernels/gemm.cl takes 1..14)";
  if (t.tn != 32) return "TN=" + std::to_string(t.tn) + " (kernels/gemm.cl computes 32 columns: two 16-wide vectors)";
  if (t.pack_rows < 1 || t.pack_rows > 4096) return "PACK_ROWS=" + std::to_string(t.pack_rows) + " (expected 1..4096)";
  return {};
}

std::string gemm_tiles_name(const GemmTiles& t) {
  return "TM=" + std::to_string(t.tm) + " TN=" + std::to_string(t.tn) + " PACK_ROWS=" + std::to_string(t.pack_rows);
}

std::string gemm_tuning_key(const GemmDims& dims) {
  const GemmDims d = fold_batch(dims);
  return std::string("gemm/own/") + dtype_name(d.dtype) + "/m" + std::to_string(tuning_bucket(d.m, 4)) + "/n" +
         std::to_string(tuning_bucket(d.n, 4)) + "/k" + std::to_string(tuning_bucket(d.k, 4));
}

GemmTiles gemm_tiles(Runtime& rt, const GemmDims& dims) {
  const std::string key = gemm_tuning_key(dims);
  const std::optional<nlohmann::json> choice = tuned_choice(rt, key);
  if (!choice) return {};
  GemmTiles t;
  const auto field = [&](const char* name, int& v) {
    if (!choice->contains(name)) return true;
    if (!(*choice)[name].is_number_integer()) return false;
    v = (*choice)[name].get<int>();
    return true;
  };
  const bool typed = field("tm", t.tm) && field("tn", t.tn) && field("pack_rows", t.pack_rows);
  const std::string problem = typed ? gemm_tiles_problem(t) : "fields tm, tn, pack_rows that are not integers";
  if (problem.empty()) return t;
  tuning_warning("tuning entry '" + key + "' of " + tuning_path(rt.cache_dir(), rt.device()) + " has " + problem +
                 "; ignored, the default tiles are used");
  return {};
}

GemmBuild gemm_build(Runtime& rt, const GemmDims& dims, const GemmTiles& t) {
  return build_options(rt, fold_batch(dims), t);
}

const std::vector<std::string>& clblast_tuned_kernels() {
  static const std::vector<std::string> k = {"Xgemm", "XgemmDirect"};
  return k;
}

std::string clblast_tuning_key(const std::string& kernel, DType t) {
  return "clblast/" + kernel + "/" + dtype_name(t);
}

namespace {

clblast::Precision clblast_precision(DType t) {
  return t == DType::F64 ? clblast::Precision::kDouble : clblast::Precision::kSingle;
}

struct ClblastState {
  std::mutex mu;
  // (device, kernel, dtype) -> the parameters CLBlast had before the first
  // override, and those set now.
  std::map<std::string, std::map<std::string, size_t>> original, current;
};

ClblastState& clblast_state() {
  static ClblastState s;
  return s;
}

std::string clblast_id(Runtime& rt, const std::string& kernel, DType t) {
  return rt.device().name + "|" + rt.device().driver_version + "|" + kernel + "|" + dtype_name(t);
}

std::map<std::string, size_t> retrieve(Runtime& rt, const std::string& kernel, DType t) {
  std::unordered_map<std::string, size_t> p;
  const clblast::StatusCode st = clblast::RetrieveParameters(rt.device().id, kernel, clblast_precision(t), p);
  if (st != clblast::StatusCode::kSuccess)
    throw GraphError("CLBlast has no parameters for kernel " + kernel + " (status " +
                     std::to_string(static_cast<int>(st)) + ")");
  return {p.begin(), p.end()};
}

}  // namespace

std::map<std::string, size_t> clblast_default_parameters(Runtime& rt, const std::string& kernel, DType t) {
  ClblastState& s = clblast_state();
  std::lock_guard<std::mutex> lock(s.mu);
  const std::string id = clblast_id(rt, kernel, t);
  if (auto it = s.original.find(id); it != s.original.end()) return it->second;
  return retrieve(rt, kernel, t);
}

void set_clblast_parameters(Runtime& rt, const std::string& kernel, DType t, const std::map<std::string, size_t>& p) {
  ClblastState& s = clblast_state();
  std::lock_guard<std::mutex> lock(s.mu);
  const std::string id = clblast_id(rt, kernel, t);
  // Nothing overridden yet, nothing to restore: CLBlast keeps its own.
  if (p.empty() && !s.current.count(id)) return;
  if (!s.original.count(id)) s.original[id] = retrieve(rt, kernel, t);
  const std::map<std::string, size_t>& use = p.empty() ? s.original[id] : p;
  if (auto it = s.current.find(id); it != s.current.end() && it->second == use) return;
  const std::unordered_map<std::string, size_t> u(use.begin(), use.end());
  const clblast::StatusCode st = clblast::OverrideParameters(rt.device().id, kernel, clblast_precision(t), u);
  if (st != clblast::StatusCode::kSuccess)
    throw GraphError("CLBlast refused the parameters for kernel " + kernel + " (status " +
                     std::to_string(static_cast<int>(st)) + "; it expects exactly the names RetrieveParameters gives)");
  s.current[id] = use;
}

void apply_clblast_tuning(Runtime& rt, DType t) {
  for (const std::string& kernel : clblast_tuned_kernels()) {
    const std::string key = clblast_tuning_key(kernel, t);
    const std::optional<nlohmann::json> choice = tuned_choice(rt, key);
    std::map<std::string, size_t> p;
    try {
      if (choice)
        for (const auto& [name, v] : choice->items()) p[name] = v.get<size_t>();
      // No entry: CLBlast's own parameters (those before a tuner's candidates).
      set_clblast_parameters(rt, kernel, t, p);
    } catch (const std::exception& e) {
      tuning_warning("tuning entry '" + key + "' of " + tuning_path(rt.cache_dir(), rt.device()) + ": " + e.what() +
                     "; ignored, CLBlast's own parameters are used");
    }
  }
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
