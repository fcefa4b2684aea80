#pragma once
// `clgraph bench conv`: one convolution's forward, input-gradient and
// weight-gradient passes through the graph executor.

#include "app/cli.h"

namespace clg::bench {

// Its options (`clgraph options` lists them). The main parses them from
// argv after argv[0], the subcommand name, prints per-pass time, GFLOP/s and
// share of the measured fp32 peak, and returns the process exit code.
cli::Args bench_conv_args();
int bench_conv_main(int argc, char** argv);

}  // namespace clg::bench
