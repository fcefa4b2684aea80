#pragma once
// `clgraph bench losses`: the view-synthesis and loss ops of one MonoIndoor++
// scale (warp, SSIM, photometric error, smoothness) at the training shape,
// forward and backward, in GB/s against the machine's measured streaming
// bandwidth (an OpenCL triad kernel), with the fp32 FMA peak alongside.

#include "app/cli.h"

namespace clg {
class Runtime;
}

namespace clg::bench {

// Its options (`clgraph options` lists them).
cli::Args bench_losses_args();
// Parses bench_losses_args() from argv and runs; returns the process exit code.
int bench_losses_main(int argc, char** argv);

// Best-of-five OpenCL triad (a = b + s c over float4, three 64 MiB arrays)
// on the runtime's device, in GB/s counting bytes read plus written.
double measure_stream_bandwidth_gbs(Runtime& rt);

}  // namespace clg::bench
