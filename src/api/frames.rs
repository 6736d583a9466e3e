//! A scene's stored frames served back as images: the frame as uploaded, and a small JPEG
//! thumbnail, for the console and any client that shows what a place looks like.
//!
//! Frames are content-addressed (sha256) and a scene never changes, so the hash is a strong
//! ETag and a client may cache for long; a matching `If-None-Match` is answered 304 without
//! reading the frame.

use std::io::Cursor;

use axum::http::header::{CACHE_CONTROL, CONTENT_TYPE, ETAG, IF_NONE_MATCH};
use axum::http::{HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use image::codecs::jpeg::JpegEncoder;
use image::ImageFormat;

use super::auth::QueryRole;
use super::{ApiError, ApiPath, AppState, Problem};
use crate::jobs::Engine;

/// Longest side of a thumbnail, pixels.
pub const THUMBNAIL_SIDE: u32 = 160;
/// JPEG quality of thumbnails: at 160 px it keeps them near 5-10 KB (well under 20 KB even for
/// noise-like frames, see the tests).
const THUMBNAIL_QUALITY: u8 = 70;
/// Private: the frames are behind a key. A scene's frames never change.
const CACHE_FOR: &str = "private, max-age=86400, immutable";

/// One frame of a scene, as uploaded (JPEG or PNG).
#[utoipa::path(get, path = "/v1/places/{id}/scenes/{scene}/frames/{frame}", tag = "scenes",
    params(("id" = u64, Path), ("scene" = u64, Path), ("frame" = u32, Path, description = "0-based frame index")),
    security(("bearer" = [])),
    responses(
        (status = 200, description = "The frame's bytes as uploaded, with an ETag (its sha256)",
            content((Vec<u8> = "image/jpeg"), (Vec<u8> = "image/png"))),
        (status = 304, description = "`If-None-Match` matched the ETag"),
        (status = "4XX", body = Problem, content_type = "application/problem+json",
            description = "404 `frame-not-kept` when the server stored no raw frames for the scene")))]
pub async fn get_frame(
    _caller: QueryRole,
    state: axum::extract::State<AppState>,
    ApiPath((id, scene, frame)): ApiPath<(u64, u64, u32)>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    serve(&state, id, scene, frame, &headers, Rendition::AsUploaded).await
}

/// A JPEG thumbnail of one frame, its longest side 160 pixels.
#[utoipa::path(get, path = "/v1/places/{id}/scenes/{scene}/frames/{frame}/thumbnail", tag = "scenes",
    params(("id" = u64, Path), ("scene" = u64, Path), ("frame" = u32, Path, description = "0-based frame index")),
    security(("bearer" = [])),
    responses(
        (status = 200, description = "A JPEG whose longest side is 160 px, with an ETag", content_type = "image/jpeg", body = Vec<u8>),
        (status = 304, description = "`If-None-Match` matched the ETag"),
        (status = "4XX", body = Problem, content_type = "application/problem+json",
            description = "404 `frame-not-kept` when the server stored no raw frames for the scene")))]
pub async fn get_thumbnail(
    _caller: QueryRole,
    state: axum::extract::State<AppState>,
    ApiPath((id, scene, frame)): ApiPath<(u64, u64, u32)>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    serve(&state, id, scene, frame, &headers, Rendition::Thumbnail).await
}

#[derive(Clone, Copy)]
enum Rendition {
    AsUploaded,
    Thumbnail,
}

async fn serve(
    state: &AppState,
    place: u64,
    scene: u64,
    frame: u32,
    headers: &HeaderMap,
    rendition: Rendition,
) -> Result<Response, ApiError> {
    let hash = state
        .blocking(move |engine| frame_hash(engine, place, scene, frame))
        .await?;
    let etag = match rendition {
        Rendition::AsUploaded => format!("\"{hash}\""),
        Rendition::Thumbnail => format!("\"{hash}-t{THUMBNAIL_SIDE}\""),
    };
    let etag_value = HeaderValue::from_str(&etag).map_err(|e| ApiError::Internal(e.to_string()))?;
    let cache = [
        (ETAG, etag_value),
        (CACHE_CONTROL, HeaderValue::from_static(CACHE_FOR)),
    ];
    if if_none_match(headers, &etag) {
        return Ok((StatusCode::NOT_MODIFIED, cache).into_response());
    }
    let (content_type, body) = state
        .blocking(move |engine| {
            let bytes = engine
                .store()
                .blob_hex(&hash)?
                .ok_or_else(|| ApiError::Internal(format!("frame blob {hash} is missing")))?;
            match rendition {
                Rendition::AsUploaded => Ok((content_type_of(&bytes), bytes)),
                Rendition::Thumbnail => Ok(("image/jpeg", thumbnail(&bytes)?)),
            }
        })
        .await?;
    Ok((
        [(CONTENT_TYPE, HeaderValue::from_static(content_type))],
        cache,
        body,
    )
        .into_response())
}

/// The sha256 (hex) of a scene's frame, or why there is none.
fn frame_hash(engine: &Engine, place: u64, scene: u64, frame: u32) -> Result<String, ApiError> {
    let record = engine
        .store()
        .get_scene(place, scene)?
        .ok_or(ApiError::NotFound {
            what: "scene",
            id: scene,
        })?;
    if frame >= record.frames {
        return Err(ApiError::NotFound {
            what: "frame",
            id: u64::from(frame),
        });
    }
    record
        .blobs
        .get(frame as usize)
        .cloned()
        .ok_or(ApiError::FrameNotKept { scene })
}

/// Whether `If-None-Match` lists `etag` (or is `*`); weak validators compare by their tag. Also
/// the console's assets' revalidation.
pub(super) fn if_none_match(headers: &HeaderMap, etag: &str) -> bool {
    headers
        .get_all(IF_NONE_MATCH)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .map(|tag| tag.trim().trim_start_matches("W/"))
        .any(|tag| tag == "*" || tag == etag)
}

fn content_type_of(bytes: &[u8]) -> &'static str {
    match image::guess_format(bytes) {
        Ok(ImageFormat::Png) => "image/png",
        Ok(ImageFormat::Jpeg) => "image/jpeg",
        _ => "application/octet-stream",
    }
}

/// A JPEG of the frame scaled so that its longest side is [`THUMBNAIL_SIDE`] (never enlarged).
fn thumbnail(bytes: &[u8]) -> Result<Vec<u8>, ApiError> {
    let image = image::load_from_memory(bytes)
        .map_err(|e| ApiError::Internal(format!("a stored frame does not decode: {e}")))?;
    let small = if image.width().max(image.height()) > THUMBNAIL_SIDE {
        image.thumbnail(THUMBNAIL_SIDE, THUMBNAIL_SIDE)
    } else {
        image
    };
    let mut out = Cursor::new(Vec::new());
    JpegEncoder::new_with_quality(&mut out, THUMBNAIL_QUALITY)
        .encode_image(&small.to_rgb8())
        .map_err(|e| ApiError::Internal(format!("thumbnail encoding failed: {e}")))?;
    Ok(out.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{Rgb, RgbImage};

    fn png(image: &RgbImage) -> Vec<u8> {
        let mut out = Cursor::new(Vec::new());
        image.write_to(&mut out, ImageFormat::Png).unwrap();
        out.into_inner()
    }

    #[test]
    fn a_thumbnail_keeps_the_aspect_ratio_and_stays_under_20_kb_even_for_noise() {
        // Noise is the worst case for JPEG: no smooth area to compress.
        let mut state = 0x9e37_79b9_u32;
        let noise = RgbImage::from_fn(640, 480, |_, _| {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            let [a, b, c, _] = state.to_le_bytes();
            Rgb([a, b, c])
        });
        let thumb = thumbnail(&png(&noise)).unwrap();
        let decoded = image::load_from_memory(&thumb).unwrap();
        assert_eq!((decoded.width(), decoded.height()), (160, 120));
        assert!(thumb.len() <= 20 * 1024, "{} bytes", thumb.len());
        let panorama = RgbImage::from_pixel(1024, 512, Rgb([40, 90, 200]));
        let decoded = image::load_from_memory(&thumbnail(&png(&panorama)).unwrap()).unwrap();
        assert_eq!((decoded.width(), decoded.height()), (160, 80));
    }

    #[test]
    fn a_small_frame_is_not_enlarged() {
        let tiny = RgbImage::from_pixel(64, 48, Rgb([1, 2, 3]));
        let decoded = image::load_from_memory(&thumbnail(&png(&tiny)).unwrap()).unwrap();
        assert_eq!((decoded.width(), decoded.height()), (64, 48));
    }

    #[test]
    fn if_none_match_accepts_lists_weak_tags_and_the_wildcard() {
        let mut headers = HeaderMap::new();
        assert!(!if_none_match(&headers, "\"a\""));
        headers.insert(IF_NONE_MATCH, HeaderValue::from_static("\"b\", W/\"a\""));
        assert!(if_none_match(&headers, "\"a\""));
        assert!(!if_none_match(&headers, "\"c\""));
        headers.insert(IF_NONE_MATCH, HeaderValue::from_static("*"));
        assert!(if_none_match(&headers, "\"c\""));
    }
}
