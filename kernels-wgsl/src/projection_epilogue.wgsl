// The projections' epilogues, shared by linear_skinny.wgsl and
// linear_tiled.wgsl (the prelude `compose` puts before both): each output
// rounded to S once. Both files declare `p` (with has_bias, act,
// accumulate, col0, out_cols), `bias` and `out` alike.

fn act(v: f32, code: u32) -> f32 {
    if (code == 1u) {
        return max(v, 0.0);
    }
    if (code == 2u) {
        return v / (1.0 + exp(-v));
    }
    return v;
}

// out[t][col0 + r] = act(sum + bias[col0 + r]) (+ out[t][col0 + r] when
// accumulating: the residual stream).
fn store_linear_out(t: u32, r: u32, sum: f32) {
    var v = sum;
    if (p.has_bias != 0u) {
        v += f32(bias[p.col0 + r]);
    }
    let o = t * p.out_cols + p.col0 + r;
    v = act(v, p.act);
    if (p.accumulate != 0u) {
        v += f32(out[o]);
    }
    out[o] = S(v);
}

// out[t][col0 + r] = silu(gate) * up.
fn store_swiglu_out(t: u32, r: u32, gate: f32, up: f32) {
    out[t * p.out_cols + p.col0 + r] = S(act(gate, 2u) * up);
}
