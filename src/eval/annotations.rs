//! What a folder dataset may carry beside its frames, per condition folder:
//! `landmarks.json` (landmark boxes per frame file) and `labels/<frame file>.png` (an 8-bit map
//! of class ids at the frame's size). `placerec synth` writes both; `placerec eval` reads them
//! when present and proposes landmarks itself when not.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::features::LandmarkBox;

/// The landmarks file of a condition folder.
pub const LANDMARKS_FILE: &str = "landmarks.json";
/// The label-map folder of a condition folder.
pub const LABELS_DIR: &str = "labels";

/// `landmarks.json`: the class names of the label maps, which of them are static, and the
/// landmark boxes of every frame by file name (pixels of that file).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LandmarkFile {
    #[serde(default)]
    pub classes: Vec<String>,
    #[serde(default)]
    pub static_classes: Vec<String>,
    pub frames: BTreeMap<String, Vec<LandmarkBox>>,
}

/// Errors reading a dataset's annotations.
#[derive(Debug, thiserror::Error)]
pub enum AnnotationError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path} is not a landmarks file: {source}")]
    Parse {
        path: PathBuf,
        source: serde_json::Error,
    },
}

/// The landmarks file of `condition_folder`, or `None` when it has none.
pub fn read_landmarks(condition_folder: &Path) -> Result<Option<LandmarkFile>, AnnotationError> {
    let path = condition_folder.join(LANDMARKS_FILE);
    let text = match std::fs::read_to_string(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(source) => return Err(AnnotationError::Io { path, source }),
    };
    serde_json::from_str(&text)
        .map(Some)
        .map_err(|source| AnnotationError::Parse { path, source })
}

/// Writes `landmarks` as the landmarks file of `condition_folder`.
pub fn write_landmarks(condition_folder: &Path, landmarks: &LandmarkFile) -> std::io::Result<()> {
    let text = serde_json::to_string(landmarks).map_err(std::io::Error::other)?;
    std::fs::write(condition_folder.join(LANDMARKS_FILE), text)
}

/// Where the label map of `frame_file` (a file of `condition_folder`) lives.
pub fn label_map_path(condition_folder: &Path, frame_file: &Path) -> PathBuf {
    let name = frame_file.file_stem().unwrap_or_default();
    condition_folder
        .join(LABELS_DIR)
        .join(format!("{}.png", name.to_string_lossy()))
}
