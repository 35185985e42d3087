//! `include/fastslow.h` is what cbindgen makes of `capi/src/lib.rs` today.
//! `FASTSLOW_BLESS=1 cargo test -p fastslow-capi --test header` rewrites it.

use std::path::Path;

#[test]
fn header_is_current() {
    let crate_dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    let config =
        cbindgen::Config::from_file(crate_dir.join("cbindgen.toml")).expect("cbindgen.toml");
    let mut generated = Vec::new();
    cbindgen::Builder::new()
        .with_config(config)
        .with_src(crate_dir.join("src/lib.rs"))
        .generate()
        .expect("cbindgen parses capi/src/lib.rs")
        .write(&mut generated);
    let generated = String::from_utf8(generated).expect("UTF-8 header");
    let path = crate_dir.join("../include/fastslow.h");
    if std::env::var_os("FASTSLOW_BLESS").is_some() {
        std::fs::write(&path, &generated).expect("write include/fastslow.h");
        return;
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        committed == generated,
        "include/fastslow.h is out of date with capi/src/lib.rs; regenerate it with\n    FASTSLOW_BLESS=1 cargo test -p fastslow-capi --test header"
    );
}
