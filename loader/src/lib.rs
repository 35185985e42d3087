//! fastslow-loader: files and tensors, nothing of the model.
//!
//! - [`SafeTensorsFile`]: one memory-mapped safetensors file, its header
//!   validated (offsets, byte lengths, overlaps, header size) before use.
//! - [`TensorStore`]: one file or the shards of a `model.safetensors.index.json`,
//!   checked against expected [`TensorSpec`]s with every problem reported at once.
//! - [`BackboneConfig`] / [`ExpertConfig`]: `config.json` and the expert's metadata.
//! - [`SafeTensorsWriter`]: atomic, streamed safetensors output.

pub mod config;
pub mod dtype;
pub mod error;
pub mod json;
pub mod safetensors;
pub mod store;
pub mod writer;

pub use config::{BackboneConfig, ExpertConfig, EXPERT_METADATA_KEY, MAX_CONFIG_BYTES, MAX_LAYERS};
pub use dtype::DType;
pub use error::{LoadError, Problem};
pub use safetensors::{Header, SafeTensorsFile, TensorInfo, TensorView, MAX_HEADER_BYTES};
pub use store::{TensorSpec, TensorStore, MAX_INDEX_BYTES};
pub use writer::{
    temp_path, write_safetensors, write_text_atomic, SafeTensorsWriter, TensorHeader,
};
