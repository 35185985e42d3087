// Rotary embedding (Hugging Face half-split rotate_half layout) of the query
// and key heads of n fused QKV rows, in place, and the KV-cache append of
// the rotated keys and the raw values, all heads in one launch.
//
// A row holds [heads query heads | kv_heads key heads | kv_heads value heads],
// each head_dim wide. Head slot s of a row is one of those heads; thread
// (row, s, i) owns the pair (i, i + head_dim/2) of slot s:
//   query or key slot: a' = a cos - b sin, b' = b cos + a sin, with
//                      angle = (float)pos * inv_freq[i] in fp32 and accurate
//                      sincosf (positions reach thousands of radians);
//   key slot:          also writes (a', b') to the K cache at pos;
//   value slot:        copies (a, b) unchanged to the V cache at pos.
// The cache write uses the fp16-rounded rotated key, the very value left in
// qkv, so attention over qkv and over the cache agree bit for bit.
// k_cache / v_cache point at the layer's base: [kv_head][capacity][head_dim].
// The kernel is bandwidth-trivial (a few MB per prefill); no vector loads.
#include <cuda_fp16.h>

#define ROPE_THREADS 128

extern "C" __global__ void __launch_bounds__(ROPE_THREADS)
rope_kv_append_f16(__half* __restrict__ qkv, const float* __restrict__ inv_freq,
                   __half* __restrict__ k_cache, __half* __restrict__ v_cache,
                   int n, int heads, int kv_heads, int head_dim, int capacity, int start) {
    ordered_kernel_entry();
    const int row = blockIdx.x;  // grid.x = n
    const int half_dim = head_dim / 2;
    const int slots = heads + 2 * kv_heads;
    const int idx = blockIdx.y * ROPE_THREADS + threadIdx.x;
    if (row >= n || idx >= slots * half_dim) return;
    const int slot = idx / half_dim, i = idx % half_dim;
    const int pos = start + row;

    __half* head = qkv + (size_t)row * slots * head_dim + (size_t)slot * head_dim;
    const float a = __half2float(head[i]);
    const float b = __half2float(head[i + half_dim]);

    if (slot < heads + kv_heads) {
        float sn, cs;
        sincosf((float)pos * inv_freq[i], &sn, &cs);
        const __half ra = __float2half_rn(a * cs - b * sn);
        const __half rb = __float2half_rn(b * cs + a * sn);
        head[i] = ra;
        head[i + half_dim] = rb;
        if (slot >= heads) {
            __half* dst = k_cache + ((size_t)(slot - heads) * capacity + pos) * head_dim;
            dst[i] = ra;
            dst[i + half_dim] = rb;
        }
    } else {
        __half* dst = v_cache + ((size_t)(slot - heads - kv_heads) * capacity + pos) * head_dim;
        dst[i] = head[i];
        dst[i + half_dim] = head[i + half_dim];
    }
}
