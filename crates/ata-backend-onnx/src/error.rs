use std::path::PathBuf;

/// Why an ONNX policy could not be loaded. Every variant names what to fix; all are reported
/// at start-up, never mid-episode.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LoadError {
    /// The ONNX Runtime shared library was not found or could not be loaded.
    #[error("ONNX Runtime library: {0}")]
    Library(String),
    /// The model file is missing or unreadable.
    #[error("ONNX model {}: {reason}", path.display())]
    ModelFile {
        /// The model path as given.
        path: PathBuf,
        /// What went wrong.
        reason: String,
    },
    /// The model does not follow the ata ONNX contract (inputs, outputs or metadata).
    #[error("ONNX model {}: {field}: {reason}", path.display())]
    Contract {
        /// The model path.
        path: PathBuf,
        /// The offending input, output or metadata key.
        field: String,
        /// What is wrong and what was expected.
        reason: String,
    },
    /// ONNX Runtime rejected the model or a setting (including the warm-up run).
    #[error("ONNX model {}: ONNX Runtime: {reason}", path.display())]
    Runtime {
        /// The model path.
        path: PathBuf,
        /// ONNX Runtime's message, with what was being done.
        reason: String,
    },
    /// A backend option is out of range.
    #[error("onnx backend option {option}: {reason}")]
    Option {
        /// The option's name.
        option: &'static str,
        /// The limit it broke.
        reason: String,
    },
}

/// A contract violation found while reading a model's signature or metadata, before the
/// model path is attached.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ContractError {
    /// The offending input, output or metadata key.
    pub field: String,
    /// What is wrong and what was expected.
    pub reason: String,
}

impl ContractError {
    pub(crate) fn new(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self { field: field.into(), reason: reason.into() }
    }

    pub(crate) fn at(self, path: &std::path::Path) -> LoadError {
        LoadError::Contract { path: path.to_path_buf(), field: self.field, reason: self.reason }
    }
}

impl std::fmt::Display for ContractError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.field, self.reason)
    }
}

impl std::error::Error for ContractError {}
