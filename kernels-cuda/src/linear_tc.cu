// (being written)
#include <cuda_fp16.h>
extern "C" __global__ void linear_tc_f16() {}
extern "C" __global__ void swiglu_tc_f16() {}
