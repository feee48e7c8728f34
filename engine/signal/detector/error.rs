//! What goes wrong loading a detector or scoring an observation, by file or by field.

#[derive(Debug, thiserror::Error)]
pub enum DetectorError {
    #[error("{path}: {message}")]
    Load { path: String, message: String },
    /// The observation does not fit the detector; `field` names what (`images.cam_high`,
    /// `state`).
    #[error("{field}: {message}")]
    Input { field: String, message: String },
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
}

pub(super) fn input_err(field: impl Into<String>, message: impl Into<String>) -> DetectorError {
    DetectorError::Input {
        field: field.into(),
        message: message.into(),
    }
}
