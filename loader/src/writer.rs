//! Writes safetensors files atomically: everything goes to a temporary file
//! beside the target, which is renamed over it only once complete, so a
//! failed or interrupted write never leaves a half-written output.

use crate::dtype::DType;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// Name, type and shape of one tensor to be written.
#[derive(Debug, Clone)]
pub struct TensorHeader {
    pub name: String,
    pub dtype: DType,
    pub shape: Vec<usize>,
}

impl TensorHeader {
    pub fn new(name: impl Into<String>, dtype: DType, shape: &[usize]) -> TensorHeader {
        TensorHeader {
            name: name.into(),
            dtype,
            shape: shape.to_vec(),
        }
    }

    pub fn byte_len(&self) -> usize {
        self.shape.iter().product::<usize>() * self.dtype.size()
    }
}

/// Streams tensors into a new safetensors file in header order.
pub struct SafeTensorsWriter {
    target: PathBuf,
    tmp: PathBuf,
    out: Option<BufWriter<File>>,
    headers: Vec<TensorHeader>,
    next: usize,
}

/// The temporary path used while writing `target`.
pub fn temp_path(target: &Path) -> PathBuf {
    let name = target
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    target.with_file_name(format!(".{name}.{}.tmp", std::process::id()))
}

impl SafeTensorsWriter {
    /// Starts `target`: writes the header into a temporary file beside it.
    pub fn create(
        target: &Path,
        metadata: &BTreeMap<String, String>,
        headers: Vec<TensorHeader>,
    ) -> std::io::Result<SafeTensorsWriter> {
        let mut header = serde_json::Map::new();
        if !metadata.is_empty() {
            header.insert(
                "__metadata__".into(),
                serde_json::to_value(metadata).unwrap(),
            );
        }
        let mut offset = 0usize;
        for h in &headers {
            let end = offset + h.byte_len();
            header.insert(
                h.name.clone(),
                serde_json::json!({"dtype": h.dtype.as_str(), "shape": h.shape, "data_offsets": [offset, end]}),
            );
            offset = end;
        }
        let mut json = serde_json::to_vec(&serde_json::Value::Object(header)).unwrap();
        // The format pads the header with spaces so the data starts 8-aligned.
        while !json.len().is_multiple_of(8) {
            json.push(b' ');
        }
        let tmp = temp_path(target);
        let mut out = BufWriter::with_capacity(1 << 22, File::create(&tmp)?);
        let mut w = SafeTensorsWriter {
            target: target.to_path_buf(),
            tmp,
            out: None,
            headers,
            next: 0,
        };
        out.write_all(&(json.len() as u64).to_le_bytes())?;
        out.write_all(&json)?;
        w.out = Some(out);
        Ok(w)
    }

    /// The header of the tensor that `write_next` expects.
    pub fn next_header(&self) -> Option<&TensorHeader> {
        self.headers.get(self.next)
    }

    /// Writes the bytes of the next tensor; their length must match its header.
    pub fn write_next(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        let h = self.headers.get(self.next).ok_or_else(|| {
            std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "more tensors written than declared",
            )
        })?;
        if bytes.len() != h.byte_len() {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!(
                    "tensor `{}`: {} bytes given, {} declared",
                    h.name,
                    bytes.len(),
                    h.byte_len()
                ),
            ));
        }
        self.out.as_mut().unwrap().write_all(bytes)?;
        self.next += 1;
        Ok(())
    }

    /// Flushes, syncs and renames the file into place.
    pub fn finish(mut self) -> std::io::Result<()> {
        if self.next != self.headers.len() {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!("{} of {} tensors written", self.next, self.headers.len()),
            ));
        }
        let out = self.out.take().unwrap();
        let file = out.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        drop(file);
        std::fs::rename(&self.tmp, &self.target)
    }
}

impl Drop for SafeTensorsWriter {
    fn drop(&mut self) {
        if self.out.is_some() || self.tmp.exists() {
            self.out = None;
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// A whole small file at once.
pub fn write_safetensors(
    target: &Path,
    metadata: &BTreeMap<String, String>,
    tensors: &[(TensorHeader, &[u8])],
) -> std::io::Result<()> {
    let mut w = SafeTensorsWriter::create(
        target,
        metadata,
        tensors.iter().map(|(h, _)| h.clone()).collect(),
    )?;
    for (_, bytes) in tensors {
        w.write_next(bytes)?;
    }
    w.finish()
}

/// Writes `text` to `target` atomically (temporary file, then rename).
pub fn write_text_atomic(target: &Path, text: &str) -> std::io::Result<()> {
    let tmp = temp_path(target);
    let result = (|| {
        let mut f = File::create(&tmp)?;
        f.write_all(text.as_bytes())?;
        f.sync_all()
    })();
    match result.and_then(|_| std::fs::rename(&tmp, target)) {
        Ok(()) => Ok(()),
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}
