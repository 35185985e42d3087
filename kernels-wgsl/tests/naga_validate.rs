//! Every WGSL source, in every variant the host composes (f16 and f32
//! storage; packed, vec4 and scalar loads for the projections; workgroup-tree and
//! subgroup reductions for the files that reduce), parses with naga's
//! WGSL front end and passes its validator (the same naga wgpu 30 runs), and
//! every kernel's entry point exists.

use fastslow_kernels_wgsl::shaders::{all_variants, compose, Kernel, Load, Reduce, SOURCES};
use fastslow_kernels_wgsl::Storage;
use naga::valid::{Capabilities, ValidationFlags, Validator};

fn validate(label: &str, text: &str) -> naga::Module {
    let module = naga::front::wgsl::parse_str(text)
        .unwrap_or_else(|e| panic!("{label}: parse error\n{}", e.emit_to_string(text)));
    Validator::new(
        ValidationFlags::all(),
        // unpack2x16float (the packed f16 loads) needs SHADER_FLOAT16_IN_FLOAT32,
        // which wgpu grants with DownlevelFlags::SHADER_F16_IN_F32; the host
        // composes that variant only on such adapters (Gpu::vector_load).
        Capabilities::SHADER_FLOAT16
            | Capabilities::SUBGROUP
            | Capabilities::SHADER_FLOAT16_IN_FLOAT32,
    )
    .validate(&module)
    .unwrap_or_else(|e| panic!("{label}: validation error\n{}", e.emit_to_string(text)));
    module
}

#[test]
fn every_wgsl_variant_validates_with_naga() {
    let variants = all_variants();
    // Per file: 2 storages, and for the 6 that use `V` (the projections,
    // the gather, the attention by row at one and two rows a workgroup of
    // 128 threads and one row at 256 and 512) 3 more loads (f16: packed and
    // vec4 besides scalar; f32: vec4); twice each for the 7 that take the
    // reduction prelude (the 6 that reduce and the skinny projections, for
    // their shuffles).
    let reducing = SOURCES.iter().filter(|s| s.reduces).count();
    assert_eq!(reducing, 7);
    let vector = SOURCES.iter().filter(|s| s.vector).count();
    assert_eq!(vector, 6);
    let expected: usize = SOURCES
        .iter()
        .map(|s| (if s.vector { 5 } else { 2 }) * (if s.reduces { 2 } else { 1 }))
        .sum();
    assert_eq!(variants.len(), expected, "variants: {variants:?}");
    for (label, text) in &variants {
        validate(label, text);
        println!("naga: {label} ok");
    }
}

#[test]
fn every_kernel_entry_point_exists_with_its_bindings() {
    for k in Kernel::ALL {
        for (storage, load, reduce) in [
            (Storage::F16, Load::Packed8, Reduce::Workgroup),
            (Storage::F32, Load::Vec4, Reduce::Subgroup),
        ] {
            let text = compose(k.source(), storage, load, reduce);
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
