// Prepended to every kernel family. Kernels are written over `real` so that
// each builds in single precision (default) and in double (-DCLG_DOUBLE=1) for
// the finite-difference gradient checks.
#ifdef CLG_DOUBLE
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
typedef double real;
typedef double2 real2;
typedef double4 real4;
typedef double8 real8;
typedef double16 real16;
typedef ulong16 mask16;  // shuffle2 masks of real16
#define REAL_MAX DBL_MAX
#define REAL_EPS DBL_EPSILON
#else
typedef float real;
typedef float2 real2;
typedef float4 real4;
typedef float8 real8;
typedef float16 real16;
typedef uint16 mask16;
#define REAL_MAX FLT_MAX
#define REAL_EPS FLT_EPSILON
#endif
