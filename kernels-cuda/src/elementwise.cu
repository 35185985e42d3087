// Row gathers (embedding lookup, picking the rows a head reads) and the
// elementwise add of a same-shape tensor (the expert's positional embedding).
#include <cuda_fp16.h>

// dst[dst_row0 + i] = src[rows[i]] for i < n_rows; one block per row.
extern "C" __global__ void gather_rows_f16(const __half* __restrict__ src, const int* __restrict__ rows,
                                           __half* __restrict__ dst, int cols) {
    const __half* s = src + (size_t)rows[blockIdx.x] * cols;
    __half* d = dst + (size_t)blockIdx.x * cols;
    if ((cols & 7) == 0) {
        const int4* s4 = reinterpret_cast<const int4*>(s);
        int4* d4 = reinterpret_cast<int4*>(d);
        for (int i = threadIdx.x; i < cols / 8; i += blockDim.x) d4[i] = s4[i];
    } else {
        for (int i = threadIdx.x; i < cols; i += blockDim.x) d[i] = s[i];
    }
}

// x += y over n elements.
extern "C" __global__ void add_f16(__half* __restrict__ x, const __half* __restrict__ y, int n) {
    int i = blockIdx.x * blockDim.x + threadIdx.x;
    if (i < n) x[i] = __hadd(x[i], y[i]);
}
