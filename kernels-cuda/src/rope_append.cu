// (being written)
#include <cuda_fp16.h>
extern "C" __global__ void rope_kv_append_f16() {}
