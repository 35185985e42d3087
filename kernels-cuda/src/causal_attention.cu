// (being written)
#include <cuda_fp16.h>
extern "C" __global__ void causal_attention_f16() {}
