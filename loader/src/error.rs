//! One error type that carries every problem found, so a user fixes a bad
//! checkpoint in one round instead of one message at a time.

use std::fmt;
use std::path::{Path, PathBuf};

/// One thing wrong with a file, a tensor or a config.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Problem {
    pub file: Option<PathBuf>,
    pub tensor: Option<String>,
    pub message: String,
}

impl Problem {
    pub fn file(file: &Path, message: impl Into<String>) -> Problem {
        Problem {
            file: Some(file.to_path_buf()),
            tensor: None,
            message: message.into(),
        }
    }

    pub fn tensor(file: Option<&Path>, tensor: &str, message: impl Into<String>) -> Problem {
        Problem {
            file: file.map(Path::to_path_buf),
            tensor: Some(tensor.to_string()),
            message: message.into(),
        }
    }
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match (&self.file, &self.tensor) {
            (Some(p), Some(t)) => write!(f, "{}: tensor `{}`: {}", p.display(), t, self.message),
            (Some(p), None) => write!(f, "{}: {}", p.display(), self.message),
            (None, Some(t)) => write!(f, "tensor `{}`: {}", t, self.message),
            (None, None) => f.write_str(&self.message),
        }
    }
}

/// Every problem found while opening or validating a checkpoint or input file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LoadError {
    pub problems: Vec<Problem>,
}

impl LoadError {
    pub fn one(p: Problem) -> LoadError {
        LoadError { problems: vec![p] }
    }

    /// `Ok(())` when `problems` is empty, else the error holding all of them.
    pub fn check(problems: Vec<Problem>) -> Result<(), LoadError> {
        if problems.is_empty() {
            Ok(())
        } else {
            Err(LoadError { problems })
        }
    }
}

impl fmt::Display for LoadError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.problems.as_slice() {
            [one] => write!(f, "{one}"),
            many => {
                write!(f, "{} problems found:", many.len())?;
                for p in many {
                    write!(f, "\n  - {p}")?;
                }
                Ok(())
            }
        }
    }
}

impl std::error::Error for LoadError {}
