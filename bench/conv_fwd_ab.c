// A/B timing of the conv_fwd kernel (kernels/conv.cl) from two source
// trees, in one process, launches alternated: on a shared machine whose
// speed drifts by 30% within a minute, the two versions then see the same
// drift, and the minimum over rounds compares them. The outputs of the two
// versions are compared too (bit for bit: a store or tiling change must not
// move a value).
//
//   gcc -O2 -o /tmp/conv_fwd_ab bench/conv_fwd_ab.c -lOpenCL
//   /tmp/conv_fwd_ab OLD_TREE NEW_TREE N C K H W KERNEL STRIDE [ROUNDS [t]]
//
// OLD_TREE and NEW_TREE are checkouts (a `git worktree` of the base commit
// and this one). The conv is KERNEL x KERNEL with padding KERNEL/2 and no
// bias, tiled as graph/ops/conv.cpp plans it for conv_fwd (8 output channels
// x PX vectors of 16 pixels), or with a last argument t for conv_fwd_t (2
// vectors of 16 output channels x FP pixels of a row); it times the kernel
// alone, on an input already gathered (random values), 5 launches per round.
// Its argument lists follow the kernels' (checked at start).
#define CL_TARGET_OPENCL_VERSION 120
#include <CL/cl.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

// The argument lists below follow graph/ops/conv.cpp's; a kernel that takes
// another number of arguments stops the run instead of reading garbage.
static void check_arg_count(cl_kernel k, cl_uint expected) {
  cl_uint n = 0;
  clGetKernelInfo(k, CL_KERNEL_NUM_ARGS, sizeof n, &n, NULL);
  if (n != expected) {
    fprintf(stderr, "the kernel takes %u arguments, this program passes %u: update it from graph/ops/conv.cpp\n", n,
            expected);
    exit(1);
  }
}

static char* read_tree_source(const char* tree) {
  const char* files[2] = {"kernels/common.cl", "kernels/conv.cl"};
  size_t total = 0;
  char* out = NULL;
  for (int i = 0; i < 2; ++i) {
    char path[4096];
    snprintf(path, sizeof path, "%s/%s", tree, files[i]);
    FILE* f = fopen(path, "rb");
    if (!f) {
      fprintf(stderr, "cannot open %s\n", path);
      exit(2);
    }
    fseek(f, 0, SEEK_END);
    long n = ftell(f);
    rewind(f);
    out = realloc(out, total + (size_t)n + 2);
    if (fread(out + total, 1, (size_t)n, f) != (size_t)n) exit(2);
    total += (size_t)n;
    out[total++] = '\n';
    fclose(f);
  }
  out[total] = 0;
  return out;
}

static double now_s(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return (double)t.tv_sec + 1e-9 * (double)t.tv_nsec;
}

static int cmp_double(const void* a, const void* b) {
  double x = *(const double*)a, y = *(const double*)b;
  return x < y ? -1 : x > y;
}

static void check(cl_int e, const char* what) {
  if (e != CL_SUCCESS) {
    fprintf(stderr, "%s: OpenCL error %d\n", what, e);
    exit(1);
  }
}

int main(int argc, char** argv) {
  if (argc < 10) {
    fprintf(stderr, "usage: %s OLD_TREE NEW_TREE N C K H W KERNEL STRIDE [ROUNDS [t]]\n", argv[0]);
    return 2;
  }
  int N = atoi(argv[3]), C = atoi(argv[4]), K = atoi(argv[5]), H = atoi(argv[6]), W = atoi(argv[7]);
  int KH = atoi(argv[8]), S = atoi(argv[9]), rounds = argc > 10 ? atoi(argv[10]) : 30;
  int lanes = argc > 11 && strcmp(argv[11], "t") == 0;
  if (rounds < 1 || rounds > 1000 || N < 1 || C < 1 || K < 1 || KH < 1 || S < 1) return 2;
  int pad = KH / 2, Hp = H + 2 * pad, Wp = W + 2 * pad;
  int Hout = (Hp - KH) / S + 1, Wout = (Wp - KH) / S + 1;
  int Hq = (Hp + S - 1) / S, Wq = (Wp + S - 1) / S, ph = S < KH ? S : KH;
  int plane = Hq * Wq, KB = 8;
  long flat = (long)Hout * Wq, lanes3 = (flat + 47) / 48 * 48, lanes2 = (flat + 31) / 32 * 32;
  int PX = (double)lanes3 <= 1.1 * (double)lanes2 ? 3 : 2;
  int ntiles = (int)((flat + 16 * PX - 1) / (16 * PX));
  // conv_fwd_t: the pixel tile of a row that wastes the fewest computed
  // pixels, the longer one on ties (use_lanes_kernel's choice).
  int FP = 10, best = 1 << 30;
  for (int fp = 12; fp >= 6; fp -= 2) {
    int waste = (Wout + fp - 1) / fp * fp - Wout;
    if (waste < best) best = waste, FP = fp;
  }
  if (lanes) KB = 32;
  int nkb = (K + KB - 1) / KB, row_tiles = (Wout + FP - 1) / FP;
  int taps_s = KH == 1 ? 1 : S;  // a single tap builds as stride 1 (tap_options)
  char opts[256];
  if (lanes)
    snprintf(opts, sizeof opts, "-DFKV=2 -DFP=%d -DKH=%d -DKW=%d -DSTRIDE=%d -DPHY=%d -DPHX=%d", FP, KH, KH, taps_s,
             ph, ph);
  else
    snprintf(opts, sizeof opts, "-DKB=%d -DPX=%d -DKH=%d -DKW=%d -DSTRIDE=%d -DPHY=%d -DPHX=%d", KB, PX, KH, KH,
             taps_s, ph, ph);

  cl_platform_id platform;
  cl_device_id dev;
  cl_int e = clGetPlatformIDs(1, &platform, NULL);
  check(e, "clGetPlatformIDs");
  check(clGetDeviceIDs(platform, CL_DEVICE_TYPE_ALL, 1, &dev, NULL), "clGetDeviceIDs");
  cl_context ctx = clCreateContext(NULL, 1, &dev, NULL, NULL, &e);
  check(e, "clCreateContext");
  cl_command_queue q = clCreateCommandQueue(ctx, dev, 0, &e);
  check(e, "clCreateCommandQueue");
  cl_kernel k[2];
  for (int i = 0; i < 2; ++i) {
    const char* src = read_tree_source(argv[1 + i]);
    cl_program prog = clCreateProgramWithSource(ctx, 1, &src, NULL, &e);
    check(e, "clCreateProgramWithSource");
    if (clBuildProgram(prog, 1, &dev, opts, NULL, NULL) != CL_SUCCESS) {
      static char log[1 << 20];
      clGetProgramBuildInfo(prog, dev, CL_PROGRAM_BUILD_LOG, sizeof log, log, NULL);
      fprintf(stderr, "build of %s failed:\n%s\n", argv[1 + i], log);
      return 1;
    }
    k[i] = clCreateKernel(prog, lanes ? "conv_fwd_t" : "conv_fwd", &e);
    check(e, "clCreateKernel");
  }
  size_t nx = (size_t)N * C * ph * ph * plane + 8192, nw = (size_t)nkb * KB * C * KH * KH;
  size_t no = (size_t)N * K * Hout * Wout;
  float* hx = malloc(nx * sizeof(float));
  float* hw = malloc(nw * sizeof(float));
  for (size_t i = 0; i < nx; ++i) hx[i] = (float)((i * 2654435761u) % 1000) / 1000.f - 0.5f;
  for (size_t i = 0; i < nw; ++i) hw[i] = (float)((i * 40503u) % 1000) / 1000.f - 0.5f;
  cl_mem bx = clCreateBuffer(ctx, CL_MEM_READ_WRITE | CL_MEM_COPY_HOST_PTR, nx * sizeof(float), hx, &e);
  check(e, "input buffer");
  cl_mem bw = clCreateBuffer(ctx, CL_MEM_READ_WRITE | CL_MEM_COPY_HOST_PTR, nw * sizeof(float), hw, &e);
  check(e, "weight buffer");
  cl_mem bo[2];
  for (int i = 0; i < 2; ++i) {
    bo[i] = clCreateBuffer(ctx, CL_MEM_READ_WRITE, no * sizeof(float), NULL, &e);
    check(e, "output buffer");
  }
  int zero = 0, one = 1;
  // The tap geometry a generic build reads (ignored by these specialised
  // ones) and, for conv_fwd, a direct build's image height and pads
  // (ignored without -DDIRECT).
  int taps[5] = {KH, KH, taps_s, ph, ph};
  for (int i = 0; i < 2 && !lanes; ++i) {
    // C, K, Hout, Wout, Wq, plane, ntiles, xoff, xq, wp, bias, has_bias,
    // Hfull, Wfull, osy, osx, ooff, weights_outer, kb_per_item, out, taps
    // (5), direct_h, direct_pad_t, direct_pad_l, zero_gaps
    const void* vals[29] = {&C,       &K,       &Hout,    &Wout,    &Wq,      &plane, &ntiles, &zero, &bx,   &bw,
                            &bw,      &zero,    &Hout,    &Wout,    &one,     &one,   &zero,   &zero, &one,  &bo[i],
                            &taps[0], &taps[1], &taps[2], &taps[3], &taps[4], &H,     &pad,    &pad,  &zero};
    check_arg_count(k[i], 29);
    for (cl_uint a = 0; a < 29; ++a) {
      size_t size = (a == 8 || a == 9 || a == 10 || a == 19) ? sizeof(cl_mem) : sizeof(int);
      check(clSetKernelArg(k[i], a, size, vals[a]), "clSetKernelArg");
    }
  }
  for (int i = 0; i < 2 && lanes; ++i) {
    // C, K, Hout, Wout, Wq, plane, xoff, xq, wp, bias, has_bias, Hfull,
    // Wfull, osy, osx, ooff, out, taps (5), direct_h, direct_pad_t,
    // direct_pad_l, direct_stride, zero_gaps
    const void* vals[27] = {&C,       &K,       &Hout,    &Wout,    &Wq,      &plane, &zero, &bx,   &bw,
                            &bw,      &zero,    &Hout,    &Wout,    &one,     &one,   &zero, &bo[i], &taps[0],
                            &taps[1], &taps[2], &taps[3], &taps[4], &H,       &pad,   &pad,  &one,  &zero};
    check_arg_count(k[i], 27);
    for (cl_uint a = 0; a < 27; ++a) {
      size_t size = (a == 7 || a == 8 || a == 9 || a == 16) ? sizeof(cl_mem) : sizeof(int);
      check(clSetKernelArg(k[i], a, size, vals[a]), "clSetKernelArg");
    }
  }
  size_t global[3] = {(size_t)nkb, (size_t)ntiles, (size_t)N}, local[3] = {1, 1, 1};
  if (lanes) global[0] = (size_t)row_tiles, global[1] = (size_t)N * Hout, global[2] = (size_t)nkb;
  const int launches = 5;
  double* t[2] = {malloc(sizeof(double) * rounds), malloc(sizeof(double) * rounds)};
  // The first launch includes PoCL's code generation for this work-group
  // size (with an empty POCL_CACHE_DIR, what the kernel costs a cold start).
  double first[2];
  for (int i = 0; i < 2; ++i) {
    double t0 = now_s();
    check(clEnqueueNDRangeKernel(q, k[i], 3, NULL, global, local, 0, NULL, NULL), "warm-up");
    clFinish(q);
    first[i] = now_s() - t0;
  }
  for (int r = 0; r < rounds; ++r)
    for (int s = 0; s < 2; ++s) {
      int i = (r & 1) ? 1 - s : s;  // who goes first alternates
      double t0 = now_s();
      for (int l = 0; l < launches; ++l)
        check(clEnqueueNDRangeKernel(q, k[i], 3, NULL, global, local, 0, NULL, NULL), "launch");
      clFinish(q);
      t[i][r] = (now_s() - t0) / launches * 1e3;
    }
  float* o[2] = {malloc(no * sizeof(float)), malloc(no * sizeof(float))};
  for (int i = 0; i < 2; ++i)
    check(clEnqueueReadBuffer(q, bo[i], CL_TRUE, 0, no * sizeof(float), o[i], 0, NULL, NULL), "read");
  size_t differ = 0;
  for (size_t i = 0; i < no; ++i) differ += memcmp(&o[0][i], &o[1][i], sizeof(float)) != 0;
  double flops = 2.0 * N * K * C * KH * KH * (double)Hout * Wout;
  printf("%s %s, N%d C%d K%d %dx%d -> %dx%d, %d rounds of %d launches\n", lanes ? "conv_fwd_t" : "conv_fwd", opts, N, C, K, H, W, Hout, Wout,
         rounds, launches);
  for (int i = 0; i < 2; ++i) {
    qsort(t[i], (size_t)rounds, sizeof(double), cmp_double);
    printf("%s %s: min %.3f ms (%.0f GFLOP/s), median %.3f ms, first launch %.2f s\n", i ? "new" : "old",
           argv[1 + i], t[i][0], flops / t[i][0] / 1e6, t[i][rounds / 2], first[i]);
  }
  printf("outputs that differ: %zu of %zu\n", differ, no);
  return differ ? 3 : 0;
}
