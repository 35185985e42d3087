//! One memory-mapped safetensors file: an 8-byte little-endian header length,
//! a JSON header (`name -> {dtype, shape, data_offsets}` plus an optional
//! `__metadata__` string map), then the data region. Everything is checked
//! before a single tensor is read, and bad files produce problems, not panics.

use crate::dtype::DType;
use crate::error::{LoadError, Problem};
use crate::json::Json;
use memmap2::Mmap;
use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The largest JSON header accepted (the format's own reference reader uses
/// the same bound); a larger claim is refused before anything is allocated.
pub const MAX_HEADER_BYTES: u64 = 100 * 1024 * 1024;

/// Where one tensor lives inside its file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorInfo {
    pub dtype: DType,
    pub shape: Vec<usize>,
    /// Byte range inside the data region.
    pub begin: usize,
    pub end: usize,
}

impl TensorInfo {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

/// A borrowed tensor: its bytes point into the memory map.
#[derive(Debug, Clone, Copy)]
pub struct TensorView<'a> {
    pub name: &'a str,
    pub file: &'a Path,
    pub dtype: DType,
    pub shape: &'a [usize],
    pub bytes: &'a [u8],
}

impl TensorView<'_> {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// The values as f32, for float dtypes.
    pub fn to_f32(&self) -> Result<Vec<f32>, LoadError> {
        crate::dtype::floats_to_f32(self.dtype, self.bytes)
            .ok_or_else(|| self.wrong_kind("a float"))
    }

    /// The values as f16, for float dtypes (F32 and BF16 are rounded).
    pub fn to_f16(&self) -> Result<Vec<half::f16>, LoadError> {
        crate::dtype::floats_to_f16(self.dtype, self.bytes)
            .ok_or_else(|| self.wrong_kind("a float"))
    }

    /// The values as i64, for integer dtypes.
    pub fn to_i64(&self) -> Result<Vec<i64>, LoadError> {
        crate::dtype::ints_to_i64(self.dtype, self.bytes)
            .ok_or_else(|| self.wrong_kind("an integer"))
    }

    fn wrong_kind(&self, want: &str) -> LoadError {
        LoadError::one(Problem::tensor(
            Some(self.file),
            self.name,
            format!("dtype {} is not {want} type", self.dtype),
        ))
    }
}

/// A parsed header: tensors by name and the `__metadata__` strings.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Header {
    pub tensors: BTreeMap<String, TensorInfo>,
    pub metadata: BTreeMap<String, String>,
}

/// The bytes of a file: memory-mapped, or held in memory (tests, fuzzing).
#[derive(Debug)]
enum Bytes {
    Mapped(Mmap),
    Owned(Arc<[u8]>),
}

impl std::ops::Deref for Bytes {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        match self {
            Bytes::Mapped(m) => m,
            Bytes::Owned(v) => v,
        }
    }
}

/// An open, validated safetensors file.
#[derive(Debug)]
pub struct SafeTensorsFile {
    path: PathBuf,
    mmap: Bytes,
    data_start: usize,
    tensors: BTreeMap<String, TensorInfo>,
    metadata: BTreeMap<String, String>,
}

impl SafeTensorsFile {
    /// Opens and validates `path`; every problem of the header is reported at once.
    pub fn open(path: &Path) -> Result<SafeTensorsFile, LoadError> {
        let file = File::open(path)
            .map_err(|e| LoadError::one(Problem::file(path, format!("cannot open: {e}"))))?;
        let len = file
            .metadata()
            .map_err(|e| LoadError::one(Problem::file(path, format!("cannot stat: {e}"))))?
            .len();
        if len == 0 {
            return Err(LoadError::one(Problem::file(
                path,
                "truncated: the file is empty (no 8-byte header length)",
            )));
        }
        // SAFETY: the map is read-only; the engine never writes through it. A
        // file truncated by another process while mapped is outside what any
        // reader can guard against.
        let mmap = unsafe { Mmap::map(&file) }
            .map_err(|e| LoadError::one(Problem::file(path, format!("cannot memory-map: {e}"))))?;
        Self::validated(path, Bytes::Mapped(mmap))
    }

    /// A file held in memory, validated exactly as [`SafeTensorsFile::open`]
    /// validates a file on disk; `path` names it in problems (tests, fuzzing).
    pub fn from_bytes(
        path: &Path,
        bytes: impl Into<Arc<[u8]>>,
    ) -> Result<SafeTensorsFile, LoadError> {
        Self::validated(path, Bytes::Owned(bytes.into()))
    }

    fn validated(path: &Path, mmap: Bytes) -> Result<SafeTensorsFile, LoadError> {
        let (data_start, tensors, metadata) = parse(path, &mmap)?;
        Ok(SafeTensorsFile {
            path: path.to_path_buf(),
            mmap,
            data_start,
            tensors,
            metadata,
        })
    }

    /// Parses a file held in memory (tests, fuzzing).
    pub fn parse_bytes(path: &Path, bytes: &[u8]) -> Result<Header, LoadError> {
        parse(path, bytes).map(|(_, tensors, metadata)| Header { tensors, metadata })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.metadata
    }

    pub fn tensors(&self) -> &BTreeMap<String, TensorInfo> {
        &self.tensors
    }

    /// Bytes of the whole file.
    pub fn file_bytes(&self) -> usize {
        self.mmap.len()
    }

    pub fn get(&self, name: &str) -> Option<TensorView<'_>> {
        let (key, info) = self.tensors.get_key_value(name)?;
        let data = &self.mmap[self.data_start..];
        Some(TensorView {
            name: key,
            file: &self.path,
            dtype: info.dtype,
            shape: &info.shape,
            bytes: &data[info.begin..info.end],
        })
    }

    /// The tensor, or a problem naming the file and the tensor.
    pub fn require(&self, name: &str) -> Result<TensorView<'_>, LoadError> {
        self.get(name)
            .ok_or_else(|| LoadError::one(Problem::tensor(Some(&self.path), name, "missing")))
    }
}

type Parsed = (
    usize,
    BTreeMap<String, TensorInfo>,
    BTreeMap<String, String>,
);

fn parse(path: &Path, bytes: &[u8]) -> Result<Parsed, LoadError> {
    let fail = |m: String| LoadError::one(Problem::file(path, m));
    let len = bytes.len() as u64;
    if len < 8 {
        return Err(fail(format!(
            "truncated: the file is {len} bytes, shorter than the 8-byte header length"
        )));
    }
    let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap());
    if header_len > MAX_HEADER_BYTES {
        return Err(fail(format!(
            "bad header: it claims {header_len} bytes, over the {MAX_HEADER_BYTES}-byte limit"
        )));
    }
    if 8 + header_len > len {
        return Err(fail(format!(
            "truncated: the header claims {header_len} bytes but only {} follow the length",
            len - 8
        )));
    }
    let data_start = 8 + header_len as usize;
    let data_len = bytes.len() - data_start;
    let header = Json::parse(&bytes[8..data_start])
        .map_err(|e| fail(format!("bad header: not valid JSON ({e})")))?;
    let Json::Object(entries) = header else {
        return Err(fail("bad header: the JSON header is not an object".into()));
    };

    let mut problems = Vec::new();
    let mut tensors = BTreeMap::new();
    let mut metadata = BTreeMap::new();
    let mut seen_metadata = false;
    // A name given twice is ambiguous (a JSON reader keeps one of the two):
    // refused, once per name.
    let mut seen = std::collections::HashSet::new();
    let mut twice = std::collections::HashSet::new();
    for (name, entry) in entries {
        if name == "__metadata__" {
            if std::mem::replace(&mut seen_metadata, true) {
                problems.push(Problem::file(
                    path,
                    "bad header: __metadata__ is given twice",
                ));
                continue;
            }
            match entry {
                Json::Object(m) => {
                    for (k, v) in m {
                        match v {
                            Json::Scalar(serde_json::Value::String(s)) => {
                                if metadata.insert(k.clone(), s).is_some() {
                                    problems.push(Problem::file(
                                        path,
                                        format!(
                                            "bad header: __metadata__ key `{k}` is given twice"
                                        ),
                                    ));
                                }
                            }
                            _ => problems.push(Problem::file(
                                path,
                                format!("bad header: __metadata__ value of `{k}` is not a string"),
                            )),
                        }
                    }
                }
                _ => problems.push(Problem::file(
                    path,
                    "bad header: __metadata__ is not an object",
                )),
            }
            continue;
        }
        if !seen.insert(name.clone()) {
            if twice.insert(name.clone()) {
                tensors.remove(&name);
                problems.push(Problem::tensor(
                    Some(path),
                    &name,
                    "bad header: this tensor name is given twice",
                ));
            }
            continue;
        }
        match parse_entry(&entry.into_value(), data_len) {
            Ok(info) => {
                tensors.insert(name, info);
            }
            Err(m) => problems.push(Problem::tensor(Some(path), &name, m)),
        }
    }

    // Tensors must not share bytes: a writer that overlaps them is corrupt.
    let mut spans: Vec<(&String, &TensorInfo)> =
        tensors.iter().filter(|(_, i)| i.end > i.begin).collect();
    spans.sort_by_key(|(_, i)| (i.begin, i.end));
    for pair in spans.windows(2) {
        let ((a, ia), (b, ib)) = (pair[0], pair[1]);
        if ib.begin < ia.end {
            problems.push(Problem::tensor(
                Some(path),
                b,
                format!(
                    "data_offsets [{}, {}] overlap tensor `{a}` at [{}, {}]",
                    ib.begin, ib.end, ia.begin, ia.end
                ),
            ));
        }
    }
    LoadError::check(problems)?;
    Ok((data_start, tensors, metadata))
}

fn parse_entry(entry: &serde_json::Value, data_len: usize) -> Result<TensorInfo, String> {
    let obj = entry
        .as_object()
        .ok_or("bad header: entry is not an object")?;
    let dtype_str = obj
        .get("dtype")
        .and_then(|v| v.as_str())
        .ok_or("bad header: no `dtype` string")?;
    let dtype = DType::parse(dtype_str).ok_or_else(|| format!("unsupported dtype {dtype_str}"))?;
    let shape: Vec<usize> = obj
        .get("shape")
        .and_then(|v| v.as_array())
        .ok_or("bad header: no `shape` array")?
        .iter()
        .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()))
        .collect::<Option<_>>()
        .ok_or("bad header: `shape` holds something other than non-negative integers")?;
    let offsets: Vec<usize> = obj
        .get("data_offsets")
        .and_then(|v| v.as_array())
        .filter(|a| a.len() == 2)
        .ok_or("bad header: no `data_offsets` pair")?
        .iter()
        .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()))
        .collect::<Option<_>>()
        .ok_or("bad header: `data_offsets` are not non-negative integers")?;
    let (begin, end) = (offsets[0], offsets[1]);
    let numel = shape
        .iter()
        .try_fold(1usize, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| format!("shape {shape:?} overflows"))?;
    let want = numel
        .checked_mul(dtype.size())
        .ok_or_else(|| format!("shape {shape:?} overflows"))?;
    if begin > end {
        return Err(format!("data_offsets [{begin}, {end}] run backwards"));
    }
    if end > data_len {
        return Err(format!(
            "truncated or out of bounds: data_offsets [{begin}, {end}] end past the data region of {data_len} bytes"
        ));
    }
    if end - begin != want {
        return Err(format!(
            "{} bytes disagree with dtype {dtype} and shape {shape:?} ({want} bytes expected)",
            end - begin
        ));
    }
    Ok(TensorInfo {
        dtype,
        shape,
        begin,
        end,
    })
}
