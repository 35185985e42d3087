// Workgroup-wide reductions with subgroup operations (host side:
// `Reduce::Subgroup`, where the adapter has `SUBGROUP`): each subgroup
// reduces in registers (`subgroupAdd`, `subgroupMax`), its first lane
// writes the result, and every thread combines the `num_subgroups`
// results: two barriers instead of 2 + log2(WG). Nothing assumes a
// subgroup size or which threads a subgroup holds (`subgroup_id` names
// the slot). No `enable subgroups;`: naga 30 rejects the directive and
// takes the builtins with the capability. `WG` is the including file's
// workgroup size.

struct Lanes {
    @builtin(subgroup_invocation_id) lane: u32,
    @builtin(subgroup_id) id: u32,
    @builtin(num_subgroups) count: u32,
}

var<workgroup> wg_red: array<f32, WG>;

fn wg_sum(lid: u32, ln: Lanes, v: f32) -> f32 {
    let part = subgroupAdd(v);
    if (ln.lane == 0u) {
        wg_red[ln.id] = part;
    }
    workgroupBarrier();
    var total = 0.0;
    for (var i = 0u; i < ln.count; i++) {
        total += wg_red[i];
    }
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
    let part = subgroupMax(v);
    if (ln.lane == 0u) {
        wg_red[ln.id] = part;
    }
    workgroupBarrier();
    var total = wg_red[0];
    for (var i = 1u; i < ln.count; i++) {
        total = max(total, wg_red[i]);
    }
    return total;
}

// v of the lane whose subgroup index is this lane's xor `mask` (the
// skinny projections' butterflies: `linear_skinny.wgsl`, SHUFFLE).
fn lanes_xor(v: f32, mask: u32) -> f32 {
    return subgroupShuffleXor(v, mask);
}

// v of subgroup lane `src` (the row attention's P, SHUFFLED).
fn lanes_shuffle(v: f32, src: u32) -> f32 {
    return subgroupShuffle(v, src);
}

// This invocation's index in its subgroup.
fn lane_index(ln: Lanes) -> u32 {
    return ln.lane;
}
