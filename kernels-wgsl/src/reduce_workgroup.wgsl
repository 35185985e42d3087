// Workgroup-wide reductions through workgroup memory: a tree of log2(WG)
// steps, each behind a barrier. The prelude of the files that reduce (host
// side: `Reduce::Workgroup`), for adapters without subgroup operations.
// `WG` is the including file's workgroup size (a power of two); `Lanes` is
// what the entry point receives for the reductions (nothing used here: the
// subgroup variant's builtins).

struct Lanes {
    @builtin(local_invocation_id) unused: vec3<u32>,
}

var<workgroup> wg_red: array<f32, WG>;

fn wg_sum(lid: u32, ln: Lanes, v: f32) -> f32 {
    wg_red[lid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s = s >> 1u) {
        if (lid < s) {
            wg_red[lid] += wg_red[lid + s];
        }
        workgroupBarrier();
    }
    let total = wg_red[0];
    workgroupBarrier();
    return total;
}

fn wg_max(lid: u32, ln: Lanes, v: f32) -> f32 {
    let total = wg_max_open(lid, ln, v);
    workgroupBarrier();
    return total;
}

// wg_max without its closing barrier: the caller puts a barrier between
// this and wg_red's next use.
fn wg_max_open(lid: u32, ln: Lanes, v: f32) -> f32 {
    wg_red[lid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s = s >> 1u) {
        if (lid < s) {
            wg_red[lid] = max(wg_red[lid], wg_red[lid + s]);
        }
        workgroupBarrier();
    }
    return wg_red[0];
}

// No shuffles without subgroups: the host never sets the skinny
// projections' SHUFFLE here, so this is never reached; it keeps the file
// one text for both preludes.
fn lanes_xor(v: f32, mask: u32) -> f32 {
    return v;
}

// As lanes_xor: never reached (the host sets SHUFFLED only with subgroups).
fn lanes_shuffle(v: f32, src: u32) -> f32 {
    return v;
}

fn lane_index(ln: Lanes) -> u32 {
    return 0u;
}
