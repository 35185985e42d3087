//! The CPU reference against Hugging Face transformers and a PyTorch expert
//! written from DESIGN.md, on the fixture of `tests/fixtures/make_fixture.py`
//! (a random LlamaModel with grouped heads and linear rope scaling, saved
//! with `save_pretrained`; inputs with a notice between two frames).
//! Tolerance: relative L2 under 1e-4 in f32.

use fastslow::backend::{Backend, DeviceTensor};
use fastslow::cache::{plan, FrameRef};
use fastslow::model::Workspace;
use fastslow::{Checkpoint, CpuBackend, Model};
use fastslow_loader::SafeTensorsFile;
use fastslow_tests::{fixtures, rel_l2};

const TOL: f64 = 1e-4;

#[test]
fn backbone_heads_and_expert_match_transformers_and_pytorch() {
    let dir = fixtures().join("hf_tiny");
    let io_path = fixtures().join("hf_tiny_io.safetensors");
    // Never pass silently: the fixture files are checked in and must be there.
    assert!(
        dir.join("config.json").exists(),
        "missing fixture {}; run tests/fixtures/make_fixture.py",
        dir.display()
    );
    assert!(io_path.exists(), "missing fixture {}", io_path.display());

    let ck = Checkpoint::open(&dir).expect("fixture checkpoint validates");
    assert_eq!(
        ck.config.backbone.rope_linear_factor, 2.0,
        "fixture exercises linear rope scaling"
    );
    assert_eq!(
        ck.config.backbone.num_key_value_heads, 2,
        "fixture exercises grouped heads"
    );
    let model = Model::load(CpuBackend, &ck, &ck.config).unwrap();
    let io = SafeTensorsFile::open(&io_path).unwrap();
    let t = |n: &str| io.require(n).unwrap();
    let ints = |n: &str| t(n).to_i64().unwrap();

    let instruction: Vec<u32> = ints("instruction").iter().map(|&i| i as u32).collect();
    let notice: Vec<u32> = ints("notice").iter().map(|&i| i as u32).collect();
    let notice_frame = ints("notice_frame")[0] as usize;
    let frames = t("frames").to_f32().unwrap();
    let hidden = model.config.backbone.hidden_size;
    let frame_refs: Vec<FrameRef<'_>> = frames
        .chunks_exact(4 * hidden)
        .enumerate()
        .map(|(i, f)| FrameRef {
            tick: i as u64,
            tokens: f,
        })
        .collect();
    let (pieces, layout) = plan(&instruction, &frame_refs, Some((&notice, notice_frame)), 4);
    let n = layout.len();
    assert_eq!(n, 22);

    let b = &model.backend;
    let mut kv = b.alloc_kv(model.kv_shape(n)).unwrap();
    let mut ws = Workspace::new(b, &model.backbone.stack, n).unwrap();
    model
        .backbone
        .forward(b, &pieces, &mut kv, 0, &mut ws)
        .unwrap();
    assert_eq!(ws.h.rows(), n);

    let mut report = Vec::new();
    let mut check = |what: &str, got: &[f32], want: &[f32]| {
        let e = rel_l2(got, want);
        report.push(format!("{what}: rel L2 {e:.2e}"));
        assert!(e < TOL, "{what}: relative L2 {e:.3e} over {TOL:e}");
    };
    check(
        "hidden",
        &b.read(&ws.h).unwrap(),
        &t("hidden").to_f32().unwrap(),
    );
    for layer in [0, 1] {
        let (k, v) = b.read_kv(&kv, layer, n).unwrap();
        check(
            &format!("k_layer{layer}"),
            &k,
            &t(&format!("k_layer{layer}")).to_f32().unwrap(),
        );
        check(
            &format!("v_layer{layer}"),
            &v,
            &t(&format!("v_layer{layer}")).to_f32().unwrap(),
        );
    }
    let heads = model
        .heads
        .run(b, &ws.h, &layout.frame_last_tokens())
        .unwrap();
    let wp: Vec<f32> = heads
        .waypoints
        .iter()
        .flatten()
        .flatten()
        .copied()
        .collect();
    check(
        "waypoints_predictor",
        &wp,
        &t("waypoints").to_f32().unwrap(),
    );
    let end: Vec<f32> = heads.end_logits.iter().flatten().copied().collect();
    check("end_predictor", &end, &t("end_logits").to_f32().unwrap());

    let state = t("expert_state").to_f32().unwrap();
    let frame = t("expert_frame").to_f32().unwrap();
    let want = t("expert_waypoints").to_f32().unwrap();
    let mut ews = model.expert.workspace(b).unwrap();
    for (i, n_visible) in ints("expert_n_visible").into_iter().enumerate() {
        let got = model
            .expert
            .forward(b, &state, &frame, &kv, n_visible as usize, &mut ews)
            .unwrap();
        let got: Vec<f32> = got.iter().flatten().copied().collect();
        check(
            &format!("expert (n_visible {n_visible})"),
            &got,
            &want[i * 10..(i + 1) * 10],
        );
    }
    println!(
        "against transformers / PyTorch (tolerance {TOL:e}):\n  {}",
        report.join("\n  ")
    );
}
