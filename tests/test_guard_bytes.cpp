// Guard bytes (CompileOptions::guard_bytes): a guarded executable plans its
// tensors apart with a known pattern between them, gives the same results
// as an unguarded one, and names the node and tensor when anything writes
// outside its outputs: an op past its output's end or before its start
// (through a test op that writes through the arena itself), the host
// between runs, or into the read-only slack of a parameter.
#include <algorithm>

#include "graph/op.h"
#include "op_test_util.h"

namespace clg::test {
namespace {

constexpr size_t kGuard = 256;

// Copies its input to its output, then writes `bytes` bytes of junk at
// `offset` bytes from the output's start through the buffer the output is
// a sub-buffer of: a kernel that writes past (or before) its output, in
// this executable only.
class WriteOutsideOutputOp : public OpDef {
 public:
  const char* name() const override { return "guard_test_write_outside"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(1);
    return {{c.shape(0), c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const size_t n = c.out().bytes();
    cl_mem out = c.out_buf();
    c.copy(c.in_buf(0), 0, out, 0, n);
    const int64_t offset = c.attrs().i("offset");
    const size_t count = static_cast<size_t>(c.attrs().i("bytes"));
    c.host("write outside the output", [out, offset, count](cl_command_queue q) {
      cl_mem parent = nullptr;
      size_t base = 0;
      clGetMemObjectInfo(out, CL_MEM_ASSOCIATED_MEMOBJECT, sizeof parent, &parent, nullptr);
      clGetMemObjectInfo(out, CL_MEM_OFFSET, sizeof base, &base, nullptr);
      ASSERT_NE(parent, nullptr) << "the output is no sub-buffer";
      const std::vector<unsigned char> junk(count, 0x3C);
      const size_t at = static_cast<size_t>(static_cast<int64_t>(base) + offset);
      ASSERT_EQ(clEnqueueWriteBuffer(q, parent, CL_TRUE, at, count, junk.data(), 0, nullptr, nullptr), CL_SUCCESS);
    });
  }
  bool differentiable() const override { return false; }
};
CLG_REGISTER_OP(new WriteOutsideOutputOp());

CompileOptions guarded(std::vector<Tensor> outputs, size_t guard = kGuard) {
  CompileOptions opts;
  opts.outputs = std::move(outputs);
  opts.guard_bytes = guard;
  return opts;
}

// relu -> the test op -> exp, on 15 floats (60 bytes: no multiple of the
// alignment, so the output's end lies inside its guard's first aligned block).
struct WriteOutsideProgram {
  Graph g{DType::F32};
  Tensor x, written, out;
  WriteOutsideProgram(int64_t offset, int64_t bytes) {
    x = g.input("x", {3, 5});
    written = g.apply1("guard_test_write_outside", {relu(x)}, {{"offset", offset}, {"bytes", bytes}});
    out = exp(written);
  }
};

std::string run_error(Executable& exe) {
  try {
    exe.run();
  } catch (const GraphError& e) {
    return e.what();
  }
  return "";
}

TEST(GuardBytes, AnOpWritingPastItsOutputIsNamed) {
  WriteOutsideProgram p(60, 4);
  StateStore store(runtime());
  Executable exe(runtime(), p.g, store, guarded({p.out}));
  exe.set_input(p.x, random_values(15, -1, 1, 1));
  const std::string error = run_error(exe);
  EXPECT_NE(error.find("op guard_test_write_outside"), std::string::npos) << error;
  EXPECT_NE(error.find("4 guard bytes after tensor '" + p.written.name() + "' [3,5] in the activation arena changed"), std::string::npos) << error;
  EXPECT_NE(error.find("(the nearest 0 bytes past its end)"), std::string::npos) << error;
}

TEST(GuardBytes, AnOpWritingBeforeItsOutputIsNamed) {
  WriteOutsideProgram p(-8, 8);
  StateStore store(runtime());
  Executable exe(runtime(), p.g, store, guarded({p.out}));
  exe.set_input(p.x, random_values(15, -1, 1, 1));
  const std::string error = run_error(exe);
  EXPECT_NE(error.find("op guard_test_write_outside"), std::string::npos) << error;
  EXPECT_NE(error.find("8 guard bytes before tensor '" + p.written.name() + "'"), std::string::npos) << error;
}

// The same op unguarded writes into padding nobody reads: only the guard
// check sees it.
TEST(GuardBytes, WithoutGuardsTheSameWriteGoesUnnoticed) {
  WriteOutsideProgram p(60, 4);
  StateStore store(runtime());
  Executable exe(runtime(), p.g, store, guarded({p.out}, 0));
  exe.set_input(p.x, random_values(15, -1, 1, 1));
  EXPECT_NO_THROW(exe.run());
}

TEST(GuardBytes, AHostWriteIntoAGuardBetweenRunsIsCaught) {
  Graph g(DType::F32);
  Tensor x = g.input("x", {7, 3});
  Tensor y = relu(x) + 1.0;
  StateStore store(runtime());
  Executable exe(runtime(), g, store, guarded({y}));
  exe.set_input(x, random_values(21, -1, 1, 2));
  ASSERT_NO_THROW(exe.run());
  cl_mem view = exe.buffer(y), arena = nullptr;
  size_t base = 0;
  ASSERT_EQ(clGetMemObjectInfo(view, CL_MEM_ASSOCIATED_MEMOBJECT, sizeof arena, &arena, nullptr), CL_SUCCESS);
  ASSERT_EQ(clGetMemObjectInfo(view, CL_MEM_OFFSET, sizeof base, &base, nullptr), CL_SUCCESS);
  const float junk = 1.0f;
  runtime().write(arena, base + 21 * sizeof(float) + 12, sizeof junk, &junk, "a guard");
  const std::string error = run_error(exe);
  EXPECT_NE(error.find("between runs, the host or another executable"), std::string::npos) << error;
  EXPECT_NE(error.find("after tensor '" + y.name() + "'"), std::string::npos) << error;
}

TEST(GuardBytes, AWriteIntoTheReadSlackOfAParameterIsCaught) {
  Graph g(DType::F32);
  Tensor p = g.param("weights", {7}, Init::uniform(-1, 1, 3));
  Tensor y = p * 2.0;
  StateStore store(runtime());
  Executable exe(runtime(), g, store, guarded({y}));
  ASSERT_NO_THROW(exe.run());
  cl_mem block = nullptr;
  ASSERT_EQ(clGetMemObjectInfo(store.slack_buffer("weights").mem(), CL_MEM_ASSOCIATED_MEMOBJECT, sizeof block, &block,
                               nullptr),
            CL_SUCCESS);
  const float junk = 1.0f;
  runtime().write(block, kReadSlackBytes - sizeof junk, sizeof junk, &junk, "read slack");
  const std::string error = run_error(exe);
  EXPECT_NE(error.find("of the " + std::to_string(kReadSlackBytes) + " read-only bytes before 'weights' changed"),
            std::string::npos)
      << error;
}

// A few ops of different kernels: guarded and unguarded results agree, and
// the guarded plan keeps at least the guard between any two tensors.
TEST(GuardBytes, GuardedPlansKeepTensorsApartAndChangeNoResult) {
  Graph g(DType::F32);
  Tensor a = g.input("a", {5, 7}), b = g.input("b", {7, 3});
  Tensor out = sum(relu(matmul(a, b)) * 0.5 + 1.0, {1});
  const auto va = random_values(35, -1, 1, 4), vb = random_values(21, -1, 1, 5);
  std::vector<double> results[2];
  for (size_t guard : {size_t{0}, kGuard}) {
    StateStore store(runtime());
    Executable exe(runtime(), g, store, guarded({out}, guard));
    exe.set_input(a, va);
    exe.set_input(b, vb);
    exe.run();
    results[guard ? 1 : 0] = exe.read(out);
    if (!guard) continue;
    const MemoryPlan& plan = exe.plan();
    EXPECT_GE(plan.guard_bytes, kGuard);
    std::vector<std::pair<int64_t, int>> placed;
    for (size_t id = 0; id < plan.arena_offset.size(); ++id)
      if (plan.arena_offset[id] >= 0) placed.emplace_back(plan.arena_offset[id], static_cast<int>(id));
    std::sort(placed.begin(), placed.end());
    ASSERT_GE(placed.size(), 4u);
    EXPECT_GE(placed.front().first, static_cast<int64_t>(plan.guard_bytes));
    for (size_t k = 0; k + 1 < placed.size(); ++k)
      EXPECT_GE(placed[k + 1].first - placed[k].first - static_cast<int64_t>(g.tensor(placed[k].second).bytes()),
                static_cast<int64_t>(plan.guard_bytes));
  }
  EXPECT_EQ(results[0], results[1]);
}

}  // namespace
}  // namespace clg::test
