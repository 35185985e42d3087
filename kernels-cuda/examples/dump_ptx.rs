//! Writes the PTX of every source (the switched ones too) for one architecture into a folder, so a
//! refactor of a `.cu` file can be checked to leave the generated code
//! unchanged: `cargo run -p fastslow-kernels-cuda --example dump_ptx -- sm_90 DIR [-DDEFINE...]`
//! (a switch's NVRTC defines after the folder).

fn main() {
    let mut args = std::env::args().skip(1);
    let arch = args.next().unwrap_or_else(|| "sm_90".into());
    let dir = std::path::PathBuf::from(args.next().unwrap_or_else(|| "ptx".into()));
    // The NVRTC defines of a switch's build, e.g. -DFASTSLOW_SKINNY_PRELOAD.
    let defines: Vec<String> = args.collect();
    let defines: Vec<&str> = defines.iter().map(String::as_str).collect();
    std::fs::create_dir_all(&dir).expect("output folder");
    let mut compiled =
        fastslow_kernels_cuda::compile_all_with(&arch, &defines).unwrap_or_else(|e| panic!("{e}"));
    for src in fastslow_kernels_cuda::SWITCHED_SOURCES {
        let ptx = fastslow_kernels_cuda::compile_source_with(src, &arch, &defines)
            .unwrap_or_else(|e| panic!("{e}"));
        compiled.push((src, ptx));
    }
    for (src, ptx) in compiled {
        let path = dir.join(src.name.replace(".cu", ".ptx"));
        std::fs::write(&path, ptx.to_src()).expect("write");
        println!("{}", path.display());
    }
}
