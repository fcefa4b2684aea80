// Every kernel's parameters as the driver reports them (clGetKernelArgInfo)
// against its declaration in kernels/<family>.args, from which the OpenCL
// parameter lists and the host's argument structs are generated
// (tools/kernel_args); and every kernel in kernels/ declared.
#include <gtest/gtest.h>

#include <cstdlib>
#include <cstring>
#include <fstream>
#include <map>
#include <regex>
#include <set>
#include <sstream>
#include <string>
#include <vector>

#include "graph/op.h"
#include "kernel_args/activation.h"
#include "runtime/kernel_sources.h"
#include "tests/op_test_util.h"
#include "tools/kernel_args/declaration.h"

namespace clg {
namespace {

using kernel_args::Declaration;
using kernel_args::Param;

// The builds of a family that together compile each of its kernels, and
// each specialised form of one (build constants the host sets with -D);
// other families build with no options. Each is also built in double
// precision where the device has fp64.
const std::map<std::string, std::vector<std::string>> kBuilds = {
    {"loss", {"", "-DAUTOMASK_KI=1 -DAUTOMASK_KR=3"}},
    // conv.cl's variant kernels compile under their tile constants, each
    // family of them in a build of its own (the generic builds' options).
    {"conv",
     {"", "-DKB=8 -DPX=3", "-DFKV=2 -DFP=6", "-DPKB=4 -DPX=2", "-DWKB=4 -DWCB=6",
      "-DTKV=4 -DTCB=6 -DTT=9 -DTTP=1"}},
    {"gemm", {"", "-DGEMM_K=64 -DGEMM_AK=64 -DTM=4"}},
    {"pool", {"-DPOOL_K=3 -DPOOL_S=2 -DPOOL_P=1"}},
};

std::string source_path(const std::string& relative) {
  const char* dir = std::getenv("CLGRAPH_SOURCE_DIR");
  return std::string(dir ? dir : CLGRAPH_TEST_SOURCE_DIR) + "/" + relative;
}

std::string read_text(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  std::ostringstream s;
  s << in.rdbuf();
  return s.str();
}

bool has_declarations(const std::string& family) {
  return std::ifstream(source_path("kernels/" + family + ".args")).good();
}

std::vector<Declaration> declarations_of(const std::string& family) {
  const std::string file = "kernels/" + family + ".args";
  return kernel_args::parse_declarations(read_text(source_path(file)), file);
}

std::vector<std::string> declared_families() {
  std::vector<std::string> out;
  for (const auto& [family, text] : embedded_kernel_sources())
    if (family != "common") out.push_back(family);
  return out;
}

// A family's program as the runtime assembles it (kernels/common.cl first),
// built with the driver's argument information kept.
class Program {
 public:
  Program(const std::string& family, const std::string& options) {
    Runtime& rt = test::runtime();
    const auto& srcs = embedded_kernel_sources();
    const std::string source = srcs.at("common") + "\n#line 1\n" + srcs.at(family);
    const char* text = source.c_str();
    cl_int err = CL_SUCCESS;
    program_ = clCreateProgramWithSource(rt.context(), 1, &text, nullptr, &err);
    if (err != CL_SUCCESS) throw std::runtime_error("clCreateProgramWithSource: " + std::to_string(err));
    const std::string all = options + " -cl-kernel-arg-info";
    cl_device_id dev = rt.device().id;
    if (clBuildProgram(program_, 1, &dev, all.c_str(), nullptr, nullptr) != CL_SUCCESS) {
      size_t n = 0;
      clGetProgramBuildInfo(program_, dev, CL_PROGRAM_BUILD_LOG, 0, nullptr, &n);
      std::string log(n, '\0');
      clGetProgramBuildInfo(program_, dev, CL_PROGRAM_BUILD_LOG, n, log.data(), nullptr);
      throw std::runtime_error("kernels/" + family + ".cl [" + options + "] does not build:\n" + log);
    }
  }
  ~Program() { clReleaseProgram(program_); }
  Program(const Program&) = delete;
  Program& operator=(const Program&) = delete;

  std::vector<std::string> kernel_names() const {
    size_t n = 0;
    clGetProgramInfo(program_, CL_PROGRAM_KERNEL_NAMES, 0, nullptr, &n);
    std::string names(n, '\0');
    clGetProgramInfo(program_, CL_PROGRAM_KERNEL_NAMES, n, names.data(), nullptr);
    names.resize(names.find('\0') == std::string::npos ? names.size() : names.find('\0'));
    std::vector<std::string> out;
    std::istringstream is(names);
    for (std::string name; std::getline(is, name, ';');)
      if (!name.empty()) out.push_back(name);
    return out;
  }

  cl_kernel kernel(const std::string& name) const {
    cl_int err = CL_SUCCESS;
    cl_kernel k = clCreateKernel(program_, name.c_str(), &err);
    if (err != CL_SUCCESS) throw std::runtime_error("clCreateKernel " + name + ": " + std::to_string(err));
    return k;
  }

 private:
  cl_program program_ = nullptr;
};

std::string arg_string(cl_kernel k, cl_uint i, cl_kernel_arg_info what) {
  size_t n = 0;
  if (clGetKernelArgInfo(k, i, what, 0, nullptr, &n) != CL_SUCCESS) return "(not reported)";
  std::string s(n, '\0');
  clGetKernelArgInfo(k, i, what, n, s.data(), nullptr);
  while (!s.empty() && s.back() == '\0') s.pop_back();
  return s;
}

// The type names a driver may report for p: `real` as its typedef or as the
// build's float or double.
std::set<std::string> type_names(const Param& p, bool double_precision) {
  const std::string pointer = p.kind == Param::Value ? "" : "*";
  std::set<std::string> out = {p.type + pointer};
  if (p.type.rfind("real", 0) == 0)
    out.insert((double_precision ? "double" : "float") + p.type.substr(4) + pointer);
  return out;
}

cl_kernel_arg_address_qualifier address_of(const Param& p) {
  if (p.kind == Param::Value) return CL_KERNEL_ARG_ADDRESS_PRIVATE;
  return p.kind == Param::Local ? CL_KERNEL_ARG_ADDRESS_LOCAL : CL_KERNEL_ARG_ADDRESS_GLOBAL;
}

// const and restrict of a buffer's pointer (values' own const is not
// reported alike by every driver, and makes no difference to the host).
cl_kernel_arg_type_qualifier pointer_qualifiers_of(const Param& p) {
  cl_kernel_arg_type_qualifier q = CL_KERNEL_ARG_TYPE_NONE;
  if (p.kind == Param::In) q |= CL_KERNEL_ARG_TYPE_CONST;
  if ((p.kind == Param::In || p.kind == Param::Out) && p.restricted) q |= CL_KERNEL_ARG_TYPE_RESTRICT;
  return q;
}

// What differs between kernel k and declaration d, one line each; empty
// where they agree.
std::vector<std::string> mismatches(cl_kernel k, const Declaration& d, bool double_precision) {
  std::vector<std::string> out;
  cl_uint n = 0;
  clGetKernelInfo(k, CL_KERNEL_NUM_ARGS, sizeof n, &n, nullptr);
  if (n != d.params.size())
    out.push_back("takes " + std::to_string(n) + " arguments, declared " + std::to_string(d.params.size()));
  for (cl_uint i = 0; i < n && i < d.params.size(); ++i) {
    const Param& p = d.params[i];
    const std::string where = "argument " + std::to_string(i) + " (declared " + p.name + "): ";
    const std::string name = arg_string(k, i, CL_KERNEL_ARG_NAME);
    const std::string type = arg_string(k, i, CL_KERNEL_ARG_TYPE_NAME);
    cl_kernel_arg_address_qualifier address = 0;
    cl_kernel_arg_type_qualifier qualifiers = 0;
    clGetKernelArgInfo(k, i, CL_KERNEL_ARG_ADDRESS_QUALIFIER, sizeof address, &address, nullptr);
    clGetKernelArgInfo(k, i, CL_KERNEL_ARG_TYPE_QUALIFIER, sizeof qualifiers, &qualifiers, nullptr);
    // PoCL reports a parameter named like an OpenCL built-in (step) with
    // the prefix _cl_.
    if (name != p.name && name != "_cl_" + p.name) out.push_back(where + "named " + name);
    if (!type_names(p, double_precision).count(type)) out.push_back(where + "of type " + type + ", declared " + p.type);
    if (address != address_of(p)) out.push_back(where + "in another address space");
    const cl_kernel_arg_type_qualifier pointer_bits = CL_KERNEL_ARG_TYPE_CONST | CL_KERNEL_ARG_TYPE_RESTRICT;
    if (p.kind != Param::Value && (qualifiers & pointer_bits) != pointer_qualifiers_of(p))
      out.push_back(where + "const or restrict differ from its declaration");
  }
  return out;
}

std::string joined(const std::vector<std::string>& lines) {
  std::string out;
  for (const auto& l : lines) out += "\n  " + l;
  return out;
}

std::vector<std::pair<std::string, bool>> builds_of(const std::string& family) {
  std::vector<std::pair<std::string, bool>> out;
  auto listed = kBuilds.find(family);
  const std::vector<std::string> options = listed != kBuilds.end() ? listed->second : std::vector<std::string>{""};
  for (const auto& o : options) {
    out.emplace_back(o, false);
    if (test::device_has_fp64()) out.emplace_back(o + " -DCLG_DOUBLE=1", true);
  }
  return out;
}

// Checks every kernel of one build of `family`; adds the declarations used.
void check_build(const std::string& family, const std::string& options, bool double_precision,
                 const std::vector<Declaration>& decls, std::set<std::string>* used) {
  Program program(family, options);
  for (const std::string& kernel : program.kernel_names()) {
    std::vector<const Declaration*> matching;
    for (const Declaration& d : decls)
      if (kernel_args::declares(d, kernel)) matching.push_back(&d);
    const std::string what = "kernel " + kernel + " of kernels/" + family + ".cl [" + options + "]";
    if (matching.size() != 1) {
      ADD_FAILURE() << what << " has " << matching.size() << " declarations in kernels/" << family << ".args";
      continue;
    }
    used->insert(matching[0]->name);
    cl_kernel k = program.kernel(kernel);
    const std::vector<std::string> diff = mismatches(k, *matching[0], double_precision);
    clReleaseKernel(k);
    EXPECT_TRUE(diff.empty()) << what << " against " << matching[0]->name << " (kernels/" << family
                              << ".args:" << matching[0]->line << "):" << joined(diff);
  }
}

TEST(KernelSignatures, EveryKernelTakesTheParametersItsDeclarationLists) {
  for (const std::string& family : declared_families()) {
    SCOPED_TRACE("kernels/" + family + ".cl");
    ASSERT_TRUE(has_declarations(family)) << "kernels/" << family << ".cl has no kernels/" << family << ".args";
    const std::vector<Declaration> decls = declarations_of(family);
    std::set<std::string> used;
    for (const auto& [options, double_precision] : builds_of(family))
      check_build(family, options, double_precision, decls, &used);
    for (const Declaration& d : decls)
      EXPECT_TRUE(used.count(d.name)) << "kernels/" << family << ".args:" << d.line << ": " << d.name
                                      << " declares no kernel of any build the test makes";
  }
}

// Every `__kernel` of a declared family reads its parameters from one of
// the family's declarations, whichever builds compile it; the families not
// declared yet have no declarations.
TEST(KernelSignatures, EveryKernelInTheSourcesIsDeclared) {
  const std::regex kernel_head(R"(__kernel\s+void\s+(CLG_VARIANT_KERNEL\(\w+\)|[A-Za-z0-9_#]+)\s*\(([^)]*)\))");
  for (const auto& [family, text] : embedded_kernel_sources()) {
    if (family == "common") continue;
    std::set<std::string> names;
    for (const Declaration& d : declarations_of(family)) names.insert(d.name);
    const std::string source = read_text(source_path("kernels/" + family + ".cl"));
    int kernels = 0;
    for (std::sregex_iterator it(source.begin(), source.end(), kernel_head), end; it != end; ++it, ++kernels) {
      const std::string params = std::regex_replace((*it)[2].str(), std::regex(R"(\s+)"), "");
      const bool declared = params.rfind("CLG_PARAMS_", 0) == 0 && names.count(params.substr(11));
      EXPECT_TRUE(declared) << "kernels/" << family << ".cl: " << (*it)[1] << " takes (" << (*it)[2]
                            << "), not CLG_PARAMS_ of a declaration in kernels/" << family << ".args";
    }
    EXPECT_GT(kernels, 0) << "kernels/" << family << ".cl";
  }
}

// A merged program (runtime/runtime.h) holds several families, each with
// its parameter lists ahead of it: a name declared in two families would
// redefine the first's CLG_PARAMS_ macro.
TEST(KernelSignatures, DeclarationNamesAreUniqueAcrossFamilies) {
  std::map<std::string, std::string> family_of;
  for (const std::string& family : declared_families())
    for (const Declaration& d : declarations_of(family)) {
      auto [it, added] = family_of.emplace(d.name, family);
      EXPECT_TRUE(added) << d.name << " is declared in kernels/" << it->second << ".args and kernels/" << family
                         << ".args";
    }
}

// The comparison finds what a wrong declaration gets wrong, so that the
// tests above can fail.
TEST(KernelSignatures, AWrongDeclarationIsReported) {
  Program program("activation", "");
  cl_kernel k = program.kernel("softmax_forward");
  auto diff = [&](const std::string& decl) {
    return joined(mismatches(k, kernel_args::parse_declarations(decl, "test").at(0), false));
  };
  EXPECT_EQ(diff("softmax_forward(int rows, int L, int inner, int log_mode, in real x, out real y)"), "");
  EXPECT_NE(diff("softmax_forward(int rows, int L, int inner, int log_mode, out real y, in real x)")
                .find("argument 4 (declared y): named x"),
            std::string::npos);
  EXPECT_NE(diff("softmax_forward(int rows, int L, int inner, int log_mode, in real x)").find("takes 6 arguments, declared 5"),
            std::string::npos);
  EXPECT_NE(diff("softmax_forward(int rows, int L, int inner, real log_mode, in real x, out real y)")
                .find("of type int, declared real"),
            std::string::npos);
  EXPECT_NE(diff("softmax_forward(int rows, int L, int inner, int log_mode, local real x, out real y)")
                .find("in another address space"),
            std::string::npos);
  EXPECT_NE(diff("softmax_forward(int rows, int L, int inner, int log_mode, in unrestricted real x, out real y)")
                .find("const or restrict differ"),
            std::string::npos);
  EXPECT_NE(diff("softmax_forward(int rows, int L, int inner, int log_mode, out real x, out real y)")
                .find("const or restrict differ"),
            std::string::npos);
  clReleaseKernel(k);
}

TEST(KernelSignatures, MalformedDeclarationsAreRefusedWithTheirLine) {
  auto error = [](const std::string& text) {
    try {
      kernel_args::parse_declarations(text, "kernels/x.args");
    } catch (const std::runtime_error& e) {
      return std::string(e.what());
    }
    return std::string("(accepted)");
  };
  EXPECT_EQ(error("a(int n)\n\nb(int n"), "kernels/x.args:3: b: no closing parenthesis");
  EXPECT_EQ(error("a(int n, bool b)"), "kernels/x.args:1: a: `bool` is no value type a kernel takes here");
  EXPECT_EQ(error("a(int n, in real)"), "kernels/x.args:1: a: ` in real` is not `[in|out|local] [unrestricted] type name`");
  EXPECT_EQ(error("a(int n)\na(int m)"), "kernels/x.args:2: a is declared twice (line 1)");
  EXPECT_EQ(error("a(int n, in real n)"), "kernels/x.args:1: a: two parameters named n");
  EXPECT_EQ(error("a(int n; int m)"),
            "kernels/x.args:1: a: only one run of parameters is the host's, the others name their launch helper");
  EXPECT_EQ(error("a(int n) for"), "kernels/x.args:1: a: `for` names no kernel");
}

// The host's struct packs the declared parameters in order, leaving out
// those a launch helper passes, and the launch-time check accepts them.
TEST(KernelSignatures, AnArgumentStructPacksInDeclarationOrder) {
  Program program("activation", "");
  cl_kernel k = program.kernel("softmax_forward");
  cl_mem x = reinterpret_cast<cl_mem>(0x10), y = reinterpret_cast<cl_mem>(0x20);
  const std::vector<KernelArg> args =
      kernel_args::softmax_forward{.rows = 2, .L = 3, .inner = 4, .log_mode = 1, .x = x, .y = y}.pack();
  ASSERT_EQ(args.size(), 6u);
  EXPECT_EQ(args[4].kind, KernelArg::Mem);
  EXPECT_EQ(args[4].mem, x);
  EXPECT_EQ(args[5].mem, y);
  int log_mode = 0;
  std::memcpy(&log_mode, args[3].value.data(), sizeof log_mode);
  EXPECT_EQ(log_mode, 1);
  EXPECT_NO_THROW(check_kernel_signature(k, args, "softmax_forward"));
  clReleaseKernel(k);
}

}  // namespace
}  // namespace clg
