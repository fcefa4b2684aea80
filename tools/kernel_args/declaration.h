#pragma once
// Kernel argument declarations: the one list of a kernel's parameters
// (kernels/<family>.args), from which tools/kernel_args/generate.cpp writes
// the OpenCL parameter list (CLG_PARAMS_<name>) and the host's argument
// struct (clg::kernel_args::<name>), and against which
// tests/test_kernel_signatures.cpp checks what the driver reports.
//
// A declaration is `name(parameters)`, optionally followed by one line
// `for kernel ...`: the kernels that take these parameters (a trailing `*`
// matches any suffix), by default the kernel `name` alone. The OpenCL source
// declares such a kernel `__kernel void kernel(CLG_PARAMS_name)`, the host
// fills in `kernel_args::name`. Parameters are separated by commas:
//   int rows              a value: const int rows (also uint, long, ulong,
//                         float, double, real, int2/4/8/16)
//   in real x             __global const real* restrict x
//   out real y            __global real* restrict y (written, and maybe read)
//   in unrestricted real x   the same without restrict (buffers that may alias)
//   local real tile       __local real* tile (the host passes its size)
// Semicolons split the list into runs; a run that starts with `helper:`
// holds parameters that launch helper supplies (launch_tiles appends cw and
// ch), which the host's struct leaves out. `#` starts a comment.
#include <string>
#include <vector>

namespace clg::kernel_args {

struct Param {
  enum Kind { Value, In, Out, Local } kind = Value;
  std::string type;  // a value's type, or a buffer's element type
  std::string name;
  bool restricted = true;  // buffers: declared restrict
  std::string supplier;    // the launch helper that passes it; empty: the host's struct
};

struct Declaration {
  std::string name;
  std::vector<Param> params;
  std::vector<std::string> kernels;  // names or prefix* patterns
  int line = 0;
};

// The declarations of one .args file; `file` names it in errors, which are
// std::runtime_error("file:line: what").
std::vector<Declaration> parse_declarations(const std::string& text, const std::string& file);

// Whether `kernel` takes the parameters of d.
bool declares(const Declaration& d, const std::string& kernel);

// The OpenCL spelling of p, and of d's whole list (what CLG_PARAMS_<name>
// expands to).
std::string opencl_param(const Param& p);
std::string opencl_param_list(const Declaration& d);

// The C++ type of the host struct's field for p.
std::string host_field_type(const Param& p);
// The expression that packs field `p.name` as a KernelArg.
std::string host_pack_expression(const Param& p);

}  // namespace clg::kernel_args
