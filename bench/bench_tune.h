#pragma once
// `clgraph bench tune`: the per-device tuner (graph/tuner.h).

#include "app/cli.h"

namespace clg::bench {

// Its options (`clgraph options` lists them). The main parses them from
// argv after argv[0], the subcommand name, prints each candidate's time,
// GFLOP/s and share of the measured fp32 peak, caches the winners and
// returns the process exit code.
cli::Args bench_tune_args();
int bench_tune_main(int argc, char** argv);

}  // namespace clg::bench
