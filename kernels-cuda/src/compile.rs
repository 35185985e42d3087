//! NVRTC compilation of every `.cu` source. Needs `libnvrtc` and the CUDA
//! headers (`cuda_fp16.h`, ...), not a GPU.

use crate::{CudaError, Result};
use cudarc::nvrtc::{compile_ptx_with_opts, CompileOptions, Ptx};
use std::path::PathBuf;

/// One CUDA C source and the kernels it defines.
#[derive(Debug, Clone, Copy)]
pub struct Source {
    pub name: &'static str,
    /// Text placed in front of `code` (a shared header: NVRTC compiles each
    /// source alone and the sources are embedded, so there is no include path).
    pub prelude: &'static str,
    pub code: &'static str,
    pub kernels: &'static [&'static str],
}

/// The launch-order helpers every kernel starts with (programmatic
/// dependent launch on sm_90), placed in front of every source.
const LAUNCH_ORDER: &str = include_str!("launch_order.cuh");

/// The tile machinery shared by the attention kernels and the expert stack.
const ATTENTION_TILES: &str = include_str!("attention_tiles.cuh");

/// The projections' epilogue (activation codes, accumulate into the output)
/// and the norm's steps on 8 halves (`half8.cuh`, shared with the fused QKV
/// attention).
const SKINNY_PRELUDE: &str = concat!(include_str!("epilogue.cuh"), include_str!("half8.cuh"));

/// The projections' epilogue alone (the tensor-core kernels).
const EPILOGUE: &str = include_str!("epilogue.cuh");

/// The expert attention's prelude: the tile machinery and `half8.cuh`.
const EXPERT_ATTENTION_PRELUDE: &str = concat!(
    include_str!("attention_tiles.cuh"),
    include_str!("half8.cuh")
);

/// Every kernel source of the backend.
pub const SOURCES: &[Source] = &[
    Source {
        name: "rmsnorm.cu",
        prelude: "",
        code: include_str!("rmsnorm.cu"),
        kernels: &["rmsnorm_f16"],
    },
    Source {
        name: "elementwise.cu",
        prelude: "",
        code: include_str!("elementwise.cu"),
        kernels: &["gather_rows_f16", "copy_f16", "add_f16"],
    },
    Source {
        name: "linear_skinny.cu",
        prelude: SKINNY_PRELUDE,
        code: include_str!("linear_skinny.cu"),
        kernels: &[
            "linear_skinny_f16",
            "swiglu_skinny_f16",
            "linear_skinny_normed_f16",
            "swiglu_skinny_normed_f16",
            "linear_skinny_residual_stats_f16",
            "linear_skinny_splitk_f16",
            "linear_skinny_prenormed_f16",
            "swiglu_skinny_prenormed_f16",
        ],
    },
    Source {
        name: "linear_tc.cu",
        prelude: EPILOGUE,
        code: include_str!("linear_tc.cu"),
        kernels: &[
            "linear_tc_f16",
            "swiglu_tc_f16",
            "linear_tc2_f16",
            "swiglu_tc2_f16",
        ],
    },
    Source {
        name: "rope_append.cu",
        prelude: "",
        code: include_str!("rope_append.cu"),
        kernels: &["rope_kv_append_f16"],
    },
    Source {
        name: "causal_attention.cu",
        prelude: ATTENTION_TILES,
        code: include_str!("causal_attention.cu"),
        kernels: &["causal_attention_f16"],
    },
    Source {
        name: "expert_attention.cu",
        prelude: EXPERT_ATTENTION_PRELUDE,
        code: include_str!("expert_attention.cu"),
        kernels: &[
            "expert_attention_f16",
            "expert_attention_cluster_f16",
            "expert_attention_qkv_f16",
            "expert_attention_resident_d16_w4_f16",
            "expert_attention_resident_d32_w4_f16",
            "expert_attention_resident_d64_w4_f16",
            "expert_attention_resident_d128_w4_f16",
            "expert_attention_resident_d16_w8_f16",
            "expert_attention_resident_d32_w8_f16",
            "expert_attention_resident_d64_w8_f16",
            "expert_attention_resident_d128_w8_f16",
        ],
    },
    Source {
        name: "prefetch.cu",
        prelude: "",
        code: include_str!("prefetch.cu"),
        kernels: &["prefetch_to_l2"],
    },
    Source {
        name: "expert_stack.cu",
        prelude: ATTENTION_TILES,
        code: include_str!("expert_stack.cu"),
        kernels: &["expert_stack_f16"],
    },
    // The same text with a producer warp (`ES_PRODUCER_WARP`).
    Source {
        name: "expert_stack_ws.cu",
        prelude: concat!(
            include_str!("attention_tiles.cuh"),
            "#define ES_PRODUCER_WARP 1\n"
        ),
        code: include_str!("expert_stack.cu"),
        kernels: &["expert_stack_ws_f16"],
    },
];

/// The expert attention's entry points a (head_dim, key split): head_dim
/// 16, 32, 64, 128 in turn, each with the keys split 1, 2 and 4 ways.
pub const EXPERT_ATTENTION_SHAPES: [&str; 12] = [
    "expert_attention_d16_w1_f16",
    "expert_attention_d16_w2_f16",
    "expert_attention_d16_w4_f16",
    "expert_attention_d32_w1_f16",
    "expert_attention_d32_w2_f16",
    "expert_attention_d32_w4_f16",
    "expert_attention_d64_w1_f16",
    "expert_attention_d64_w2_f16",
    "expert_attention_d64_w4_f16",
    "expert_attention_d128_w1_f16",
    "expert_attention_d128_w2_f16",
    "expert_attention_d128_w4_f16",
];

/// Sources a start compiles and loads only with their switch
/// ([`Gpu::load_sources`](crate::Gpu::load_sources)); NVRTC checks them
/// with [`SOURCES`] (`tests/nvrtc.rs`): the expert attention's text again
/// with an entry point a shape (`EA_SPECIALIZED`, `FASTSLOW_ATTN_SPECIALIZED=1`).
pub const SWITCHED_SOURCES: &[Source] = &[Source {
    name: "expert_attention_dw.cu",
    prelude: concat!(
        include_str!("attention_tiles.cuh"),
        include_str!("half8.cuh"),
        "#define EA_SPECIALIZED 1\n"
    ),
    code: include_str!("expert_attention.cu"),
    kernels: &EXPERT_ATTENTION_SHAPES,
}];

/// Sources only benchmarks launch ([`Gpu::load_sources`](crate::Gpu::load_sources)
/// loads them where wanted), so that no engine start compiles and loads
/// them; NVRTC checks them with [`SOURCES`] (`tests/nvrtc.rs`).
pub const BENCH_SOURCES: &[Source] = &[Source {
    name: "launch_floor.cu",
    prelude: "",
    code: include_str!("launch_floor.cu"),
    kernels: &["chain_step"],
}];

/// Where the CUDA headers are looked for: `FASTSLOW_CUDA_INCLUDE` (a
/// `:`-separated list), then `$CUDA_PATH/include`, then `/usr/local/cuda/include`.
pub fn cuda_include_dirs() -> Vec<PathBuf> {
    let mut dirs: Vec<PathBuf> = Vec::new();
    if let Ok(list) = std::env::var("FASTSLOW_CUDA_INCLUDE") {
        dirs.extend(list.split(':').filter(|s| !s.is_empty()).map(PathBuf::from));
    }
    if let Ok(p) = std::env::var("CUDA_PATH") {
        dirs.push(PathBuf::from(p).join("include"));
    }
    dirs.push(PathBuf::from("/usr/local/cuda/include"));
    dirs.into_iter().filter(|d| d.is_dir()).collect()
}

/// Whether `libnvrtc` can be loaded (from the library path).
pub fn nvrtc_available() -> bool {
    // SAFETY: only tries to dlopen the library.
    unsafe { cudarc::nvrtc::sys::is_culib_present() }
}

fn static_arch(arch: &str) -> Result<&'static str> {
    Ok(match arch {
        "sm_80" => "sm_80",
        "sm_86" => "sm_86",
        "sm_87" => "sm_87",
        "sm_89" => "sm_89",
        "sm_90" => "sm_90",
        "sm_100" => "sm_100",
        "sm_120" => "sm_120",
        other => {
            return Err(CudaError::NoNvrtc(format!(
                "architecture {other} is not one fastslow builds for (sm_80 and newer)"
            )))
        }
    })
}

/// Compiles one source to PTX for `arch` (`"sm_86"`, `"sm_90"`, ...).
pub fn compile_source(src: &Source, arch: &str) -> Result<Ptx> {
    compile_source_with(src, arch, &[])
}

/// [`compile_source`] with NVRTC options beside the engine's own (`-D`
/// defines: `-DFASTSLOW_TRACE` for the in-graph trace).
pub fn compile_source_with(src: &Source, arch: &str, extra: &[&str]) -> Result<Ptx> {
    if !nvrtc_available() {
        return Err(CudaError::NoNvrtc(
            "libnvrtc.so.13 was not found on the library path (LD_LIBRARY_PATH)".into(),
        ));
    }
    let opts = CompileOptions {
        arch: Some(static_arch(arch)?),
        include_paths: cuda_include_dirs()
            .iter()
            .map(|d| d.display().to_string())
            .collect(),
        options: ["--std=c++17", "-default-device"]
            .iter()
            .chain(extra)
            .map(|o| o.to_string())
            .collect(),
        name: Some(src.name.into()),
        ..Default::default()
    };
    compile_ptx_with_opts(format!("{LAUNCH_ORDER}{}{}", src.prelude, src.code), opts).map_err(|e| {
        CudaError::Compile {
            source_name: src.name.into(),
            arch: arch.into(),
            log: format!("{e:?}"),
        }
    })
}

/// Compiles every source for `arch`, in parallel; returns `(source, ptx)` pairs.
pub fn compile_all(arch: &str) -> Result<Vec<(&'static Source, Ptx)>> {
    compile_all_with(arch, &[])
}

/// [`compile_all`] with the options of [`compile_source_with`].
pub fn compile_all_with(arch: &str, extra: &[&str]) -> Result<Vec<(&'static Source, Ptx)>> {
    use rayon::prelude::*;
    SOURCES
        .par_iter()
        .map(|s| Ok((s, compile_source_with(s, arch, extra)?)))
        .collect()
}
