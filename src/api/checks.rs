//! Checks of request fields shared by the routes: text caps, and the frame index and box that
//! landmarks and annotation regions give. Each failure is a 422 naming the field.

use super::ApiError;
use crate::store::FrameSize;

/// `text` is at most `max` bytes and, unless `allow_empty`, not blank.
pub fn check_text(what: &str, text: &str, max: usize, allow_empty: bool) -> Result<(), ApiError> {
    if !allow_empty && text.trim().is_empty() {
        return Err(ApiError::InvalidBody(format!("{what} must not be empty")));
    }
    if text.len() > max {
        return Err(ApiError::InvalidBody(format!(
            "{what} is longer than {max} bytes"
        )));
    }
    Ok(())
}

/// `frame` is one of the `frames` frames of `owner` (e.g. "scene 12", "templates").
pub fn check_frame(field: &str, frame: u32, frames: usize, owner: &str) -> Result<(), ApiError> {
    if frame as usize >= frames {
        return Err(ApiError::InvalidBody(format!(
            "{field}.frame is {frame} but {owner} has {frames} frame(s)"
        )));
    }
    Ok(())
}

/// A box of `width` x `height` at (`x`, `y`) is not empty and, when the frame's `size` is known,
/// lies inside it.
pub fn check_box(
    field: &str,
    (x, y, width, height): (u32, u32, u32, u32),
    size: Option<FrameSize>,
) -> Result<(), ApiError> {
    if width == 0 || height == 0 {
        return Err(ApiError::InvalidBody(format!(
            "{field}: the box is empty ({width}x{height})"
        )));
    }
    let Some(size) = size else {
        return Ok(());
    };
    let right = u64::from(x) + u64::from(width);
    let bottom = u64::from(y) + u64::from(height);
    if right > u64::from(size.width) || bottom > u64::from(size.height) {
        return Err(ApiError::InvalidBody(format!(
            "{field}: the box ({x}, {y}, {width}x{height}) leaves the {}x{} frame",
            size.width, size.height
        )));
    }
    Ok(())
}
