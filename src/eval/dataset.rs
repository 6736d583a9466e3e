//! Folder datasets, Nordland style: one sub-folder per condition, image files sorted by name, and
//! the same index in every folder is the same place.

use std::path::{Path, PathBuf};

use rayon::prelude::*;

use crate::features::{decode_gray_at, decode_image, DecodeError, DecodeLimits, Frame};

/// Errors opening or reading a folder dataset.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("dataset folder {0} does not exist")]
    Missing(PathBuf),
    #[error("{0} is not a folder")]
    NotAFolder(PathBuf),
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("dataset {0} has no condition sub-folders with images")]
    NoConditions(PathBuf),
    #[error("condition {name:?} is not in the dataset (available: {})", available.join(", "))]
    UnknownCondition {
        name: String,
        available: Vec<String>,
    },
    #[error("cannot decode {path}: {source}")]
    Decode { path: PathBuf, source: DecodeError },
    #[error("frame {index} is out of range for condition {condition:?} ({frames} frames)")]
    OutOfRange {
        condition: String,
        index: usize,
        frames: usize,
    },
}

/// One condition's image files, sorted by file name.
#[derive(Clone, Debug, PartialEq)]
pub struct ConditionFolder {
    pub name: String,
    pub files: Vec<PathBuf>,
}

/// A dataset root and its condition folders (sorted by name; folders without images are skipped).
#[derive(Clone, Debug, PartialEq)]
pub struct FolderDataset {
    pub root: PathBuf,
    pub conditions: Vec<ConditionFolder>,
}

fn is_image(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
}

impl FolderDataset {
    /// Lists the condition folders of `root` and their image files.
    pub fn open(root: &Path) -> Result<FolderDataset, DatasetError> {
        if !root.exists() {
            return Err(DatasetError::Missing(root.to_path_buf()));
        }
        if !root.is_dir() {
            return Err(DatasetError::NotAFolder(root.to_path_buf()));
        }
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| DatasetError::Io { path, source }
        };
        let mut conditions = Vec::new();
        for entry in std::fs::read_dir(root).map_err(io(root))? {
            let entry = entry.map_err(io(root))?;
            let path = entry.path();
            if !path.is_dir() {
                continue;
            }
            let mut files = Vec::new();
            for file in std::fs::read_dir(&path).map_err(io(&path))? {
                let file = file.map_err(io(&path))?.path();
                if file.is_file() && is_image(&file) {
                    files.push(file);
                }
            }
            if files.is_empty() {
                continue;
            }
            files.sort_by(|a, b| a.file_name().cmp(&b.file_name()));
            conditions.push(ConditionFolder {
                name: entry.file_name().to_string_lossy().into_owned(),
                files,
            });
        }
        if conditions.is_empty() {
            return Err(DatasetError::NoConditions(root.to_path_buf()));
        }
        conditions.sort_by(|a, b| a.name.cmp(&b.name));
        Ok(FolderDataset {
            root: root.to_path_buf(),
            conditions,
        })
    }

    /// Names of the condition folders.
    pub fn condition_names(&self) -> Vec<String> {
        self.conditions.iter().map(|c| c.name.clone()).collect()
    }

    /// The folder of condition `name`.
    pub fn condition(&self, name: &str) -> Result<&ConditionFolder, DatasetError> {
        self.conditions
            .iter()
            .find(|c| c.name == name)
            .ok_or_else(|| DatasetError::UnknownCondition {
                name: name.to_string(),
                available: self.condition_names(),
            })
    }
}

impl ConditionFolder {
    /// Decodes frames `indices` (in parallel), resampled to `size` when given. `on_frame` is
    /// called once per decoded frame (from worker threads).
    pub fn load(
        &self,
        indices: &[usize],
        size: Option<(u32, u32)>,
        limits: &DecodeLimits,
        on_frame: &(dyn Fn() + Sync),
    ) -> Result<Vec<Frame>, DatasetError> {
        indices
            .par_iter()
            .map(|&index| {
                let (path, bytes) = self.read(index)?;
                let frame = decode_image(&bytes, limits)
                    .map_err(|source| DatasetError::Decode { path, source })?;
                on_frame();
                Ok(match size {
                    Some((w, h)) if (frame.width, frame.height) != (w, h) => frame.resize(w, h),
                    _ => frame,
                })
            })
            .collect()
    }

    /// Frame `index` decoded to gray as the service decodes a query for gray-only descriptors
    /// (a JPEG's luma plane), resampled to `size` when given.
    pub fn load_gray(
        &self,
        index: usize,
        size: Option<(u32, u32)>,
        limits: &DecodeLimits,
    ) -> Result<Frame, DatasetError> {
        let (path, bytes) = self.read(index)?;
        decode_gray_at(&bytes, limits, size).map_err(|source| DatasetError::Decode { path, source })
    }

    fn read(&self, index: usize) -> Result<(PathBuf, Vec<u8>), DatasetError> {
        let path = self
            .files
            .get(index)
            .ok_or_else(|| DatasetError::OutOfRange {
                condition: self.name.clone(),
                index,
                frames: self.files.len(),
            })?;
        let bytes = std::fs::read(path).map_err(|source| DatasetError::Io {
            path: path.clone(),
            source,
        })?;
        Ok((path.clone(), bytes))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_png(path: &Path, value: u8) {
        image::RgbImage::from_pixel(8, 6, image::Rgb([value, value, value]))
            .save(path)
            .unwrap();
    }

    #[test]
    fn open_lists_sorted_conditions_and_files() {
        let dir = tempfile::tempdir().unwrap();
        for cond in ["winter", "summer"] {
            std::fs::create_dir(dir.path().join(cond)).unwrap();
            for (name, v) in [("b.png", 20), ("a.png", 10), ("c.png", 30)] {
                write_png(&dir.path().join(cond).join(name), v);
            }
            std::fs::write(dir.path().join(cond).join("notes.txt"), "x").unwrap();
        }
        std::fs::create_dir(dir.path().join("empty")).unwrap();
        let ds = FolderDataset::open(dir.path()).unwrap();
        assert_eq!(ds.condition_names(), ["summer", "winter"]);
        let summer = ds.condition("summer").unwrap();
        let names: Vec<_> = summer
            .files
            .iter()
            .map(|f| f.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, ["a.png", "b.png", "c.png"]);
        let frames = summer
            .load(&[2, 0], Some((4, 3)), &DecodeLimits::default(), &|| {})
            .unwrap();
        assert_eq!((frames[0].width, frames[0].height), (4, 3));
        assert!(frames[0].data[0] > frames[1].data[0]);
        assert!(matches!(
            summer.load(&[3], None, &DecodeLimits::default(), &|| {}),
            Err(DatasetError::OutOfRange { .. })
        ));
        match ds.condition("fog") {
            Err(DatasetError::UnknownCondition { available, .. }) => {
                assert_eq!(available, ["summer", "winter"])
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn missing_and_empty_roots_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        assert!(matches!(
            FolderDataset::open(&dir.path().join("nope")),
            Err(DatasetError::Missing(_))
        ));
        assert!(matches!(
            FolderDataset::open(dir.path()),
            Err(DatasetError::NoConditions(_))
        ));
    }
}
