//! The WGSL sources and the kernels (entry points) they define.
//!
//! Every file is written against two names the host defines in a prelude:
//! `S`, the storage type (`f16` where the adapter has `SHADER_F16`, `f32`
//! otherwise; the math is fp32 either way), and, for the projections, `V`
//! with `vdot` (the load type, [`Load`]: 16 bytes where the reduced
//! dimension is a multiple of the load's values, `S` otherwise). Binding 0 of every kernel is its argument
//! block (a window of the argument ring, bound with a dynamic offset).

use crate::gpu::Storage;

/// One `.wgsl` file: a kernel family.
#[derive(Debug, Clone, Copy)]
pub struct Source {
    pub name: &'static str,
    pub text: &'static str,
    /// Whether the file uses `V` (the projections, with `vdot`; the row gather).
    pub vector: bool,
    /// Whether the file uses the reduction prelude ([`Reduce`]): `Lanes`,
    /// `wg_sum`, `wg_max` and `wg_max_open`, or the shuffles (`lanes_xor`,
    /// `lanes_shuffle`, `lane_index`).
    pub reduces: bool,
    /// Whether the file uses the projections' epilogues
    /// (`projection_epilogue.wgsl`: `act`, `store_linear_out`, `store_swiglu_out`).
    pub projects: bool,
}

/// How the files that reduce across a workgroup do it: the prelude
/// [`compose`] puts before them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Reduce {
    /// A tree in workgroup memory (`reduce_workgroup.wgsl`): any adapter.
    Workgroup,
    /// Subgroup operations, then one slot a subgroup
    /// (`reduce_subgroup.wgsl`): adapters with `SUBGROUP`.
    Subgroup,
}

impl Reduce {
    pub fn as_str(self) -> &'static str {
        match self {
            Reduce::Workgroup => "workgroup",
            Reduce::Subgroup => "subgroup",
        }
    }

    fn prelude(self) -> &'static str {
        match self {
            Reduce::Workgroup => include_str!("reduce_workgroup.wgsl"),
            Reduce::Subgroup => include_str!("reduce_subgroup.wgsl"),
        }
    }
}

pub const RMSNORM: Source = Source {
    name: "rmsnorm.wgsl",
    text: include_str!("rmsnorm.wgsl"),
    vector: false,
    reduces: true,
    projects: false,
};
pub const ADD: Source = Source {
    name: "add.wgsl",
    text: include_str!("add.wgsl"),
    vector: false,
    reduces: false,
    projects: false,
};
pub const GATHER: Source = Source {
    name: "gather.wgsl",
    text: include_str!("gather.wgsl"),
    vector: true,
    reduces: false,
    projects: false,
};
pub const LINEAR_SKINNY: Source = Source {
    name: "linear_skinny.wgsl",
    text: include_str!("linear_skinny.wgsl"),
    vector: true,
    // For `lanes_xor` (its SHUFFLE epilogue), not the workgroup reductions.
    reduces: true,
    projects: true,
};
pub const LINEAR_TILED: Source = Source {
    name: "linear_tiled.wgsl",
    text: include_str!("linear_tiled.wgsl"),
    vector: false,
    reduces: false,
    projects: true,
};
pub const ROPE_APPEND: Source = Source {
    name: "rope_append.wgsl",
    text: include_str!("rope_append.wgsl"),
    vector: false,
    reduces: false,
    projects: false,
};
pub const CAUSAL_ATTENTION: Source = Source {
    name: "causal_attention.wgsl",
    text: include_str!("causal_attention.wgsl"),
    vector: false,
    reduces: true,
    projects: false,
};
/// `row_attention.wgsl` with its shape constants: query rows a
/// workgroup, threads a workgroup, the most loads a thread a block
/// (`gpu::row_attention_max_loads`).
macro_rules! row_attention_source {
    ($name:literal, $rows:literal, $threads:literal, $max_loads:literal) => {
        Source {
            name: $name,
            text: concat!(
                "const ROWS: u32 = ",
                $rows,
                "u;\nconst WG: u32 = ",
                $threads,
                "u;\nconst MAX_LOADS: u32 = ",
                $max_loads,
                "u;\n",
                include_str!("row_attention.wgsl")
            ),
            vector: true,
            reduces: true,
            projects: false,
        }
    };
}
/// One query row a workgroup of 128 threads.
pub const ROW_ATTENTION: Source = row_attention_source!("row_attention.wgsl", 1, 128, 16);
/// Two query rows a workgroup, each loaded key and value serving both
/// (`Kernel::RowAttentionPairs`).
pub const ROW_ATTENTION_PAIRS: Source =
    row_attention_source!("row_attention.wgsl, two rows", 2, 128, 16);
/// One query row a workgroup of 256 threads: blocks of twice the keys
/// (`Kernel::RowAttention256`).
pub const ROW_ATTENTION_256: Source =
    row_attention_source!("row_attention.wgsl, 256 threads", 1, 256, 16);
/// One query row a workgroup of 512 threads, at most 8 loads a thread a
/// block (blocks of 256 keys at head_dim 128; `Kernel::RowAttention512`).
pub const ROW_ATTENTION_512: Source =
    row_attention_source!("row_attention.wgsl, 512 threads", 1, 512, 8);
pub const EXPERT_ATTENTION: Source = Source {
    name: "expert_attention.wgsl",
    text: include_str!("expert_attention.wgsl"),
    vector: false,
    reduces: false,
    projects: false,
};

/// Every source file, for validation.
pub const SOURCES: [Source; 12] = [
    RMSNORM,
    ADD,
    GATHER,
    LINEAR_SKINNY,
    LINEAR_TILED,
    ROPE_APPEND,
    CAUSAL_ATTENTION,
    ROW_ATTENTION,
    ROW_ATTENTION_PAIRS,
    ROW_ATTENTION_256,
    ROW_ATTENTION_512,
    EXPERT_ATTENTION,
];

/// One entry point and the buffers it binds (binding, read-only), besides
/// its argument block at binding 0.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Kernel {
    Rmsnorm,
    Add,
    Gather,
    LinearSkinny,
    SwigluSkinny,
    LinearTiled,
    SwigluTiled,
    RopeKvAppend,
    CausalAttention,
    RowAttention,
    RowAttentionPairs,
    RowAttention256,
    RowAttention512,
    /// `ROW_ATTENTION`'s split entry (one row, 128 threads a workgroup).
    RowAttentionSplit,
    ExpertSplit,
    ExpertMerge,
}

impl Kernel {
    pub const ALL: [Kernel; 16] = [
        Kernel::Rmsnorm,
        Kernel::Add,
        Kernel::Gather,
        Kernel::LinearSkinny,
        Kernel::SwigluSkinny,
        Kernel::LinearTiled,
        Kernel::SwigluTiled,
        Kernel::RopeKvAppend,
        Kernel::CausalAttention,
        Kernel::RowAttention,
        Kernel::RowAttentionPairs,
        Kernel::RowAttention256,
        Kernel::RowAttention512,
        Kernel::RowAttentionSplit,
        Kernel::ExpertSplit,
        Kernel::ExpertMerge,
    ];

    pub fn source(self) -> Source {
        match self {
            Kernel::Rmsnorm => RMSNORM,
            Kernel::Add => ADD,
            Kernel::Gather => GATHER,
            Kernel::LinearSkinny | Kernel::SwigluSkinny => LINEAR_SKINNY,
            Kernel::LinearTiled | Kernel::SwigluTiled => LINEAR_TILED,
            Kernel::RopeKvAppend => ROPE_APPEND,
            Kernel::CausalAttention => CAUSAL_ATTENTION,
            Kernel::RowAttention | Kernel::RowAttentionSplit => ROW_ATTENTION,
            Kernel::RowAttentionPairs => ROW_ATTENTION_PAIRS,
            Kernel::RowAttention256 => ROW_ATTENTION_256,
            Kernel::RowAttention512 => ROW_ATTENTION_512,
            Kernel::ExpertSplit | Kernel::ExpertMerge => EXPERT_ATTENTION,
        }
    }

    pub fn entry(self) -> &'static str {
        match self {
            Kernel::Rmsnorm => "rmsnorm",
            Kernel::Add => "add",
            Kernel::Gather => "gather",
            Kernel::LinearSkinny => "linear_skinny",
            Kernel::SwigluSkinny => "swiglu_skinny",
            Kernel::LinearTiled => "linear_tiled",
            Kernel::SwigluTiled => "swiglu_tiled",
            Kernel::RopeKvAppend => "rope_kv_append",
            Kernel::CausalAttention => "causal_attention",
            Kernel::RowAttention
            | Kernel::RowAttentionPairs
            | Kernel::RowAttention256
            | Kernel::RowAttention512 => "row_attention",
            Kernel::RowAttentionSplit => "row_attention_split",
            Kernel::ExpertSplit => "expert_split",
            Kernel::ExpertMerge => "expert_merge",
        }
    }

    /// Names of the pipeline constants a dispatch sets (`Dispatch::consts`).
    pub fn overrides(self) -> &'static [&'static str] {
        match self {
            Kernel::LinearSkinny | Kernel::SwigluSkinny => {
                &["NTOK", "NORM", "STEPS", "LANES", "ROWS", "SHUFFLE"]
            }
            Kernel::ExpertSplit => &["NQ", "D", "CAUSAL"],
            Kernel::CausalAttention => &["STAGED"],
            Kernel::RowAttention
            | Kernel::RowAttentionPairs
            | Kernel::RowAttention256
            | Kernel::RowAttention512
            | Kernel::RowAttentionSplit => &["LOADS", "LATE_SUM", "SHUFFLED", "PIPELINE"],
            _ => &[],
        }
    }

    /// `(binding, read_only)` of the buffers, in the order a dispatch passes them.
    pub fn bindings(self) -> &'static [(u32, bool)] {
        match self {
            // x, w, y (rw)
            Kernel::Rmsnorm => &[(1, true), (2, true), (3, false)],
            // x (rw), y
            Kernel::Add => &[(1, false), (2, true)],
            // src, dst (rw)
            Kernel::Gather => &[(1, true), (2, false)],
            // x, w, bias, out (rw) [, the norm weight (skinny)] [, a dummy for
            // the up rows the tiled file's staging names (tiled)]
            Kernel::LinearTiled => &[(1, true), (2, true), (3, true), (4, false), (5, true)],
            Kernel::LinearSkinny => &[(1, true), (2, true), (3, true), (4, false), (6, true)],
            // x, gate rows, out (rw), up rows [, the norm weight (skinny)]
            Kernel::SwigluTiled => &[(1, true), (2, true), (4, false), (5, true)],
            Kernel::SwigluSkinny => &[(1, true), (2, true), (4, false), (5, true), (6, true)],
            // qkv (rw), inv_freq, k cache (rw), v cache (rw)
            Kernel::RopeKvAppend => &[(1, false), (2, true), (3, false), (4, false)],
            // qkv, k cache, v cache, out (rw)
            Kernel::CausalAttention => &[(1, true), (2, true), (3, true), (4, false)],
            // qkv, k cache, v cache, visible, out (rw)
            Kernel::RowAttention
            | Kernel::RowAttentionPairs
            | Kernel::RowAttention256
            | Kernel::RowAttention512 => &[(1, true), (2, true), (3, true), (4, true), (5, false)],
            // qkv, k cache, v cache, visible, partial o (rw), partial m/l (rw)
            Kernel::RowAttentionSplit => &[
                (1, true),
                (2, true),
                (3, true),
                (4, true),
                (6, false),
                (7, false),
            ],
            // qkv (queries, and the own keys and values), k cache, v cache,
            // n_visible, partial o (rw), partial m/l (rw)
            Kernel::ExpertSplit => &[
                (1, true),
                (2, true),
                (3, true),
                (4, true),
                (5, false),
                (6, false),
            ],
            // partial o (rw), partial m/l (rw), out (rw)
            Kernel::ExpertMerge => &[(5, false), (6, false), (7, false)],
        }
    }
}

/// How the projections load their reduced dimension (`V` in the prelude).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Load {
    /// One value at a time (`V = S`): any length.
    Scalar,
    /// `vec4<S>`: 16 bytes in f32 storage, 8 in f16.
    Vec4,
    /// 8 halves packed in a `vec4<u32>` (16 bytes), unpacked with
    /// `unpack2x16float`: f16 storage on adapters with `SHADER_F16_IN_F32`.
    Packed8,
}

impl Load {
    /// Values a load takes (the reduced dimension must be a multiple).
    pub fn values(self) -> usize {
        match self {
            Load::Scalar => 1,
            Load::Vec4 => 4,
            Load::Packed8 => 8,
        }
    }
}

/// The prelude that defines `S` (and `V`, `vdot` for the projections).
pub fn prelude(storage: Storage, load: Load) -> String {
    let mut s = String::new();
    match storage {
        Storage::F16 => s.push_str("enable f16;\nalias S = f16;\n"),
        Storage::F32 => s.push_str("alias S = f32;\n"),
    }
    // vdot3(w, x, g): the dot of w and x scaled by g; vsq(x): x . x; VW:
    // the values of one load, vlo / vhi: values 0..3 and 4..7 of one as
    // fp32 (zero past VW).
    s.push_str(match load {
        Load::Packed8 => {
            "alias V = vec4<u32>;\n\
             fn lo4(a: V) -> vec4<f32> { return vec4<f32>(unpack2x16float(a.x), unpack2x16float(a.y)); }\n\
             fn hi4(a: V) -> vec4<f32> { return vec4<f32>(unpack2x16float(a.z), unpack2x16float(a.w)); }\n\
             fn vdot(a: V, b: V) -> f32 { return dot(lo4(a), lo4(b)) + dot(hi4(a), hi4(b)); }\n\
             fn vdot3(a: V, b: V, c: V) -> f32 { return dot(lo4(a) * lo4(c), lo4(b)) + dot(hi4(a) * hi4(c), hi4(b)); }\n\
             fn vsq(a: V) -> f32 { return dot(lo4(a), lo4(a)) + dot(hi4(a), hi4(a)); }\n\
             const VW: u32 = 8u;\n\
             fn vlo(a: V) -> vec4<f32> { return lo4(a); }\n\
             fn vhi(a: V) -> vec4<f32> { return hi4(a); }\n"
        }
        Load::Vec4 => {
            "alias V = vec4<S>;\n\
             fn vdot(a: V, b: V) -> f32 { return dot(vec4<f32>(a), vec4<f32>(b)); }\n\
             fn vdot3(a: V, b: V, c: V) -> f32 { return dot(vec4<f32>(a) * vec4<f32>(c), vec4<f32>(b)); }\n\
             fn vsq(a: V) -> f32 { let f = vec4<f32>(a); return dot(f, f); }\n\
             const VW: u32 = 4u;\n\
             fn vlo(a: V) -> vec4<f32> { return vec4<f32>(a); }\n\
             fn vhi(a: V) -> vec4<f32> { return vec4<f32>(0.0); }\n"
        }
        Load::Scalar => {
            "alias V = S;\n\
             fn vdot(a: V, b: V) -> f32 { return f32(a) * f32(b); }\n\
             fn vdot3(a: V, b: V, c: V) -> f32 { return f32(a) * f32(c) * f32(b); }\n\
             fn vsq(a: V) -> f32 { return f32(a) * f32(a); }\n\
             const VW: u32 = 1u;\n\
             fn vlo(a: V) -> vec4<f32> { return vec4<f32>(f32(a), 0.0, 0.0, 0.0); }\n\
             fn vhi(a: V) -> vec4<f32> { return vec4<f32>(0.0); }\n"
        }
    });
    s
}

/// The full text of `src` for `storage`, the load (it applies only to files
/// that use `V`) and the reductions (only files that reduce).
pub fn compose(src: Source, storage: Storage, load: Load, reduce: Reduce) -> String {
    let mut s = if src.vector {
        prelude(storage, load)
    } else {
        prelude(storage, Load::Scalar)
            .lines()
            .filter(|l| l.starts_with("enable") || l.starts_with("alias S"))
            .map(|l| format!("{l}\n"))
            .collect()
    };
    if src.reduces {
        s.push_str(reduce.prelude());
    }
    if src.projects {
        s.push_str(include_str!("projection_epilogue.wgsl"));
    }
    s.push_str(src.text);
    s
}

/// Every composed variant of every source: `(label, text)`; labels name
/// the storage, the load and `subgroup` where they apply.
pub fn all_variants() -> Vec<(String, String)> {
    let mut out = Vec::new();
    for src in SOURCES {
        for storage in [Storage::F16, Storage::F32] {
            let loads: &[Load] = match (src.vector, storage) {
                (false, _) => &[Load::Scalar],
                (true, Storage::F16) => &[Load::Packed8, Load::Vec4, Load::Scalar],
                (true, Storage::F32) => &[Load::Vec4, Load::Scalar],
            };
            let reductions: &[Reduce] = if src.reduces {
                &[Reduce::Workgroup, Reduce::Subgroup]
            } else {
                &[Reduce::Workgroup]
            };
            for &load in loads {
                for &reduce in reductions {
                    out.push((
                        format!(
                            "{} ({storage:?}{}{})",
                            src.name,
                            if load == Load::Scalar {
                                String::new()
                            } else {
                                format!(", {load:?}")
                            },
                            if reduce == Reduce::Subgroup {
                                ", subgroup"
                            } else {
                                ""
                            }
                        ),
                        compose(src, storage, load, reduce),
                    ));
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::row_attention_max_loads;

    /// The row attention's shape constants are written twice: as literals
    /// in its sources (`concat!` takes no expression) and in the host's
    /// `row_attention_max_loads` (the loads cap, the workgroup memory asked
    /// of the adapter); they must agree.
    #[test]
    fn row_attention_sources_carry_the_hosts_shapes() {
        for (kernel, rows, threads) in [
            (Kernel::RowAttention, 1, 128),
            (Kernel::RowAttentionPairs, 2, 128),
            (Kernel::RowAttention256, 1, 256),
            (Kernel::RowAttention512, 1, 512),
        ] {
            let text = kernel.source().text;
            let max_loads = row_attention_max_loads(threads);
            let prefix = format!(
                "const ROWS: u32 = {rows}u;\nconst WG: u32 = {threads}u;\nconst MAX_LOADS: u32 = {max_loads}u;\n"
            );
            assert!(text.starts_with(&prefix), "{:?}: {prefix:?}", kernel);
        }
    }
}
