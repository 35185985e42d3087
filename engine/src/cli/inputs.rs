//! Reading the `prefill` input and `replay` episode files: every tensor is
//! checked for presence, dtype and shape, and every problem is reported at
//! once, naming the file and the tensor.

use fastslow_loader::{DType, LoadError, Problem, TensorStore, TensorView};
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
