#pragma once
// Every OpenCL call goes through CLG_CHECK so that a failure names the OpenCL
// error and the operation (kernel, op or API call) that raised it.
#include <CL/cl.h>

#include <stdexcept>
#include <string>

namespace clg {

const char* cl_error_name(cl_int code);

class ClError : public std::runtime_error {
 public:
  ClError(cl_int code, const std::string& what_failed);
  cl_int code() const { return code_; }

 private:
  cl_int code_;
};

// Raised for invalid user input that is not an OpenCL failure (bad device
// selector, unreadable file, ...).
class Error : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

[[noreturn]] void throw_cl_error(cl_int code, const std::string& what_failed);

inline void cl_check(cl_int code, const char* call, const std::string& context) {
  if (code != CL_SUCCESS) throw_cl_error(code, context.empty() ? std::string(call) : std::string(call) + " (" + context + ")");
}

}  // namespace clg

#define CLG_CHECK(call, context) ::clg::cl_check((call), #call, (context))
