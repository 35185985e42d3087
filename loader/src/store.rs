//! A set of safetensors files seen as one name space: a single file, or the
//! shards named by a Hugging Face `model.safetensors.index.json`.

use crate::error::{LoadError, Problem};
use crate::safetensors::{SafeTensorsFile, TensorView};
use crate::DType;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The largest shard index read (real ones are tens of kilobytes); a larger
/// file is refused before it is read.
pub const MAX_INDEX_BYTES: u64 = crate::safetensors::MAX_HEADER_BYTES;

/// The expected name and shape of one tensor.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<usize>,
}

impl TensorSpec {
    pub fn new(name: impl Into<String>, shape: &[usize]) -> TensorSpec {
        TensorSpec {
            name: name.into(),
            shape: shape.to_vec(),
        }
    }
}

/// Tensors of one or more files, by name.
#[derive(Debug)]
pub struct TensorStore {
    files: Vec<SafeTensorsFile>,
    by_name: BTreeMap<String, usize>,
}

impl TensorStore {
    /// Opens one safetensors file.
    pub fn open_file(path: &Path) -> Result<TensorStore, LoadError> {
        Ok(Self::from_file(SafeTensorsFile::open(path)?))
    }

    /// One file already opened (or held in memory).
    pub fn from_file(file: SafeTensorsFile) -> TensorStore {
        let by_name = file.tensors().keys().map(|k| (k.clone(), 0)).collect();
        TensorStore {
            files: vec![file],
            by_name,
        }
    }

    /// Opens `dir/{stem}.safetensors.index.json` and its shards when the index
    /// exists, else `dir/{stem}.safetensors`.
    pub fn open_dir(dir: &Path, stem: &str) -> Result<TensorStore, LoadError> {
        let index = dir.join(format!("{stem}.safetensors.index.json"));
        let single = dir.join(format!("{stem}.safetensors"));
        if index.exists() {
            Self::open_index(&index)
        } else if single.exists() {
            Self::open_file(&single)
        } else {
            Err(LoadError::one(Problem::file(
                dir,
                format!(
                    "no `{}` nor `{}` in this directory",
                    single.file_name().unwrap().to_string_lossy(),
                    index.file_name().unwrap().to_string_lossy()
                ),
            )))
        }
    }

    /// Opens a shard index and every shard it names, reporting every problem
    /// of every shard at once.
    pub fn open_index(index: &Path) -> Result<TensorStore, LoadError> {
        let text = crate::json::read_text_limited(index, MAX_INDEX_BYTES)
            .map_err(|m| LoadError::one(Problem::file(index, m)))?;
        Self::from_index(index, &text, &mut |path| {
            path.exists().then(|| SafeTensorsFile::open(path))
        })
    }

    /// The store of the shard index `text` (read from `index`): `open_shard`
    /// opens the shard at a path in the index's directory, or says it is
    /// absent (`None`). [`TensorStore::open_index`] opens them from disk;
    /// tests and fuzzing hold them in memory.
    pub fn from_index(
        index: &Path,
        text: &str,
        open_shard: &mut dyn FnMut(&Path) -> Option<Result<SafeTensorsFile, LoadError>>,
    ) -> Result<TensorStore, LoadError> {
        let fail = |m: String| LoadError::one(Problem::file(index, m));
        let json = crate::json::Json::parse(text.as_bytes())
            .map_err(|e| fail(format!("bad index: not valid JSON ({e})")))?;
        let maps: Vec<&crate::json::Json> = match &json {
            crate::json::Json::Object(top) => top
                .iter()
                .filter(|(k, _)| k == "weight_map")
                .map(|(_, v)| v)
                .collect(),
            _ => Vec::new(),
        };
        let map = match maps.as_slice() {
            [crate::json::Json::Object(map)] => map,
            [_, _, ..] => return Err(fail("bad index: `weight_map` is given twice".into())),
            _ => return Err(fail("bad index: no `weight_map` object".into())),
        };
        let dir = index.parent().unwrap_or(Path::new("."));

        let mut problems = Vec::new();
        let mut shard_names: Vec<String> = Vec::new();
        let mut wanted: BTreeMap<String, String> = BTreeMap::new();
        let mut named_twice: BTreeMap<&str, usize> = BTreeMap::new();
        for (tensor, _) in map {
            *named_twice.entry(tensor.as_str()).or_insert(0) += 1;
        }
        for (tensor, n) in named_twice.iter().filter(|(_, n)| **n > 1) {
            problems.push(Problem::tensor(
                Some(index),
                tensor,
                format!("bad index: `weight_map` names this tensor {n} times"),
            ));
        }
        for (tensor, shard) in map {
            if named_twice[tensor.as_str()] > 1 {
                continue;
            }
            let crate::json::Json::Scalar(serde_json::Value::String(shard)) = shard else {
                problems.push(Problem::tensor(
                    Some(index),
                    tensor,
                    "bad index: shard name is not a string",
                ));
                continue;
            };
            if shard.is_empty()
                || shard == "."
                || shard == ".."
                || shard.contains('/')
                || shard.contains('\\')
            {
                problems.push(Problem::tensor(
                    Some(index),
                    tensor,
                    format!(
                        "bad index: shard `{shard}` is not a file name in the checkpoint directory"
                    ),
                ));
                continue;
            }
            if !shard_names.iter().any(|s| s == shard) {
                shard_names.push(shard.to_string());
            }
            wanted.insert(tensor.clone(), shard.to_string());
        }

        let mut files = Vec::new();
        let mut file_of_shard: BTreeMap<String, usize> = BTreeMap::new();
        for shard in &shard_names {
            let path: PathBuf = dir.join(shard);
            match open_shard(&path) {
                None => problems.push(Problem::file(
                    &path,
                    format!("shard named by {} is absent", index.display()),
                )),
                Some(Ok(f)) => {
                    file_of_shard.insert(shard.clone(), files.len());
                    files.push(f);
                }
                Some(Err(e)) => problems.extend(e.problems),
            }
        }

        let mut by_name = BTreeMap::new();
        for (tensor, shard) in &wanted {
            let Some(&fi) = file_of_shard.get(shard) else {
                continue;
            };
            if files[fi].tensors().contains_key(tensor) {
                by_name.insert(tensor.clone(), fi);
            } else {
                problems.push(Problem::tensor(
                    Some(files[fi].path()),
                    tensor,
                    format!("named by {} but not in this shard", index.display()),
                ));
            }
        }
        for (fi, f) in files.iter().enumerate() {
            for name in f.tensors().keys() {
                if named_twice.get(name.as_str()).is_some_and(|n| *n > 1) {
                    continue;
                }
                match wanted.get(name) {
                    None => problems.push(Problem::tensor(
                        Some(f.path()),
                        name,
                        format!("in this shard but not named by {}", index.display()),
                    )),
                    Some(s) if file_of_shard.get(s) != Some(&fi) => problems.push(Problem::tensor(
                        Some(f.path()),
                        name,
                        format!(
                            "also stored here, but {} names shard `{s}`",
                            index.display()
                        ),
                    )),
                    _ => {}
                }
            }
        }
        LoadError::check(problems)?;
        Ok(TensorStore { files, by_name })
    }

    pub fn get(&self, name: &str) -> Option<TensorView<'_>> {
        self.files[*self.by_name.get(name)?].get(name)
    }

    /// The tensor, or an error naming it.
    pub fn require(&self, name: &str) -> Result<TensorView<'_>, LoadError> {
        self.get(name).ok_or_else(|| {
            LoadError::one(Problem::tensor(
                self.files.first().map(|f| f.path()),
                name,
                "missing",
            ))
        })
    }

    pub fn contains(&self, name: &str) -> bool {
        self.by_name.contains_key(name)
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.by_name.keys().map(String::as_str)
    }

    pub fn len(&self) -> usize {
        self.by_name.len()
    }

    pub fn is_empty(&self) -> bool {
        self.by_name.is_empty()
    }

    pub fn files(&self) -> &[SafeTensorsFile] {
        &self.files
    }

    /// A `__metadata__` entry of any of the files.
    pub fn metadata(&self, key: &str) -> Option<&str> {
        self.files
            .iter()
            .find_map(|f| f.metadata().get(key).map(String::as_str))
    }

    /// Checks presence, dtype and shape of every expected tensor, and that no
    /// tensor is unexpected (`ignored` names those a checkpoint may carry and
    /// the engine does not use, such as `lm_head.weight`). Returns every
    /// problem found.
    pub fn check(&self, specs: &[TensorSpec], ignored: &dyn Fn(&str) -> bool) -> Vec<Problem> {
        let mut problems = Vec::new();
        let file0 = self.files.first().map(|f| f.path());
        for spec in specs {
            match self.get(&spec.name) {
                None => problems.push(Problem::tensor(
                    file0,
                    &spec.name,
                    format!("missing (expected shape {:?})", spec.shape),
                )),
                Some(t) => {
                    if !t.dtype.is_float_weight() {
                        problems.push(Problem::tensor(
                            Some(t.file),
                            &spec.name,
                            format!(
                                "unsupported dtype {} for a weight (F16, BF16 or F32 expected)",
                                t.dtype
                            ),
                        ));
                    }
                    if t.shape != spec.shape.as_slice() {
                        problems.push(Problem::tensor(
                            Some(t.file),
                            &spec.name,
                            format!("shape {:?}, expected {:?}", t.shape, spec.shape),
                        ));
                    }
                }
            }
        }
        let expected: std::collections::HashSet<&str> =
            specs.iter().map(|s| s.name.as_str()).collect();
        for name in self.names() {
            if !expected.contains(name) && !ignored(name) {
                let file = self.get(name).map(|t| t.file);
                problems.push(Problem::tensor(file, name, "unexpected tensor"));
            }
        }
        problems
    }

    /// Counts of tensors by dtype, for the one conversion log line.
    pub fn dtype_counts(&self) -> BTreeMap<DType, usize> {
        let mut counts = BTreeMap::new();
        for name in self.names() {
            *counts.entry(self.get(name).unwrap().dtype).or_insert(0) += 1;
        }
        counts
    }
}
