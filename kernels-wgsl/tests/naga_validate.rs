//! Every WGSL source, in every variant the host composes (f16 and f32
//! storage; vec4 and scalar loads for the projections; workgroup-tree and
//! subgroup reductions for the files that reduce), parses with naga's
//! WGSL front end and passes its validator (the same naga wgpu 30 runs), and
//! every kernel's entry point exists.

use fastslow_kernels_wgsl::shaders::{all_variants, compose, Kernel, Reduce, SOURCES};
use fastslow_kernels_wgsl::Storage;
use naga::valid::{Capabilities, ValidationFlags, Validator};

fn validate(label: &str, text: &str) -> naga::Module {
    let module = naga::front::wgsl::parse_str(text)
        .unwrap_or_else(|e| panic!("{label}: parse error\n{}", e.emit_to_string(text)));
    Validator::new(
        ValidationFlags::all(),
        Capabilities::SHADER_FLOAT16 | Capabilities::SUBGROUP,
    )
    .validate(&module)
    .unwrap_or_else(|e| panic!("{label}: validation error\n{}", e.emit_to_string(text)));
    module
}

#[test]
fn every_wgsl_variant_validates_with_naga() {
    let variants = all_variants();
    // 2 storages each, twice for the vec4 file and for the 2 that reduce.
    let reducing = SOURCES.iter().filter(|s| s.reduces).count();
    assert_eq!(reducing, 2);
    assert_eq!(
        variants.len(),
        2 * SOURCES.len() + 2 + 2 * reducing,
        "variants: {variants:?}"
    );
    for (label, text) in &variants {
        validate(label, text);
        println!("naga: {label} ok");
    }
}

#[test]
fn every_kernel_entry_point_exists_with_its_bindings() {
    for k in Kernel::ALL {
        for (storage, reduce) in [
            (Storage::F16, Reduce::Workgroup),
            (Storage::F32, Reduce::Subgroup),
        ] {
            let text = compose(k.source(), storage, k.source().vector, reduce);
            let m = validate(k.source().name, &text);
            let ep = m
                .entry_points
                .iter()
                .find(|e| e.name == k.entry())
                .unwrap_or_else(|| panic!("{}: no entry point {}", k.source().name, k.entry()));
            assert_eq!(ep.stage, naga::ShaderStage::Compute);
            // Every binding the host binds is declared in the module.
            for &(binding, _) in k.bindings().iter().chain(&[(0, true)]) {
                assert!(
                    m.global_variables.iter().any(|(_, g)| g
                        .binding
                        .as_ref()
                        .is_some_and(|b| b.group == 0 && b.binding == binding)),
                    "{}: binding {binding} missing",
                    k.entry()
                );
            }
        }
    }
}

#[test]
fn f32_workgroup_variants_need_no_capability() {
    for (label, text) in all_variants()
        .iter()
        .filter(|(l, _)| l.contains("F32") && !l.contains("subgroup"))
    {
        let module = naga::front::wgsl::parse_str(text).unwrap();
        Validator::new(ValidationFlags::all(), Capabilities::empty())
            .validate(&module)
            .unwrap_or_else(|e| panic!("{label}: {e:?}"));
    }
}
