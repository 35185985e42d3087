// Row gathers (embedding lookup, picking the rows a head reads), contiguous
// copies, and the elementwise add of a same-shape tensor (the expert's
// positional embedding).
#include <cuda_fp16.h>

// dst[dst_row0 + i] = src[rows[i]] for i < n_rows; one block per row.
extern "C" __global__ void gather_rows_f16(const __half* __restrict__ src, const int* __restrict__ rows,
                                           __half* __restrict__ dst, int cols) {
    ordered_kernel_entry();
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

// dst[i] = src[i] for i < n halves. A kernel rather than a memcpy node, so
// that it keeps the launch order of launch_order.cuh inside a graph. 16-byte
// copies, four in flight a thread, when both ends are 16-byte aligned.
extern "C" __global__ void __launch_bounds__(256)
copy_f16(const __half* __restrict__ src, __half* __restrict__ dst, long long n) {
    ordered_kernel_entry();
    const long long tid = (long long)blockIdx.x * blockDim.x + threadIdx.x;
    const long long stride = (long long)gridDim.x * blockDim.x;
    const bool vec = ((reinterpret_cast<size_t>(src) | reinterpret_cast<size_t>(dst)) & 15) == 0;
    long long done = 0;
    if (vec) {
        const int4* s4 = reinterpret_cast<const int4*>(src);
        int4* d4 = reinterpret_cast<int4*>(dst);
        const long long n16 = n / 8;
        long long i = tid;
        for (; i + 3 * stride < n16; i += 4 * stride) {
            const int4 a = s4[i], b = s4[i + stride], c = s4[i + 2 * stride], d = s4[i + 3 * stride];
            d4[i] = a;
            d4[i + stride] = b;
            d4[i + 2 * stride] = c;
            d4[i + 3 * stride] = d;
        }
        for (; i < n16; i += stride) d4[i] = s4[i];
        done = n16 * 8;
    }
    for (long long i = done + tid; i < n; i += stride) dst[i] = src[i];
}

// x += y over n elements.
extern "C" __global__ void add_f16(__half* __restrict__ x, const __half* __restrict__ y, int n) {
    ordered_kernel_entry();
    int i = blockIdx.x * blockDim.x + threadIdx.x;
    if (i < n) x[i] = __hadd(x[i], y[i]);
}
