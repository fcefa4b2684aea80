#pragma once
#include <map>
#include <string>

namespace clg {
// kernels/<family>.cl, embedded at build time (see cmake/embed_kernels.cmake).
const std::map<std::string, std::string>& embedded_kernel_sources();
// The build option that selects double precision for `real` (kernels/common.cl).
constexpr const char* kDoubleOption = "-DCLG_DOUBLE=1";
}  // namespace clg
