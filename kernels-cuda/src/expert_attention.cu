// (being written)
#include <cuda_fp16.h>
extern "C" __global__ void expert_attention_split_f16() {}
extern "C" __global__ void expert_attention_merge_f16() {}
