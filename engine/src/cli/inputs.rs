//! Reading the `prefill` input and `replay` episode files: every tensor is
//! checked for presence, dtype and shape, and every problem is reported at
//! once, naming the file and the tensor. [`read_prefill_input`] and
//! [`read_episode`] are the whole of that reading (the commands call them;
//! the fuzz targets and their corpus replay call them on bytes).

use crate::checkpoint::ModelConfig;
use fastslow_loader::{DType, LoadError, Problem, SafeTensorsFile, TensorStore, TensorView};
use std::path::Path;

/// One input file and the problems found so far.
pub struct InputFile {
    pub store: TensorStore,
    pub problems: Vec<Problem>,
    path: std::path::PathBuf,
}

/// A dimension of an expected shape: a fixed size, or any size (bound to the
/// first tensor that names it).
#[derive(Debug, Clone, Copy)]
pub enum Dim {
    Is(usize),
    Any(&'static str),
}

const FLOATS: &[DType] = &[DType::F16, DType::BF16, DType::F32];
const INTS: &[DType] = &[DType::I32, DType::I64];

impl InputFile {
    pub fn open(path: &Path) -> Result<InputFile, LoadError> {
        Ok(InputFile {
            store: TensorStore::open_file(path)?,
            problems: Vec::new(),
            path: path.to_path_buf(),
        })
    }

    /// A file held in memory, validated as [`InputFile::open`] validates one
    /// on disk; `path` names it in problems.
    pub fn from_bytes(
        path: &Path,
        bytes: impl Into<std::sync::Arc<[u8]>>,
    ) -> Result<InputFile, LoadError> {
        Ok(InputFile {
            store: TensorStore::from_file(SafeTensorsFile::from_bytes(path, bytes)?),
            problems: Vec::new(),
            path: path.to_path_buf(),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn problem(&mut self, tensor: &str, msg: String) {
        self.problems
            .push(Problem::tensor(Some(&self.path), tensor, msg));
    }

    fn check(
        &mut self,
        name: &str,
        dtypes: &[DType],
        shape: &[Dim],
        sizes: &mut Vec<(&'static str, usize)>,
        optional: bool,
    ) -> bool {
        let Some(t) = self.store.get(name) else {
            if !optional {
                self.problem(name, "missing".into());
            }
            return false;
        };
        let (dtype, got) = (t.dtype, t.shape.to_vec());
        let mut ok = true;
        if !dtypes.contains(&dtype) {
            let want: Vec<&str> = dtypes.iter().map(|d| d.as_str()).collect();
            self.problem(
                name,
                format!("dtype {dtype}, expected {}", want.join(" or ")),
            );
            ok = false;
        }
        let expected: Vec<String> = shape
            .iter()
            .map(|d| match d {
                Dim::Is(n) => n.to_string(),
                Dim::Any(s) => s.to_string(),
            })
            .collect();
        let shape_msg = || format!("shape {got:?}, expected [{}]", expected.join(", "));
        if got.len() != shape.len() {
            self.problem(name, shape_msg());
            return false;
        }
        for (g, d) in got.iter().zip(shape) {
            let fits = match d {
                Dim::Is(n) => g == n,
                Dim::Any(sym) => match sizes.iter().find(|(s, _)| s == sym) {
                    Some((_, n)) => g == n,
                    None => {
                        sizes.push((sym, *g));
                        true
                    }
                },
            };
            if !fits {
                let bound: Vec<String> = sizes.iter().map(|(s, n)| format!("{s} = {n}")).collect();
                self.problem(name, format!("{} (with {})", shape_msg(), bound.join(", ")));
                return false;
            }
        }
        ok
    }

    /// Checks a required float tensor.
    pub fn floats(
        &mut self,
        name: &str,
        shape: &[Dim],
        sizes: &mut Vec<(&'static str, usize)>,
    ) -> bool {
        self.check(name, FLOATS, shape, sizes, false)
    }

    /// Checks a required integer tensor.
    pub fn ints(
        &mut self,
        name: &str,
        shape: &[Dim],
        sizes: &mut Vec<(&'static str, usize)>,
    ) -> bool {
        self.check(name, INTS, shape, sizes, false)
    }

    /// Checks an optional tensor; `true` when present and right.
    pub fn optional(
        &mut self,
        name: &str,
        float: bool,
        shape: &[Dim],
        sizes: &mut Vec<(&'static str, usize)>,
    ) -> bool {
        self.check(name, if float { FLOATS } else { INTS }, shape, sizes, true)
    }

    pub fn view(&self, name: &str) -> TensorView<'_> {
        self.store.get(name).expect("checked")
    }

    pub fn f32s(&self, name: &str) -> Vec<f32> {
        self.view(name).to_f32().expect("checked float")
    }

    /// Token ids, each checked to fit `u32` and the vocabulary.
    pub fn token_ids(&mut self, name: &str, vocab: usize) -> Vec<u32> {
        let ids = self.view(name).to_i64().expect("checked int");
        if let Some(bad) = ids.iter().find(|&&i| i < 0 || i as usize >= vocab) {
            self.problem(
                name,
                format!("token id {bad} is outside the vocabulary of {vocab}"),
            );
        }
        ids.iter()
            .map(|&i| i.clamp(0, u32::MAX as i64) as u32)
            .collect()
    }

    /// Fails with every problem found, if any.
    pub fn finish(&mut self) -> Result<(), LoadError> {
        LoadError::check(std::mem::take(&mut self.problems))
    }

    /// Rejects NaN and infinity in a float tensor.
    pub fn finite(&mut self, name: &str, vals: &[f32]) {
        if let Some(i) = vals.iter().position(|v| !v.is_finite()) {
            self.problem(name, format!("value {i} is {}", vals[i]));
        }
    }
}

/// A `prefill` input: `instruction` I32 `[T]`, `frames` `[F, n_visual,
/// hidden]`, optional `notice` I32 `[M]` with `notice_frame` I32 `[1]`.
#[derive(Debug, Clone, PartialEq)]
pub struct PrefillInput {
    pub instruction: Vec<u32>,
    /// `F * n_visual * hidden` values, frame after frame.
    pub frames: Vec<f32>,
    /// The notice tokens and the index of the frame they precede (0..=F).
    pub notice: Option<(Vec<u32>, usize)>,
}

/// Checks and reads a `prefill` input against the model's config: every
/// problem of the file at once.
pub fn read_prefill_input(mut f: InputFile, c: &ModelConfig) -> Result<PrefillInput, LoadError> {
    let input = f.path.clone();
    let (hidden, nv) = (c.backbone.hidden_size, c.expert.n_visual);
    let mut sizes = Vec::new();
    f.ints("instruction", &[Dim::Any("T")], &mut sizes);
    f.floats(
        "frames",
        &[Dim::Any("F"), Dim::Is(nv), Dim::Is(hidden)],
        &mut sizes,
    );
    let has_notice = f.optional("notice", false, &[Dim::Any("M")], &mut sizes);
    let has_notice_frame = f.optional("notice_frame", false, &[Dim::Is(1)], &mut sizes);
    if f.store.contains("notice") != f.store.contains("notice_frame") {
        f.problems.push(Problem::file(
            &input,
            "`notice` and `notice_frame` go together",
        ));
    }
    f.finish()?;
    let vocab = c.backbone.vocab_size;
    let instruction = f.token_ids("instruction", vocab);
    if instruction.is_empty() {
        f.problems
            .push(Problem::tensor(Some(&input), "instruction", "is empty"));
    }
    let frames = f.f32s("frames");
    f.finite("frames", &frames);
    let notice = if has_notice && has_notice_frame {
        let tokens = f.token_ids("notice", vocab);
        let at = f.view("notice_frame").to_i64().expect("checked int")[0];
        let n_frames = frames.len() / (nv * hidden);
        if at < 0 || at as usize > n_frames {
            f.problems.push(Problem::tensor(
                Some(&input),
                "notice_frame",
                format!("{at} is not a frame index in 0..={n_frames}"),
            ));
        }
        Some((tokens, at.max(0) as usize))
    } else {
        None
    };
    f.finish()?;
    Ok(PrefillInput {
        instruction,
        frames,
        notice,
    })
}

/// A `replay` episode: `instruction` I32 `[T]`, `frames` `[ticks, n_visual,
/// hidden]`, `speed` `[ticks]`, `target` `[ticks, 2]`, `control` `[ticks,
/// 3]`, optional `prev_waypoints` `[ticks, n_waypoints, 2]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub instruction: Vec<u32>,
    pub frames: Vec<f32>,
    pub speed: Vec<f32>,
    pub target: Vec<f32>,
    pub control: Vec<f32>,
    pub prev_waypoints: Option<Vec<f32>>,
}

impl Episode {
    pub fn ticks(&self) -> usize {
        self.speed.len()
    }
}

/// Checks and reads a `replay` episode against the model's config: every
/// problem of the file at once.
pub fn read_episode(mut f: InputFile, c: &ModelConfig) -> Result<Episode, LoadError> {
    let (hidden, nv, nw) = (
        c.backbone.hidden_size,
        c.expert.n_visual,
        c.expert.n_waypoints,
    );
    let mut sizes = Vec::new();
    f.ints("instruction", &[Dim::Any("T")], &mut sizes);
    f.floats(
        "frames",
        &[Dim::Any("ticks"), Dim::Is(nv), Dim::Is(hidden)],
        &mut sizes,
    );
    f.floats("speed", &[Dim::Any("ticks")], &mut sizes);
    f.floats("target", &[Dim::Any("ticks"), Dim::Is(2)], &mut sizes);
    f.floats("control", &[Dim::Any("ticks"), Dim::Is(3)], &mut sizes);
    let teacher = f.optional(
        "prev_waypoints",
        true,
        &[Dim::Any("ticks"), Dim::Is(nw), Dim::Is(2)],
        &mut sizes,
    );
    f.finish()?;
    let instruction = f.token_ids("instruction", c.backbone.vocab_size);
    let frames = f.f32s("frames");
    let speed = f.f32s("speed");
    let target = f.f32s("target");
    let control = f.f32s("control");
    let prev = teacher.then(|| f.f32s("prev_waypoints"));
    for (name, v) in [
        ("frames", &frames),
        ("speed", &speed),
        ("target", &target),
        ("control", &control),
    ] {
        f.finite(name, v);
    }
    if let Some(p) = &prev {
        f.finite("prev_waypoints", p);
    }
    f.finish()?;
    Ok(Episode {
        instruction,
        frames,
        speed,
        target,
        control,
        prev_waypoints: prev,
    })
}
