//! Robot uploads: a labelled scene (1..f frames) of a place.

use axum::extract::multipart::{Multipart, MultipartRejection};
use axum::http::StatusCode;
use axum::response::IntoResponse;
use axum::Json;
use serde::{Deserialize, Serialize};

use super::auth::{QueryRole, RobotRole};
use super::checks::{check_box, check_frame, check_text};
use super::{ApiError, ApiPath, AppState, Problem};
use crate::features::panorama::{check_panorama_size, PanoramaConfig};
use crate::features::{
    decode_gray_at, decode_image, describe_frame, DecodeError, DecodeLimits, DescriptorConfig,
    Frame,
};
use crate::store::{FrameSize, GeoPoint, Landmark, NewScene, Projection, SceneRecord};

/// Longest `captured_at` accepted: an RFC 3339 time with nanoseconds and an offset is 35 bytes.
pub const MAX_CAPTURED_AT_BYTES: usize = 64;
/// Most landmark boxes one scene may carry.
pub const MAX_LANDMARKS: usize = 256;

/// The JSON `meta` part of an upload.
#[derive(Deserialize, Debug, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SceneMeta {
    /// Condition label, e.g. `2026-01 snow`: 1 to `limits.max_text_bytes` (default 4096) bytes.
    #[schema(min_length = 1, max_length = 4096)]
    pub condition: String,
    /// Capture time as the robot states it (e.g. RFC 3339); at most 64 bytes.
    #[serde(default)]
    #[schema(max_length = 64)]
    pub captured_at: Option<String>,
    /// Landmark boxes; each must lie inside the frame it names.
    #[serde(default)]
    #[schema(max_items = 256)]
    pub landmarks: Vec<LandmarkInput>,
    /// How every frame of the scene maps pixels to directions: `perspective` (default) or
    /// `equirectangular` (a 360-degree panorama: the full width is 360 degrees, the height
    /// `360 * height / width` degrees centred on the horizon, so a frame must be at least twice
    /// as wide as it is high and 8 pixels high; 2:1 is the full sphere, wider a cylindrical band).
    #[serde(default)]
    pub projection: Projection,
    /// Where the scene was taken: `lat`, `lon` (degrees), `accuracy_m` (default 20).
    #[serde(default)]
    pub location: Option<GeoPoint>,
}

/// A landmark box of an upload: `box` as `[x, y, w, h]` in pixels of its frame (left, top, width,
/// height; fractions allowed), or the older `x`, `y`, `width`, `height` in whole pixels; either
/// with an optional `label`. A fractional box is stored as the whole pixels it touches.
#[derive(Deserialize, Debug, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct LandmarkInput {
    /// Index of the frame in the upload (default 0).
    #[serde(default)]
    pub frame: u32,
    /// `[x, y, w, h]` in pixels.
    #[serde(rename = "box")]
    #[schema(min_items = 4, max_items = 4)]
    pub bbox: Option<Vec<f64>>,
    /// 1 to `limits.max_text_bytes` (default 4096) bytes.
    #[schema(min_length = 1, max_length = 4096)]
    pub label: Option<String>,
    pub x: Option<u32>,
    pub y: Option<u32>,
    pub width: Option<u32>,
    pub height: Option<u32>,
}

impl LandmarkInput {
    /// The stored box, or a 422 naming `field` when the box is given both ways, neither way, in
    /// part, with a value that is not a finite pixel count, or empty.
    fn to_landmark(&self, field: &str) -> Result<Landmark, ApiError> {
        let invalid = |m: String| Err(ApiError::InvalidBody(format!("{field}: {m}")));
        let fields = [self.x, self.y, self.width, self.height];
        let (x, y, width, height) = match (&self.bbox, fields) {
            (Some(_), f) if f.iter().any(Option::is_some) => {
                return invalid("give either box or x, y, width and height, not both".into())
            }
            (Some(b), _) => {
                let [x, y, w, h] = b.as_slice() else {
                    return invalid(format!("box has {} values; expected [x, y, w, h]", b.len()));
                };
                if ![*x, *y, *w, *h].iter().all(|v| v.is_finite() && *v >= 0.0) {
                    return invalid(format!(
                        "box [{x}, {y}, {w}, {h}] must hold finite values >= 0"
                    ));
                }
                if *w <= 0.0 || *h <= 0.0 {
                    return invalid(format!("box [{x}, {y}, {w}, {h}] is empty"));
                }
                let whole = |v: f64| -> Result<u32, ApiError> {
                    if v > f64::from(u32::MAX) {
                        return Err(ApiError::InvalidBody(format!(
                            "{field}: box [{x}, {y}, {w}, {h}] is beyond any frame"
                        )));
                    }
                    Ok(v as u32)
                };
                let (x0, y0) = (whole(x.floor())?, whole(y.floor())?);
                let (x1, y1) = (whole((x + w).ceil())?, whole((y + h).ceil())?);
                (x0, y0, x1 - x0, y1 - y0)
            }
            (None, [Some(x), Some(y), Some(width), Some(height)]) => (x, y, width, height),
            (None, [None, None, None, None]) => {
                return invalid("no box: give box as [x, y, w, h]".into())
            }
            (None, _) => return invalid("x, y, width and height must all be given".into()),
        };
        Ok(Landmark {
            label: self.label.clone(),
            frame: self.frame,
            x,
            y,
            width,
            height,
        })
    }
}

/// The multipart form of an upload (for the OpenAPI document).
#[derive(utoipa::ToSchema)]
#[allow(dead_code)]
pub struct SceneUploadForm {
    /// JSON [`SceneMeta`].
    meta: String,
    /// One part per frame (JPEG or PNG), named `frame`, in sequence order.
    #[schema(content_media_type = "image/jpeg")]
    frame: Vec<Vec<u8>>,
    /// Optional label maps: none, or one part per frame named `labels`, in frame order. Each is an
    /// 8-bit gray PNG at its frame's size whose pixel values are class ids: value k is class
    /// `labels.classes[k]` of the server's settings (default sky, road, building, vegetation, pole,
    /// sign, car, person). A map of the wrong size, another PNG type or an id beyond the classes is
    /// a 422 naming the part, and nothing is stored.
    #[schema(content_media_type = "image/png")]
    labels: Vec<Vec<u8>>,
    /// Optional depth maps: none, or one part per frame named `depth`, in frame order. Each is a
    /// 16-bit gray PNG aligned with its frame (same size) whose values are millimetres; 0 means
    /// no reading. A map of the wrong size or bit depth is a 422 naming the part, and nothing is
    /// stored.
    #[schema(content_media_type = "image/png")]
    depth: Vec<Vec<u8>>,
}

/// A stored scene.
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct Scene {
    pub id: u64,
    pub place: u64,
    pub condition: String,
    pub captured_at: Option<String>,
    pub landmarks: Vec<Landmark>,
    pub frames: u32,
    /// Decoded width and height of each frame (empty for scenes stored before these were kept).
    pub frame_sizes: Vec<FrameSize>,
    /// sha256 of each raw frame kept (empty when raw frames are not kept).
    pub blobs: Vec<String>,
    /// sha256 of each frame's label map (empty when the upload had none).
    pub label_maps: Vec<String>,
    /// How the frames map pixels to directions.
    pub projection: Projection,
    /// sha256 of each frame's depth map (empty when the upload had none).
    pub depth_maps: Vec<String>,
    /// Where the scene was taken, if the upload said.
    pub location: Option<GeoPoint>,
    pub descriptor_len: u32,
    pub created_at_ms: i64,
}

impl From<SceneRecord> for Scene {
    fn from(s: SceneRecord) -> Self {
        Self {
            id: s.id,
            place: s.place,
            condition: s.condition,
            captured_at: s.captured_at,
            landmarks: s.landmarks,
            frames: s.frames,
            frame_sizes: s.frame_sizes,
            blobs: s.blobs,
            label_maps: s.label_maps,
            projection: s.projection,
            depth_maps: s.depth_maps,
            location: s.location,
            descriptor_len: s.descriptor_len,
            created_at_ms: s.created_at_ms,
        }
    }
}

/// Checks a part's declared content type: JPEG, PNG, octet-stream or none (the bytes are sniffed anyway).
pub fn check_image_type(content_type: Option<&str>) -> Result<(), ApiError> {
    match content_type.map(|c| {
        c.split(';')
            .next()
            .unwrap_or("")
            .trim()
            .to_ascii_lowercase()
    }) {
        None => Ok(()),
        Some(c)
            if matches!(
                c.as_str(),
                "image/jpeg" | "image/png" | "application/octet-stream"
            ) =>
        {
            Ok(())
        }
        Some(c) => Err(ApiError::UnsupportedMediaType(format!(
            "frame parts must be image/jpeg or image/png, not {c}"
        ))),
    }
}

/// Which decoded frame a query keeps, and whether in colour.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Keep {
    pub frame: usize,
    /// A second stage or the heading reads colour; verification reads gray only.
    pub colour: bool,
}

/// Decodes and describes frames (CPU work: call from a blocking thread), also returning the decoded
/// frame `keep` names at its own size (for a second stage or a verification that reads pixels).
pub fn describe_keeping(
    frames: &[bytes::Bytes],
    limits: &DecodeLimits,
    cfg: &DescriptorConfig,
    keep: Option<Keep>,
) -> Result<(Vec<Vec<f32>>, Option<Frame>), ApiError> {
    let mut kept = None;
    let keep_index = keep.map(|k| k.frame);
    let descriptors = frames
        .iter()
        .enumerate()
        .map(|(i, bytes)| {
            // A frame a second stage reads keeps its colour and size, one that only verification
            // reads its size (in gray when the descriptor allows); the others need only what the
            // descriptor reads.
            let frame = match keep {
                Some(Keep { frame, colour }) if frame == i => {
                    if colour {
                        decode_frame(i, bytes, limits)?
                    } else {
                        decode_frame_for(i, bytes, limits, cfg, None)?
                    }
                }
                _ => decode_frame_for(i, bytes, limits, cfg, cfg.shared_gray_size())?,
            };
            let descriptor = describe_frame(&frame, cfg);
            if keep_index == Some(i) {
                kept = Some(frame);
            }
            Ok(descriptor)
        })
        .collect::<Result<Vec<_>, ApiError>>()?;
    Ok((descriptors, kept))
}

pub(super) fn decode_frame(
    i: usize,
    bytes: &[u8],
    limits: &DecodeLimits,
) -> Result<Frame, ApiError> {
    with_frame_number(i, decode_image(bytes, limits))
}

/// Decodes frame `i` as far as `cfg`'s descriptor needs: in colour when a modality reads colour;
/// otherwise only its gray (a JPEG's luma plane, the cheaper decode), resampled to `size` when
/// given (a working size every modality shares; `None` keeps the frame's own size).
fn decode_frame_for(
    i: usize,
    bytes: &[u8],
    limits: &DecodeLimits,
    cfg: &DescriptorConfig,
    size: Option<(u32, u32)>,
) -> Result<Frame, ApiError> {
    if cfg.needs_colour() {
        return decode_frame(i, bytes, limits);
    }
    with_frame_number(i, decode_gray_at(bytes, limits, size))
}

fn with_frame_number(i: usize, decoded: Result<Frame, DecodeError>) -> Result<Frame, ApiError> {
    decoded.map_err(|e| match ApiError::from(e) {
        ApiError::InvalidImage(m) => ApiError::InvalidImage(format!("frame {i}: {m}")),
        other => other,
    })
}

/// Decodes and describes frames, also returning each frame's decoded size.
pub fn describe_sized(
    frames: &[bytes::Bytes],
    limits: &DecodeLimits,
    cfg: &DescriptorConfig,
) -> Result<(Vec<Vec<f32>>, Vec<FrameSize>), ApiError> {
    frames
        .iter()
        .enumerate()
        .map(|(i, bytes)| {
            // The decoded size is checked against landmarks, so the frame keeps its own.
            let frame = decode_frame_for(i, bytes, limits, cfg, None)?;
            let size = FrameSize {
                width: frame.width,
                height: frame.height,
            };
            Ok((describe_frame(&frame, cfg), size))
        })
        .collect::<Result<Vec<_>, ApiError>>()
        .map(|described| described.into_iter().unzip())
}

/// Checks the parts of `meta` that need no frame: text caps and the number of boxes.
fn check_meta_text(meta: &SceneMeta, max_text: usize) -> Result<(), ApiError> {
    check_text("meta.condition", &meta.condition, max_text, false)?;
    if let Some(captured_at) = &meta.captured_at {
        check_text("meta.captured_at", captured_at, MAX_CAPTURED_AT_BYTES, true)?;
    }
    if meta.landmarks.len() > MAX_LANDMARKS {
        return Err(ApiError::InvalidBody(format!(
            "meta.landmarks has {} boxes; at most {MAX_LANDMARKS}",
            meta.landmarks.len()
        )));
    }
    // Shapes first, so a bad box is refused before any frame is decoded.
    landmarks_of(meta)?;
    meta.landmarks
        .iter()
        .enumerate()
        .try_for_each(|(i, l)| match &l.label {
            Some(label) => check_text(
                &format!("meta.landmarks[{i}].label"),
                label,
                max_text,
                false,
            ),
            None => Ok(()),
        })
}

/// The stored form of every landmark of `meta` (see [`LandmarkInput`]).
fn landmarks_of(meta: &SceneMeta) -> Result<Vec<Landmark>, ApiError> {
    meta.landmarks
        .iter()
        .enumerate()
        .map(|(i, l)| l.to_landmark(&format!("meta.landmarks[{i}]")))
        .collect()
}

/// Checks every landmark against the frames actually uploaded: it names one of them and lies inside it.
fn check_landmarks(landmarks: &[Landmark], sizes: &[FrameSize]) -> Result<(), ApiError> {
    landmarks.iter().enumerate().try_for_each(|(i, l)| {
        let field = format!("meta.landmarks[{i}]");
        check_frame(&field, l.frame, sizes.len(), "the scene")?;
        let size = sizes.get(l.frame as usize).copied();
        check_box(&field, (l.x, l.y, l.width, l.height), size)
    })
}

/// Checks the label-map parts against the frames: none or one per frame, each an 8-bit gray PNG at
/// its frame's size (read from the header before any pixel is decoded) with ids below `classes`.
fn check_label_maps(
    maps: &[bytes::Bytes],
    sizes: &[FrameSize],
    classes: usize,
) -> Result<(), ApiError> {
    if maps.is_empty() {
        return Ok(());
    }
    if maps.len() != sizes.len() {
        return Err(ApiError::InvalidBody(format!(
            "labels: {} label maps for {} frames; send one per frame, in frame order, or none",
            maps.len(),
            sizes.len()
        )));
    }
    for (i, (bytes, size)) in maps.iter().zip(sizes).enumerate() {
        let field = format!("labels[{i}] (frame {i})");
        let reader = image::ImageReader::with_format(
            std::io::Cursor::new(bytes.as_ref()),
            image::ImageFormat::Png,
        );
        let (width, height) = reader
            .into_dimensions()
            .map_err(|e| ApiError::InvalidBody(format!("{field}: not a PNG ({e})")))?;
        if (width, height) != (size.width, size.height) {
            return Err(ApiError::InvalidBody(format!(
                "{field}: the label map is {width}x{height}, its frame {}x{}",
                size.width, size.height
            )));
        }
        let decoded = image::load_from_memory_with_format(bytes, image::ImageFormat::Png)
            .map_err(|e| ApiError::InvalidBody(format!("{field}: not a PNG ({e})")))?;
        let image::DynamicImage::ImageLuma8(map) = decoded else {
            return Err(ApiError::InvalidBody(format!(
                "{field}: must be an 8-bit gray PNG of class ids, not {:?}",
                decoded.color()
            )));
        };
        if let Some((x, y, p)) = map
            .enumerate_pixels()
            .find(|(_, _, p)| p.0[0] as usize >= classes)
        {
            return Err(ApiError::InvalidBody(format!(
                "{field}: class id {} at ({x}, {y}) is not one of the map's {classes} classes (labels.classes)",
                p.0[0]
            )));
        }
    }
    Ok(())
}

/// Checks that a depth part is a 16-bit gray PNG of `width x height` (from its header, before
/// any pixel is decoded); `field` names the part in the error.
pub(super) fn check_depth_header(
    bytes: &[u8],
    field: &str,
    width: u32,
    height: u32,
) -> Result<(), ApiError> {
    use image::ImageDecoder;
    let decoder = image::codecs::png::PngDecoder::new(std::io::Cursor::new(bytes))
        .map_err(|e| ApiError::InvalidBody(format!("{field}: not a PNG ({e})")))?;
    let (w, h) = decoder.dimensions();
    if (w, h) != (width, height) {
        return Err(ApiError::InvalidBody(format!(
            "{field}: the depth map is {w}x{h}, its frame {width}x{height}"
        )));
    }
    if decoder.color_type() != image::ColorType::L16 {
        return Err(ApiError::InvalidBody(format!(
            "{field}: must be a 16-bit gray PNG of millimetres, not {:?}",
            decoder.color_type()
        )));
    }
    Ok(())
}

/// Checks the depth parts against the frames: none or one per frame, each a 16-bit gray PNG at
/// its frame's size (read from the header before any pixel is decoded).
fn check_depth_maps(maps: &[bytes::Bytes], sizes: &[FrameSize]) -> Result<(), ApiError> {
    if maps.is_empty() {
        return Ok(());
    }
    if maps.len() != sizes.len() {
        return Err(ApiError::InvalidBody(format!(
            "depth: {} depth maps for {} frames; send one per frame, in frame order, or none",
            maps.len(),
            sizes.len()
        )));
    }
    for (i, (bytes, size)) in maps.iter().zip(sizes).enumerate() {
        let field = format!("depth[{i}] (frame {i})");
        check_depth_header(bytes, &field, size.width, size.height)?;
        // The whole image must decode: a truncated file is refused now, not at training.
        image::load_from_memory_with_format(bytes, image::ImageFormat::Png)
            .map_err(|e| ApiError::InvalidBody(format!("{field}: not a PNG ({e})")))?;
    }
    Ok(())
}

/// The view-by-view descriptor of a panorama scene's middle frame and its depth map (zero depth
/// blocks without one), encoded for the store.
fn describe_panorama_upload(
    frames: &[bytes::Bytes],
    depth_maps: &[bytes::Bytes],
    limits: &DecodeLimits,
    cfg: &PanoramaConfig,
) -> Result<Vec<u8>, ApiError> {
    let at = frames.len() / 2;
    let bytes = frames
        .get(at)
        .ok_or_else(|| ApiError::InvalidBody("at least one frame part is needed".into()))?;
    let frame = decode_frame(at, bytes, limits)?;
    let depth = depth_maps
        .get(at)
        .map(|bytes| {
            decode_image(bytes, limits)
                .map_err(|e| ApiError::InvalidBody(format!("depth[{at}] (frame {at}): {e}")))
        })
        .transpose()?;
    let views = crate::jobs::panorama::describe_frame(&frame, depth.as_ref(), cfg)
        .map_err(|e| ApiError::InvalidBody(format!("frame {at} (meta.projection): {e}")))?;
    Ok(views.to_bytes())
}

/// Checks that every frame of a panorama scene can be an equirectangular frame.
fn check_projection(projection: Projection, sizes: &[FrameSize]) -> Result<(), ApiError> {
    if projection != Projection::Equirectangular {
        return Ok(());
    }
    sizes.iter().enumerate().try_for_each(|(i, size)| {
        check_panorama_size(size.width, size.height)
            .map_err(|e| ApiError::InvalidBody(format!("frame {i} (meta.projection): {e}")))
    })
}

/// Upload a scene of a place: multipart with a JSON `meta` part and 1..f `frame` parts. Answers 201 once
/// the scene is durable; the place is then retrained by a debounced job.
#[utoipa::path(post, path = "/v1/places/{id}/scenes", tag = "scenes", params(("id" = u64, Path)),
    request_body(content = SceneUploadForm, content_type = "multipart/form-data"),
    security(("bearer" = [])),
    responses((status = 201, body = Scene), (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn upload_scene(
    _caller: RobotRole,
    state: axum::extract::State<AppState>,
    ApiPath(id): ApiPath<u64>,
    multipart: Result<Multipart, MultipartRejection>,
) -> Result<impl IntoResponse, ApiError> {
    let mut multipart = multipart?;
    let limits = state.settings().limits.clone();
    let mut meta: Option<SceneMeta> = None;
    let mut frames: Vec<bytes::Bytes> = Vec::new();
    let mut label_maps: Vec<bytes::Bytes> = Vec::new();
    let mut depth_maps: Vec<bytes::Bytes> = Vec::new();
    while let Some(field) = multipart.next_field().await? {
        let name = field.name().unwrap_or("").to_string();
        if name == "meta" {
            let bytes = field.bytes().await?;
            if bytes.len() > limits.json_bytes {
                return Err(ApiError::PayloadTooLarge(
                    "the meta part is too large".into(),
                ));
            }
            let parsed: SceneMeta = serde_json::from_slice(&bytes).map_err(|e| {
                if e.is_data() {
                    ApiError::InvalidBody(format!("meta: {e}"))
                } else {
                    ApiError::MalformedJson(format!("meta: {e}"))
                }
            })?;
            meta = Some(parsed);
        } else if name.starts_with("frame") {
            check_image_type(field.content_type())?;
            if frames.len() == limits.frames_per_upload {
                return Err(ApiError::TooManyFrames {
                    got: frames.len() + 1,
                    max: limits.frames_per_upload,
                });
            }
            frames.push(field.bytes().await?);
        } else if name == "labels" {
            if label_maps.len() == limits.frames_per_upload {
                return Err(ApiError::InvalidBody(format!(
                    "labels: more label maps than the {} frames an upload may carry",
                    limits.frames_per_upload
                )));
            }
            label_maps.push(field.bytes().await?);
        } else if name == "depth" {
            if depth_maps.len() == limits.frames_per_upload {
                return Err(ApiError::InvalidBody(format!(
                    "depth: more depth maps than the {} frames an upload may carry",
                    limits.frames_per_upload
                )));
            }
            depth_maps.push(field.bytes().await?);
        } else {
            return Err(ApiError::BadRequest(format!(
                "unexpected multipart part {name:?} (expected meta, frame, labels and depth)"
            )));
        }
    }
    let meta = meta.ok_or_else(|| ApiError::InvalidBody("missing the JSON meta part".into()))?;
    check_meta_text(&meta, limits.max_text_bytes)?;
    if let Some(location) = &meta.location {
        super::places::check_location("meta.location", location)?;
    }
    if frames.is_empty() {
        return Err(ApiError::InvalidBody(
            "at least one frame part is needed".into(),
        ));
    }
    let decode_limits = state.settings().decode_limits();
    let keep_raw = state.settings().keep_raw_frames;
    let classes = state.settings().labels.classes.len();
    let _decoding = state
        .inner
        .upload_compute
        .clone()
        .acquire_owned()
        .await
        .map_err(|_| ApiError::Unavailable("shutting down".into()))?;
    let scene = state
        .blocking(move |engine| {
            if engine.store().get_place(id)?.is_none() {
                return Err(ApiError::NotFound { what: "place", id });
            }
            let (descriptors, frame_sizes) =
                describe_sized(&frames, &decode_limits, engine.descriptor())?;
            let landmarks = landmarks_of(&meta)?;
            check_landmarks(&landmarks, &frame_sizes)?;
            check_label_maps(&label_maps, &frame_sizes, classes)?;
            check_projection(meta.projection, &frame_sizes)?;
            check_depth_maps(&depth_maps, &frame_sizes)?;
            let panorama_views = match meta.projection {
                Projection::Perspective => None,
                Projection::Equirectangular => Some(describe_panorama_upload(
                    &frames,
                    &depth_maps,
                    &decode_limits,
                    engine.panorama_config(),
                )?),
            };
            let raw_frames = if keep_raw {
                frames.iter().map(|b| b.to_vec()).collect()
            } else {
                Vec::new()
            };
            let record = engine.store().add_scene(NewScene {
                place: id,
                condition: meta.condition,
                captured_at: meta.captured_at,
                landmarks,
                descriptors,
                frame_sizes,
                raw_frames,
                label_maps: label_maps.iter().map(|b| b.to_vec()).collect(),
                projection: meta.projection,
                depth_maps: depth_maps.iter().map(|b| b.to_vec()).collect(),
                panorama_views,
                location: meta.location,
            })?;
            if meta.location.is_some() {
                engine.note_locations_changed();
            }
            engine.note_upload();
            Ok(record)
        })
        .await?;
    metrics::counter!("placerec_scenes_uploaded_total").increment(1);
    Ok((StatusCode::CREATED, Json(Scene::from(scene))))
}

/// A place's scenes.
#[utoipa::path(get, path = "/v1/places/{id}/scenes", tag = "scenes", params(("id" = u64, Path)),
    security(("bearer" = [])),
    responses((status = 200, body = Vec<Scene>), (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn list_scenes(
    _caller: QueryRole,
    state: axum::extract::State<AppState>,
    ApiPath(id): ApiPath<u64>,
) -> Result<Json<Vec<Scene>>, ApiError> {
    let scenes = state
        .blocking(move |engine| {
            let store = engine.store();
            if store.get_place(id)?.is_none() {
                return Err(ApiError::NotFound { what: "place", id });
            }
            Ok(store.scenes_of(id)?.into_iter().map(Scene::from).collect())
        })
        .await?;
    Ok(Json(scenes))
}

/// One scene of a place.
#[utoipa::path(get, path = "/v1/places/{id}/scenes/{scene}", tag = "scenes",
    params(("id" = u64, Path), ("scene" = u64, Path)), security(("bearer" = [])),
    responses((status = 200, body = Scene), (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn get_scene(
    _caller: QueryRole,
    state: axum::extract::State<AppState>,
    ApiPath((id, scene)): ApiPath<(u64, u64)>,
) -> Result<Json<Scene>, ApiError> {
    let scene = state
        .blocking(move |engine| {
            engine
                .store()
                .get_scene(id, scene)?
                .map(Scene::from)
                .ok_or(ApiError::NotFound {
                    what: "scene",
                    id: scene,
                })
        })
        .await?;
    Ok(Json(scene))
}
