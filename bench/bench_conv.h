#pragma once
// `clgraph bench conv`: one convolution's forward, input-gradient and
// weight-gradient passes through the graph executor.

namespace clg::bench {

// Options: --n --c --k --h --w --kernel --stride [--padding P (default
// kernel/2)] [--mode zeros|reflect] [--bias] [--repeat R] [--device SEL]
// [--json]; argv[0] is the subcommand name. Prints per-pass time, GFLOP/s and
// share of the measured fp32 peak. Returns the process exit code.
int bench_conv_main(int argc, char** argv);

}  // namespace clg::bench
