//! JPEG / PNG decoding into a [`Frame`] under explicit resource limits.
//!
//! The header is parsed first and its claimed dimensions checked against [`DecodeLimits`] before any pixel
//! buffer is allocated, so an image bomb (a tiny file whose header claims 100000x100000) is rejected cheaply.
//! The decode runs under `catch_unwind`: a decoder bug triggered by hostile bytes becomes a
//! [`DecodeError::DecoderPanic`], never a dead process.

use std::io::Cursor;
use std::panic::{catch_unwind, AssertUnwindSafe};

use image::error::{ImageError, LimitErrorKind};
use image::{DynamicImage, ImageDecoder, ImageFormat, ImageReader, Limits};

use super::resize::resize_gray8;
use super::Frame;

/// Resource limits applied to every decode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct DecodeLimits {
    /// Largest accepted width in pixels.
    pub max_width: u32,
    /// Largest accepted height in pixels.
    pub max_height: u32,
    /// Largest accepted `width * height`.
    pub max_pixels: u64,
    /// Largest total allocation (decoder buffer plus the f32 frame), in bytes.
    pub max_alloc_bytes: u64,
}

impl Default for DecodeLimits {
    /// 8192 x 8192, 40 Mpx, 512 MiB.
    fn default() -> Self {
        DecodeLimits {
            max_width: 8192,
            max_height: 8192,
            max_pixels: 40_000_000,
            max_alloc_bytes: 512 * 1024 * 1024,
        }
    }
}

/// Why a byte buffer could not be decoded into a frame.
#[derive(Debug, thiserror::Error, Clone, PartialEq, Eq)]
pub enum DecodeError {
    /// No bytes at all.
    #[error("empty image data")]
    Empty,
    /// The header claims dimensions (or a buffer size derived from them) beyond the limits.
    #[error("image of {width}x{height} exceeds the decode limits")]
    TooLarge {
        /// Claimed width.
        width: u32,
        /// Claimed height.
        height: u32,
    },
    /// Not a JPEG or PNG (by content, not by name), or a JPEG/PNG variant the decoder does not support.
    #[error("unsupported image format: {0}")]
    UnsupportedFormat(String),
    /// Malformed or truncated data.
    #[error("corrupt image data: {0}")]
    Corrupt(String),
    /// The header claims a zero width or height.
    #[error("image has zero width or height")]
    ZeroSize,
    /// The decoder panicked on this input (caught; the input is treated as hostile).
    #[error("image decoder failed unexpectedly on this input")]
    DecoderPanic,
}

/// Decodes JPEG or PNG bytes (format sniffed from the content) into a frame.
///
/// Accepted sample layouts: 8-bit gray, gray+alpha, RGB, RGBA; 16-bit gray (depth frames) and 16-bit
/// RGB(A). Alpha is dropped; 16-bit samples are scaled to [0,1]. Gray stays 1 channel, colour becomes 3.
pub fn decode_image(bytes: &[u8], limits: &DecodeLimits) -> Result<Frame, DecodeError> {
    if bytes.is_empty() {
        return Err(DecodeError::Empty);
    }
    match catch_unwind(AssertUnwindSafe(|| decode_unguarded(bytes, limits))) {
        Ok(result) => result,
        Err(_) => Err(DecodeError::DecoderPanic),
    }
}

fn decode_unguarded(bytes: &[u8], limits: &DecodeLimits) -> Result<Frame, DecodeError> {
    let mut reader = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| DecodeError::Corrupt(e.to_string()))?;
    let format = reader.format();
    if !matches!(format, Some(ImageFormat::Png) | Some(ImageFormat::Jpeg)) {
        return Err(DecodeError::UnsupportedFormat(match format {
            Some(f) => format!("{f:?}"),
            None => "unrecognised content".to_owned(),
        }));
    }
    // The dimension limits are strict in `image`: the PNG decoder checks them right after IHDR and the JPEG
    // decoder right after the frame header, before anything the size of the image is allocated.
    let mut image_limits = Limits::default();
    image_limits.max_image_width = Some(limits.max_width);
    image_limits.max_image_height = Some(limits.max_height);
    image_limits.max_alloc = Some(limits.max_alloc_bytes);
    reader.limits(image_limits);

    let decoder = match reader.into_decoder() {
        Ok(decoder) => decoder,
        Err(ImageError::Limits(limit)) => {
            return Err(match limit.kind() {
                LimitErrorKind::DimensionError | LimitErrorKind::InsufficientMemory => {
                    match claimed_dimensions(bytes) {
                        Some((width, height)) => DecodeError::TooLarge { width, height },
                        None => DecodeError::Corrupt(limit.to_string()),
                    }
                }
                LimitErrorKind::Unsupported { .. } => {
                    DecodeError::UnsupportedFormat(limit.to_string())
                }
                _ => DecodeError::Corrupt(limit.to_string()),
            })
        }
        Err(err) => return Err(map_image_error(err)),
    };

    let (width, height) = decoder.dimensions();
    let frame_bytes = u64::from(width) * u64::from(height) * 3 * std::mem::size_of::<f32>() as u64;
    check_size(
        width,
        height,
        decoder.total_bytes().saturating_add(frame_bytes),
        limits,
    )?;

    let image = DynamicImage::from_decoder(decoder).map_err(map_image_error)?;
    Ok(Frame::from_dynamic(&image))
}

/// Decodes JPEG or PNG bytes into a gray (1-channel) frame: what every modality but colour
/// starts from. A JPEG's luma plane is decoded alone (no chroma upsampling, no colour
/// conversion); a PNG, or a JPEG the luma path refuses, goes
/// through [`decode_image`] and BT.601 conversion. The limits and error kinds are
/// [`decode_image`]'s.
pub fn decode_gray(bytes: &[u8], limits: &DecodeLimits) -> Result<Frame, DecodeError> {
    decode_gray_at(bytes, limits, None)
}

/// [`decode_gray`], resampled to `size` when given. A JPEG's luma plane is decoded at the
/// smallest DCT scale that covers `size` and its 8-bit samples resampled straight to `size`, so
/// a query whose descriptors all read one working size neither inverse-transforms nor holds its
/// full-size frame. The values are close to, not equal to, resizing [`decode_gray`]'s frame: the
/// scaled inverse DCT low-passes differently from the area filter (tests bound the difference).
pub fn decode_gray_at(
    bytes: &[u8],
    limits: &DecodeLimits,
    size: Option<(u32, u32)>,
) -> Result<Frame, DecodeError> {
    if bytes.is_empty() {
        return Err(DecodeError::Empty);
    }
    let through_colour = || {
        decode_image(bytes, limits).map(|frame| match size {
            Some(size) => frame.gray().resized_to(size).into_owned(),
            None => frame.to_gray(),
        })
    };
    if !bytes.starts_with(&[0xFF, 0xD8]) {
        return through_colour();
    }
    match catch_unwind(AssertUnwindSafe(|| decode_jpeg_luma(bytes, limits, size))) {
        Ok(Ok(luma)) => Ok(match size {
            Some((width, height)) if (width, height) != (luma.width, luma.height) => {
                resize_gray8(&luma.samples, luma.width, luma.height, width, height)
            }
            _ => Frame {
                width: luma.width,
                height: luma.height,
                channels: 1,
                data: luma.samples.iter().map(|&v| f32::from(v) / 255.0).collect(),
            },
        }),
        // Oversized is final; anything else the full decoder may still read (and, if not, says
        // why in its own words).
        Ok(Err(e @ DecodeError::TooLarge { .. })) => Err(e),
        Ok(Err(_)) | Err(_) => through_colour(),
    }
}

/// A JPEG's decoded luma plane, 8 bits per sample.
struct LumaPlane {
    width: u32,
    height: u32,
    samples: Vec<u8>,
}

/// The libjpeg DCT scales 1/8, 2/8, 4/8 and 8/8: the ones libjpeg-turbo has SIMD inverse DCTs for.
const DCT_SCALES: [u8; 4] = [1, 2, 4, 8];

/// Decodes a JPEG's luma plane with libjpeg-turbo (the `mozjpeg` crate), at the smallest DCT scale
/// whose output still covers `target` in both dimensions (full size without one). Scaling in the
/// DCT domain skips most of the inverse transform's work: a 640x480 query for HOG's 128x64 frame
/// is decoded at 160x120. Errors from libjpeg arrive as unwinds, caught by the caller.
fn decode_jpeg_luma(
    bytes: &[u8],
    limits: &DecodeLimits,
    target: Option<(u32, u32)>,
) -> Result<LumaPlane, DecodeError> {
    let corrupt = |e: std::io::Error| DecodeError::Corrupt(e.to_string());
    let pixels = |(w, h): (usize, usize)| -> Result<(u32, u32), DecodeError> {
        let side = |v: usize| u32::try_from(v).map_err(|_| DecodeError::Corrupt("size".into()));
        Ok((side(w)?, side(h)?))
    };
    let mut decompress = mozjpeg::Decompress::new_mem(bytes).map_err(corrupt)?;
    let (width, height) = pixels(decompress.size())?;
    // The 8-bit plane and the f32 frame at the encoded size bound what any scale allocates.
    let needed = u64::from(width) * u64::from(height) * (1 + std::mem::size_of::<f32>() as u64);
    check_size(width, height, needed, limits)?;
    // libjpeg's scaled size is ceil(size * n / 8).
    let scaled = |size: u32, n: u8| (u64::from(size) * u64::from(n)).div_ceil(8);
    let numerator = target.map_or(8, |(tw, th)| {
        DCT_SCALES
            .into_iter()
            .find(|&n| scaled(width, n) >= u64::from(tw) && scaled(height, n) >= u64::from(th))
            .unwrap_or(8)
    });
    decompress.scale(numerator);
    let mut started = decompress.grayscale().map_err(corrupt)?;
    let (out_width, out_height) = pixels((started.width(), started.height()))?;
    let samples: Vec<u8> = started.read_scanlines().map_err(corrupt)?;
    started.finish().map_err(corrupt)?;
    if samples.len() as u64 != u64::from(out_width) * u64::from(out_height) {
        return Err(DecodeError::Corrupt(format!(
            "luma plane of {} samples for {out_width}x{out_height}",
            samples.len()
        )));
    }
    Ok(LumaPlane {
        width: out_width,
        height: out_height,
        samples,
    })
}

/// Refuses a zero-sized image, and one whose dimensions, pixel count or `needed` bytes exceed
/// `limits`, before anything image-sized is allocated.
fn check_size(
    width: u32,
    height: u32,
    needed: u64,
    limits: &DecodeLimits,
) -> Result<(), DecodeError> {
    if width == 0 || height == 0 {
        return Err(DecodeError::ZeroSize);
    }
    if width > limits.max_width
        || height > limits.max_height
        || u64::from(width) * u64::from(height) > limits.max_pixels
        || needed > limits.max_alloc_bytes
    {
        return Err(DecodeError::TooLarge { width, height });
    }
    Ok(())
}

fn map_image_error(err: ImageError) -> DecodeError {
    match err {
        ImageError::Unsupported(e) => DecodeError::UnsupportedFormat(e.to_string()),
        ImageError::Limits(e) => DecodeError::Corrupt(format!("limit: {e}")),
        other => DecodeError::Corrupt(other.to_string()),
    }
}

/// Reads the dimensions a header claims without decoding (used only to report a rejected bomb's size).
fn claimed_dimensions(bytes: &[u8]) -> Option<(u32, u32)> {
    if let Some((w, h)) = png_ihdr_dimensions(bytes) {
        return Some((w, h));
    }
    // A JPEG decoder only parses headers in `into_decoder`, so asking again without the dimension limits
    // costs one header parse and allocates nothing image-sized.
    let mut reader = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .ok()?;
    if reader.format() != Some(ImageFormat::Jpeg) {
        return None;
    }
    reader.no_limits();
    reader.into_dimensions().ok()
}

fn png_ihdr_dimensions(bytes: &[u8]) -> Option<(u32, u32)> {
    const SIGNATURE: &[u8] = b"\x89PNG\r\n\x1a\n";
    if bytes.len() < 24 || !bytes.starts_with(SIGNATURE) || &bytes[12..16] != b"IHDR" {
        return None;
    }
    let be = |i: usize| u32::from_be_bytes([bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]]);
    Some((be(16), be(20)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::codecs::jpeg::JpegEncoder;
    use image::{ImageBuffer, ImageEncoder, Luma, Rgb, Rgba};

    fn encode_png(image: &DynamicImage) -> Vec<u8> {
        let mut bytes = Vec::new();
        image
            .write_to(&mut Cursor::new(&mut bytes), ImageFormat::Png)
            .unwrap();
        bytes
    }

    fn encode_jpeg_rgb(image: &image::RgbImage, quality: u8) -> Vec<u8> {
        let mut bytes = Vec::new();
        JpegEncoder::new_with_quality(&mut bytes, quality)
            .write_image(
                image.as_raw(),
                image.width(),
                image.height(),
                image::ExtendedColorType::Rgb8,
            )
            .unwrap();
        bytes
    }

    fn gradient_rgb(width: u32, height: u32) -> image::RgbImage {
        image::RgbImage::from_fn(width, height, |x, y| {
            Rgb([(x * 255 / width) as u8, (y * 255 / height) as u8, 128])
        })
    }

    fn crc32(bytes: &[u8]) -> u32 {
        let mut crc = 0xFFFF_FFFFu32;
        for &byte in bytes {
            crc ^= u32::from(byte);
            for _ in 0..8 {
                let mask = (crc & 1).wrapping_neg();
                crc = (crc >> 1) ^ (0xEDB8_8320 & mask);
            }
        }
        !crc
    }

    fn png_chunk(out: &mut Vec<u8>, kind: &[u8; 4], payload: &[u8]) {
        out.extend_from_slice(&(payload.len() as u32).to_be_bytes());
        let mut typed = kind.to_vec();
        typed.extend_from_slice(payload);
        out.extend_from_slice(&typed);
        out.extend_from_slice(&crc32(&typed).to_be_bytes());
    }

    /// A syntactically valid PNG header whose IHDR claims `width x height` 8-bit RGB.
    fn png_bomb_header(width: u32, height: u32) -> Vec<u8> {
        let mut bytes = b"\x89PNG\r\n\x1a\n".to_vec();
        let mut ihdr = Vec::new();
        ihdr.extend_from_slice(&width.to_be_bytes());
        ihdr.extend_from_slice(&height.to_be_bytes());
        ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
        png_chunk(&mut bytes, b"IHDR", &ihdr);
        // A tiny zlib stream (stored, empty) so a decoder that reads up to IDAT finds one.
        png_chunk(
            &mut bytes,
            b"IDAT",
            &[0x78, 0x01, 0x01, 0x00, 0x00, 0xff, 0xff, 0, 0, 0, 1],
        );
        png_chunk(&mut bytes, b"IEND", &[]);
        bytes
    }

    #[test]
    fn crc32_matches_the_known_check_value() {
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
    }

    #[test]
    fn png_rgb8_round_trips_exactly() {
        let rgb = gradient_rgb(13, 7);
        let bytes = encode_png(&DynamicImage::ImageRgb8(rgb.clone()));
        let frame = decode_image(&bytes, &DecodeLimits::default()).unwrap();
        assert_eq!(frame, Frame::from_rgb8(&rgb));
    }

    #[test]
    fn png_gray8_stays_one_channel() {
        let gray = image::GrayImage::from_fn(5, 4, |x, y| Luma([(x * 40 + y) as u8]));
        let bytes = encode_png(&DynamicImage::ImageLuma8(gray.clone()));
        let frame = decode_image(&bytes, &DecodeLimits::default()).unwrap();
        assert_eq!(frame, Frame::from_gray8(&gray));
    }

    #[test]
    fn png_rgba8_drops_alpha() {
        let rgba =
            image::RgbaImage::from_fn(3, 2, |x, _| Rgba([255, (x * 100) as u8, 0, (x * 80) as u8]));
        let bytes = encode_png(&DynamicImage::ImageRgba8(rgba));
        let frame = decode_image(&bytes, &DecodeLimits::default()).unwrap();
        assert_eq!(frame.channels, 3);
        assert_eq!(frame.data.len(), 3 * 2 * 3);
        assert_eq!(&frame.data[..6], &[1.0, 0.0, 0.0, 1.0, 100.0 / 255.0, 0.0]);
    }

    #[test]
    fn png_gray16_scales_to_unit_range() {
        let depth =
            ImageBuffer::<Luma<u16>, Vec<u16>>::from_raw(3, 1, vec![0, 32768, 65535]).unwrap();
        let bytes = encode_png(&DynamicImage::ImageLuma16(depth));
        let frame = decode_image(&bytes, &DecodeLimits::default()).unwrap();
        assert_eq!(frame.channels, 1);
        assert_eq!(frame.data[0], 0.0);
        assert!((frame.data[1] - 32768.0 / 65535.0).abs() < 1e-7);
        assert_eq!(frame.data[2], 1.0);
    }

    #[test]
    fn jpeg_rgb_decodes_close_to_the_source() {
        let rgb = gradient_rgb(64, 48);
        let bytes = encode_jpeg_rgb(&rgb, 95);
        let frame = decode_image(&bytes, &DecodeLimits::default()).unwrap();
        assert_eq!((frame.width, frame.height, frame.channels), (64, 48, 3));
        let source = Frame::from_rgb8(&rgb);
        let mean_abs = crate::features::resize::tests::mean_difference(&frame.data, &source.data);
        assert!(mean_abs < 0.02, "mean abs error {mean_abs}");
    }

    #[test]
    fn jpeg_gray_stays_one_channel() {
        let gray = image::GrayImage::from_fn(16, 16, |x, _| Luma([(x * 16) as u8]));
        let mut bytes = Vec::new();
        JpegEncoder::new_with_quality(&mut bytes, 90)
            .write_image(gray.as_raw(), 16, 16, image::ExtendedColorType::L8)
            .unwrap();
        let frame = decode_image(&bytes, &DecodeLimits::default()).unwrap();
        assert_eq!((frame.width, frame.height, frame.channels), (16, 16, 1));
    }

    #[test]
    fn empty_bytes_are_rejected() {
        assert_eq!(
            decode_image(&[], &DecodeLimits::default()),
            Err(DecodeError::Empty)
        );
    }

    #[test]
    fn unknown_content_is_unsupported() {
        let err = decode_image(b"GIF89a not really a gif", &DecodeLimits::default()).unwrap_err();
        assert!(matches!(err, DecodeError::UnsupportedFormat(_)), "{err:?}");
        let err = decode_image(b"hello world, plain text", &DecodeLimits::default()).unwrap_err();
        assert!(matches!(err, DecodeError::UnsupportedFormat(_)), "{err:?}");
    }

    #[test]
    fn truncated_png_and_jpeg_are_corrupt() {
        let png = encode_png(&DynamicImage::ImageRgb8(gradient_rgb(32, 32)));
        let jpeg = encode_jpeg_rgb(&gradient_rgb(32, 32), 90);
        for bytes in [
            &png[..png.len() / 2],
            &png[..20],
            &jpeg[..jpeg.len() / 2],
            &jpeg[..4],
        ] {
            let err = decode_image(bytes, &DecodeLimits::default()).unwrap_err();
            assert!(
                matches!(
                    err,
                    DecodeError::Corrupt(_) | DecodeError::UnsupportedFormat(_)
                ),
                "{err:?}"
            );
        }
    }

    #[test]
    fn random_garbage_after_a_valid_signature_is_an_error_not_a_panic() {
        let mut state = 0x2545_F491_4F6C_DD1Du64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state as u8
        };
        for prefix in [&b"\x89PNG\r\n\x1a\n"[..], &[0xFF, 0xD8, 0xFF][..], &[][..]] {
            for len in [1usize, 10, 100, 5000] {
                let mut bytes = prefix.to_vec();
                bytes.extend((0..len).map(|_| next()));
                assert!(decode_image(&bytes, &DecodeLimits::default()).is_err());
            }
        }
    }

    #[test]
    fn png_bomb_header_is_too_large_before_decoding() {
        let bytes = png_bomb_header(100_000, 100_000);
        let err = decode_image(&bytes, &DecodeLimits::default()).unwrap_err();
        assert_eq!(
            err,
            DecodeError::TooLarge {
                width: 100_000,
                height: 100_000
            }
        );
    }

    #[test]
    fn png_within_each_axis_but_over_the_pixel_budget_is_too_large() {
        let bytes = png_bomb_header(8000, 8000);
        let err = decode_image(&bytes, &DecodeLimits::default()).unwrap_err();
        assert_eq!(
            err,
            DecodeError::TooLarge {
                width: 8000,
                height: 8000
            }
        );
    }

    #[test]
    fn small_limits_reject_a_real_image() {
        let bytes = encode_png(&DynamicImage::ImageRgb8(gradient_rgb(40, 30)));
        let limits = DecodeLimits {
            max_width: 32,
            ..DecodeLimits::default()
        };
        let err = decode_image(&bytes, &limits).unwrap_err();
        assert_eq!(
            err,
            DecodeError::TooLarge {
                width: 40,
                height: 30
            }
        );
        let limits = DecodeLimits {
            max_alloc_bytes: 1000,
            ..DecodeLimits::default()
        };
        assert!(matches!(
            decode_image(&bytes, &limits),
            Err(DecodeError::TooLarge { .. })
        ));
    }

    #[test]
    fn jpeg_sof_claiming_huge_dimensions_is_too_large() {
        let mut bytes = encode_jpeg_rgb(&gradient_rgb(16, 16), 90);
        // Patch the baseline frame header (SOF0: FF C0, length, precision, height, width) to 60000x60000.
        let sof = bytes
            .windows(2)
            .position(|w| w == [0xFF, 0xC0])
            .expect("baseline JPEG has SOF0");
        let dims = 60000u16.to_be_bytes();
        bytes[sof + 5..sof + 7].copy_from_slice(&dims);
        bytes[sof + 7..sof + 9].copy_from_slice(&dims);
        let err = decode_image(&bytes, &DecodeLimits::default()).unwrap_err();
        assert_eq!(
            err,
            DecodeError::TooLarge {
                width: 60000,
                height: 60000
            }
        );
    }

    #[test]
    fn zero_width_png_header_is_an_error() {
        let bytes = png_bomb_header(0, 10);
        assert!(decode_image(&bytes, &DecodeLimits::default()).is_err());
    }

    /// A textured colour scene: edges in every direction and colour that luma alone must match.
    fn textured_rgb(width: u32, height: u32) -> image::RgbImage {
        image::RgbImage::from_fn(width, height, |x, y| {
            let stripes = if (x / 9 + y / 13) % 2 == 0 { 60 } else { 0 };
            let ring = (((x as f32 - 200.0).hypot(y as f32 - 150.0) / 7.0).sin() * 40.0) as i32;
            let v = |base: i32| (base + stripes + ring).clamp(0, 255) as u8;
            Rgb([v(90 + (x % 50) as i32), v(120), v(60 + (y % 70) as i32)])
        })
    }

    #[test]
    fn the_luma_path_matches_the_full_decode_to_gray() {
        let limits = DecodeLimits::default();
        // A smooth gradient has almost no gradient for HOG to see, so its descriptor is all
        // rounding: only its pixels are compared.
        for (image, quality, textured) in [
            (textured_rgb(640, 480), 90, true),
            (textured_rgb(333, 251), 70, true),
            (gradient_rgb(161, 97), 75, false),
        ] {
            let jpeg = encode_jpeg_rgb(&image, quality);
            let luma = decode_gray(&jpeg, &limits).unwrap();
            let full = decode_image(&jpeg, &limits).unwrap().to_gray();
            assert_eq!(
                (luma.width, luma.height, luma.channels),
                (full.width, full.height, 1)
            );
            let diffs: Vec<f32> = luma
                .data
                .iter()
                .zip(&full.data)
                .map(|(a, b)| (a - b).abs() * 255.0)
                .collect();
            let mean = diffs.iter().sum::<f32>() / diffs.len() as f32;
            let max = diffs.iter().copied().fold(0.0, f32::max);
            // Y is what RGB-to-gray rebuilds, up to rounding and clamping in the colour path.
            assert!(
                mean < 0.75 && max <= 6.0,
                "mean {mean}, max {max} grey levels"
            );
            if !textured {
                continue;
            }
            let cfg = crate::features::DescriptorConfig::default();
            let (a, b) = (
                crate::features::describe_frame(&luma, &cfg),
                crate::features::describe_frame(&full, &cfg),
            );
            let cosine: f32 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
            assert!(cosine > 0.999, "descriptor cosine {cosine}");
        }
    }

    /// `bytes` decoded straight to `size` (checked to be a one-channel frame of that size), and
    /// `full`, its full-size gray decode, resized to it.
    fn decoded_at_and_resized(bytes: &[u8], full: &Frame, size: (u32, u32)) -> (Frame, Frame) {
        let direct = decode_gray_at(bytes, &DecodeLimits::default(), Some(size)).unwrap();
        assert_eq!(
            (direct.width, direct.height, direct.channels),
            (size.0, size.1, 1)
        );
        (direct, full.resize(size.0, size.1))
    }

    /// Measured: at the DCT's own sizes (2/8 and 4/8) the scaled decode is within 0.3 grey
    /// levels on average of area-resizing the full frame; resized on to 128x64 the noisy texture
    /// differs by 3.7 levels (the two filters pass its fine grain differently), with the HOG
    /// descriptors at cosine 0.991. A wrong scale, offset or orientation is tens of levels.
    #[test]
    fn a_dct_scaled_decode_stays_close_to_resizing_the_full_frame() {
        let limits = DecodeLimits::default();
        let cfg = crate::features::DescriptorConfig::default();
        for image in [textured_rgb(640, 480), gradient_rgb(640, 480)] {
            let jpeg = encode_jpeg_rgb(&image, 90);
            let full = decode_gray(&jpeg, &limits).unwrap();
            for (size, levels) in [((128, 64), 5.0), ((320, 240), 0.5), ((160, 120), 0.5)] {
                let (scaled, resized) = decoded_at_and_resized(&jpeg, &full, size);
                let mean =
                    crate::features::resize::tests::mean_difference(&scaled.data, &resized.data);
                assert!(mean * 255.0 < levels, "{size:?}: mean difference {mean}");
                let hog =
                    |frame: &Frame| crate::features::describe_frame(&frame.resize(128, 64), &cfg);
                let cosine: f32 = hog(&scaled)
                    .iter()
                    .zip(&hog(&resized))
                    .map(|(x, y)| x * y)
                    .sum();
                assert!(cosine > 0.985, "{size:?}: descriptor cosine {cosine}");
                // The figures README "Descriptors" quotes: `cargo test --lib a_dct_scaled -- --nocapture`.
                eprintln!(
                    "{size:?}: mean difference {:.2} grey levels, HOG cosine {cosine:.3}",
                    mean * 255.0
                );
            }
        }
    }

    #[test]
    fn decoding_straight_to_a_working_size_matches_resizing_the_gray_frame() {
        let limits = DecodeLimits::default();
        let jpeg = encode_jpeg_rgb(&textured_rgb(640, 480), 90);
        let png = encode_png(&DynamicImage::ImageRgb8(textured_rgb(200, 150)));
        for bytes in [&jpeg, &png] {
            let full = decode_gray(bytes, &limits).unwrap();
            // Sizes no smaller DCT scale covers: decoded at full size, then resized.
            for size in [(600, 460), (full.width, full.height), (700, 500)] {
                let (direct, resized) = decoded_at_and_resized(bytes, &full, size);
                let worst =
                    crate::features::resize::tests::largest_difference(&direct.data, &resized.data);
                assert!(worst < 1e-5, "{size:?}: {worst}");
            }
            assert_eq!(decode_gray_at(bytes, &limits, None).unwrap(), full);
        }
        // The limits apply to the encoded size, not the working (or DCT-scaled) size.
        let small = DecodeLimits {
            max_width: 320,
            ..DecodeLimits::default()
        };
        assert_eq!(
            decode_gray_at(&jpeg, &small, Some((128, 64))).unwrap_err(),
            DecodeError::TooLarge {
                width: 640,
                height: 480
            }
        );
    }

    #[test]
    fn the_luma_path_refuses_what_the_full_decoder_refuses() {
        let limits = DecodeLimits::default();
        let jpeg = encode_jpeg_rgb(&textured_rgb(640, 480), 90);
        // Truncated data: the same answer as the full decoder (it reads what it can or says why).
        let cut = &jpeg[..jpeg.len() / 2];
        assert_eq!(
            decode_gray(cut, &limits).map(|f| (f.width, f.height)),
            decode_image(cut, &limits).map(|f| (f.width, f.height))
        );
        let small = DecodeLimits {
            max_width: 320,
            ..DecodeLimits::default()
        };
        assert_eq!(
            decode_gray(&jpeg, &small).unwrap_err(),
            DecodeError::TooLarge {
                width: 640,
                height: 480
            }
        );
        assert_eq!(decode_gray(&[], &limits).unwrap_err(), DecodeError::Empty);
        assert!(decode_gray(&[0xFF, 0xD8, 0xFF], &limits).is_err());
        // A PNG is decoded in full and converted.
        let png = encode_png(&DynamicImage::ImageRgb8(gradient_rgb(64, 48)));
        assert_eq!(
            decode_gray(&png, &limits).unwrap(),
            decode_image(&png, &limits).unwrap().to_gray()
        );
    }
}
