// Rotary-preserving KV append. One thread per (row, head slot, rotation
// pair i) of a fused QKV row [q heads | k heads | v heads]:
//   q and k slots: Hugging Face rotate_half pairs (i, i + d/2), angle
//     pos * inv_freq[i] in fp32 (reduced to [-pi, pi] with a two-constant
//     Cody-Waite step before sin/cos), rotated in place in `qkv`;
//   k slots also write the rotated (storage-rounded) pair into the K cache,
//   v slots copy their pair into the V cache,
// at cache[kv_head][pos][head_dim] of this layer's buffers, pos = start + row.
// The grid may be 2-D (linearised workgroup index).

struct Params {
    n: u32,
    heads: u32,
    kv_heads: u32,
    d: u32,
    start: u32,
    cap: u32,
    qkv_cols: u32,
    _a: u32,
}

@group(0) @binding(0) var<storage, read> p: Params;
@group(0) @binding(1) var<storage, read_write> qkv: array<S>;
@group(0) @binding(2) var<storage, read> inv_freq: array<f32>;
@group(0) @binding(3) var<storage, read_write> kc: array<S>;
@group(0) @binding(4) var<storage, read_write> vc: array<S>;

// (cos, sin) of `a`, |a| up to about 2^15 * 2 pi: k 2 pi is split into
// k * 6.28125 (exact: 8 significant bits) and k * (2 pi - 6.28125).
fn cos_sin(a: f32) -> vec2<f32> {
    let k = round(a * 0.15915494309189535);
    let r = (a - k * 6.28125) - k * 1.9353071795864769e-3;
    return vec2<f32>(cos(r), sin(r));
}

@compute @workgroup_size(128)
fn rope_kv_append(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let half = p.d / 2u;
    let slots = p.heads + 2u * p.kv_heads;
    let idx = (wid.x + wid.y * nwg.x) * 128u + lid;
    if (idx >= p.n * slots * half) {
        return;
    }
    let i = idx % half;
    let slot = (idx / half) % slots;
    let row = idx / (half * slots);
    let pos = p.start + row;
    let base = row * p.qkv_cols + slot * p.d;
    let a = f32(qkv[base + i]);
    let b = f32(qkv[base + i + half]);
    if (slot < p.heads + p.kv_heads) {
        let cs = cos_sin(f32(pos) * inv_freq[i]);
        let ra = S(a * cs.x - b * cs.y);
        let rb = S(b * cs.x + a * cs.y);
        qkv[base + i] = ra;
        qkv[base + i + half] = rb;
        if (slot >= p.heads) {
            let at = ((slot - p.heads) * p.cap + pos) * p.d;
            kc[at + i] = ra;
            kc[at + i + half] = rb;
        }
    } else {
        let at = ((slot - p.heads - p.kv_heads) * p.cap + pos) * p.d;
        vc[at + i] = S(a);
        vc[at + i + half] = S(b);
    }
}
