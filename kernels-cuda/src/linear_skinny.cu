// (being written)
#include <cuda_fp16.h>
extern "C" __global__ void linear_skinny_f16() {}
extern "C" __global__ void swiglu_skinny_f16() {}
