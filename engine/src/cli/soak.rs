//! `fastslow soak`: a long run of the agent ([`crate::soak`]) on the tiny
//! preset built in memory (or a checkpoint), printing how host and device
//! memory behaved and whether the cache ever passed the window cap.

use crate::agent::AgentConfig;
use crate::backend::Backend;
use crate::checkpoint::Checkpoint;
use crate::error::{EngineError, Result};
use crate::model::Model;
use crate::soak::{self, SoakConfig};
use crate::synth::{self, Preset};
use fastslow_loader::DType;
use std::path::Path;
use std::sync::Arc;

pub fn run<B: Backend>(
    backend: B,
    model_dir: Option<&Path>,
    cfg: &AgentConfig,
    script: &SoakConfig,
) -> Result<()> {
    let (model, what) = match model_dir {
        Some(dir) => {
            let ck = Checkpoint::open(dir)?;
            (
                super::load_model(backend, &ck)?,
                format!("checkpoint {}", dir.display()),
            )
        }
        None => {
            let mc = Preset::Tiny.config();
            let w = synth::in_memory(&mc, script.seed, DType::F32);
            (Model::load(backend, &w, &mc)?, "tiny preset".to_string())
        }
    };
    let model = Arc::new(model);
    println!(
        "fastslow soak on {}: {what}, mode {}, {} execution, k {}, window cap {} (keep {}); {} ticks, instruction every {}, notice every {}, reset every {}, memory sampled every {} ticks",
        model.backend.name(),
        cfg.mode,
        cfg.execution,
        cfg.k,
        cfg.window_cap,
        cfg.keep_on_cap,
        script.ticks,
        script.instruction_every,
        script.notice_every,
        script.reset_every,
        script.sample_every
    );
    let report = soak::run(model, cfg, script)?;
    print!("{}", report.summary());
    if let Some(first) = report.violations.first() {
        return Err(EngineError::Backend(format!(
            "soak: the published cache passed the window cap or the capacity at {} ticks; the first: {first}",
            report.violations.len()
        )));
    }
    Ok(())
}
