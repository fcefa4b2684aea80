#pragma once
// What the generated argument structs (build/generated/kernel_args/
// <family>.h, from kernels/<family>.args by tools/kernel_args/generate.cpp)
// are made of. A call site fills one in with designated initialisers,
//   c.launch(k, global, local, kernel_args::softmax_forward{.rows = r, ..., .y = out}.pack());
// and the compiler refuses a misspelt or misordered field, and through
// Required a missing one: pack() then gives the kernel's arguments in the
// order its parameter list declares them.
#include <CL/cl.h>

#include <cstdint>
#include <vector>

#include "graph/op.h"

namespace clg::kernel_args {

// A field that must be given: without a default constructor an aggregate
// initialiser that leaves it out does not compile. It converts from what a
// function parameter of type T would take, so call sites pass what they
// passed to KernelArg's constructors.
template <typename T>
struct Required {
  Required(T v) : value(v) {}  // NOLINT(google-explicit-constructor): implicit by design
  T value;
};

}  // namespace clg::kernel_args
