// clgraph_kernel_args <family.args> <family> <out.cl> <out.h>: from one
// family's declarations (tools/kernel_args/declaration.h), the OpenCL
// parameter lists that cmake/embed_kernels.cmake puts ahead of the family's
// source, and the host's argument structs (graph/kernel_args.h).
#include <fstream>
#include <iostream>
#include <sstream>
#include <stdexcept>

#include "tools/kernel_args/declaration.h"

namespace {

using clg::kernel_args::Declaration;
using clg::kernel_args::Param;

std::string read(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw std::runtime_error(path + ": cannot be read");
  std::ostringstream s;
  s << in.rdbuf();
  return s.str();
}

// Written only where the text changes, so that an edit of one family's
// declarations rebuilds only what includes them.
void write_if_changed(const std::string& path, const std::string& text) {
  {
    std::ifstream in(path, std::ios::binary);
    std::ostringstream old;
    if (in) old << in.rdbuf();
    if (in && old.str() == text) return;
  }
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out << text;
  if (!out) throw std::runtime_error(path + ": cannot be written");
}

std::string opencl_macros(const std::vector<Declaration>& decls, const std::string& source) {
  std::string out = "// Generated from " + source + " by tools/kernel_args/generate.cpp. Do not edit.\n";
  for (const Declaration& d : decls) {
    out += "#define CLG_PARAMS_" + d.name;
    for (size_t i = 0; i < d.params.size(); ++i)
      out += std::string(" \\\n  ") + clg::kernel_args::opencl_param(d.params[i]) + (i + 1 < d.params.size() ? "," : "");
    out += "\n";
  }
  return out;
}

// A comment naming the parameters that launch helpers pass around the
// struct's.
std::string supplied_note(const Declaration& d) {
  std::string before, after, *side = &before;
  for (const Param& p : d.params) {
    if (p.supplier.empty()) {
      side = &after;
      continue;
    }
    *side += (side->empty() ? "" : ", ") + p.name + " (" + p.supplier + ")";
  }
  std::string out;
  if (!before.empty()) out += "  // Passed ahead of these: " + before + ".\n";
  if (!after.empty()) out += "  // Passed after these: " + after + ".\n";
  return out;
}

std::string host_struct(const Declaration& d) {
  std::string fields, packs;
  bool takes_real = false;
  for (const Param& p : d.params) {
    if (!p.supplier.empty()) continue;
    const std::string field = p.kind == Param::Local ? p.name + "_bytes" : p.name;
    fields += "  Required<" + clg::kernel_args::host_field_type(p) + "> " + field + ";\n";
    packs += std::string(packs.empty() ? "" : ",\n            ") + clg::kernel_args::host_pack_expression(p);
    takes_real = takes_real || (p.kind == Param::Value && p.type == "real");
  }
  std::string kernels;
  for (const std::string& k : d.kernels) kernels += " " + k;
  std::string out = "// The arguments of" + kernels + ".\nstruct " + d.name + " {\n" + fields + supplied_note(d);
  out += std::string("  std::vector<KernelArg> pack(") + (takes_real ? "DType real_type" : "") + ") const {\n";
  out += "    return {" + packs + "};\n  }\n};\n\n";
  return out;
}

std::string host_header(const std::vector<Declaration>& decls, const std::string& source) {
  std::string out = "// Generated from " + source + " by tools/kernel_args/generate.cpp. Do not edit.\n";
  out += "#pragma once\n#include \"graph/kernel_args.h\"\n\nnamespace clg::kernel_args {\n\n";
  for (const Declaration& d : decls) out += host_struct(d);
  return out + "}  // namespace clg::kernel_args\n";
}

}  // namespace

int main(int argc, char** argv) {
  if (argc != 5) {
    std::cerr << "usage: clgraph_kernel_args <family.args> <family> <out.cl> <out.h>\n";
    return 2;
  }
  try {
    const std::string source = std::string("kernels/") + argv[2] + ".args";
    const std::vector<Declaration> decls = clg::kernel_args::parse_declarations(read(argv[1]), source);
    write_if_changed(argv[3], opencl_macros(decls, source));
    write_if_changed(argv[4], host_header(decls, source));
  } catch (const std::exception& e) {
    std::cerr << e.what() << "\n";
    return 1;
  }
  return 0;
}
