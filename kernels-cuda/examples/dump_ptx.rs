//! Writes the PTX of every source (the switched ones too) for one architecture into a folder, so a
//! refactor of a `.cu` file can be checked to leave the generated code
//! unchanged: `cargo run -p fastslow-kernels-cuda --example dump_ptx -- sm_90 DIR`.

fn main() {
    let mut args = std::env::args().skip(1);
    let arch = args.next().unwrap_or_else(|| "sm_90".into());
    let dir = std::path::PathBuf::from(args.next().unwrap_or_else(|| "ptx".into()));
    std::fs::create_dir_all(&dir).expect("output folder");
    let mut compiled = fastslow_kernels_cuda::compile_all(&arch).unwrap_or_else(|e| panic!("{e}"));
    for src in fastslow_kernels_cuda::SWITCHED_SOURCES {
        let ptx =
            fastslow_kernels_cuda::compile_source(src, &arch).unwrap_or_else(|e| panic!("{e}"));
        compiled.push((src, ptx));
    }
    for (src, ptx) in compiled {
        let path = dir.join(src.name.replace(".cu", ".ptx"));
        std::fs::write(&path, ptx.to_src()).expect("write");
        println!("{}", path.display());
    }
}
