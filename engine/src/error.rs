//! The engine's error type.

use fastslow_loader::LoadError;

#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    /// A checkpoint or input file is unusable; the message names the file,
    /// the tensor and the problem.
    #[error("{0}")]
    Load(#[from] LoadError),
    /// The caller passed something the engine cannot run (a token id past the
    /// vocabulary, a frame of the wrong width, `tick` before `set_instruction`).
    #[error("invalid input: {0}")]
    Input(String),
    /// A backend failed (device error, out of memory, launch failure).
    #[error("backend: {0}")]
    Backend(String),
    /// An allocation the device cannot hold, refused before it was made.
    #[error(
        "{what} needs {needed} bytes ({}) but {device} has {free} bytes ({}) free",
        crate::memory::human(*needed),
        crate::memory::human(*free)
    )]
    OutOfMemory {
        what: String,
        needed: u64,
        free: u64,
        device: String,
    },
    #[error("{path}: {source}")]
    Io {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
}

impl EngineError {
    pub fn input(msg: impl Into<String>) -> EngineError {
        EngineError::Input(msg.into())
    }

    /// Errors the user can fix by changing a file or an argument (exit status 2).
    pub fn is_user_error(&self) -> bool {
        matches!(
            self,
            EngineError::Load(_) | EngineError::Input(_) | EngineError::OutOfMemory { .. }
        )
    }
}

pub type Result<T, E = EngineError> = std::result::Result<T, E>;
