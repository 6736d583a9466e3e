//! The decoded-frame type shared by every descriptor, and its conversions.

use image::{DynamicImage, GrayImage, ImageBuffer, Luma, RgbImage};

use super::FeatureError;

/// BT.601 luma weights: the same weights JPEG uses, so gray conversion matches what a camera pipeline expects.
const LUMA_WEIGHTS: [f32; 3] = [0.299, 0.587, 0.114];

/// A decoded frame: row-major, channels interleaved, samples in [0,1].
///
/// `channels` is 1 (gray, also 16-bit depth frames) or 3 (RGB).
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// 1 (gray) or 3 (RGB).
    pub channels: u8,
    /// `width * height * channels` samples, row-major, channels interleaved.
    pub data: Vec<f32>,
}

impl Frame {
    /// Builds a frame after checking `channels` is 1 or 3 and that `data` has exactly `width*height*channels`
    /// samples.
    pub fn new(
        width: u32,
        height: u32,
        channels: u8,
        data: Vec<f32>,
    ) -> Result<Frame, FeatureError> {
        if channels != 1 && channels != 3 {
            return Err(FeatureError::InvalidFrame(format!(
                "channels must be 1 or 3, got {channels}"
            )));
        }
        let expected = width as usize * height as usize * channels as usize;
        if data.len() != expected {
            return Err(FeatureError::InvalidFrame(format!(
                "{width}x{height}x{channels} needs {expected} samples, got {}",
                data.len()
            )));
        }
        Ok(Frame {
            width,
            height,
            channels,
            data,
        })
    }

    /// A one-channel frame whose sample at (x, y) is `sample(x, y)`; handy for synthetic patterns.
    pub fn gray_from_fn(width: u32, height: u32, mut sample: impl FnMut(u32, u32) -> f32) -> Frame {
        let mut data = Vec::with_capacity(width as usize * height as usize);
        for y in 0..height {
            for x in 0..width {
                data.push(sample(x, y));
            }
        }
        Frame {
            width,
            height,
            channels: 1,
            data,
        }
    }

    /// A frame of zeros (black).
    pub fn zeros(width: u32, height: u32, channels: u8) -> Frame {
        Frame {
            width,
            height,
            channels,
            data: vec![0.0; width as usize * height as usize * channels as usize],
        }
    }

    /// RGB 8-bit image -> 3-channel frame, samples / 255.
    pub fn from_rgb8(img: &RgbImage) -> Frame {
        Frame::from_samples(img.width(), img.height(), img.as_raw(), 3, 3, 255.0)
    }

    /// Gray 8-bit image -> 1-channel frame, samples / 255.
    pub fn from_gray8(img: &GrayImage) -> Frame {
        Frame::from_samples(img.width(), img.height(), img.as_raw(), 1, 1, 255.0)
    }

    /// Gray 16-bit image (e.g. a depth frame) -> 1-channel frame, samples / 65535.
    pub fn from_gray16(img: &ImageBuffer<Luma<u16>, Vec<u16>>) -> Frame {
        Frame::from_samples(img.width(), img.height(), img.as_raw(), 1, 1, 65535.0)
    }

    /// Interleaved integer samples with `stored` channels per pixel -> a frame of the first `kept` of them
    /// (so alpha is dropped), each divided by `full_scale`.
    fn from_samples<T: Copy + Into<f32>>(
        width: u32,
        height: u32,
        raw: &[T],
        stored: usize,
        kept: u8,
        full_scale: f32,
    ) -> Frame {
        // Without a channel to drop, a flat pass keeps the conversion vectorisable (it is on the query path).
        let data = if stored == usize::from(kept) {
            raw.iter().map(|&v| v.into() / full_scale).collect()
        } else {
            raw.chunks_exact(stored)
                .flat_map(|pixel| pixel[..usize::from(kept)].iter())
                .map(|&v| v.into() / full_scale)
                .collect()
        };
        Frame {
            width,
            height,
            channels: kept,
            data,
        }
    }

    /// Any decoded image -> frame. Alpha is dropped; 16-bit and float samples are scaled to [0,1]; gray stays
    /// 1 channel, everything else becomes RGB.
    pub fn from_dynamic(img: &DynamicImage) -> Frame {
        let (w, h) = (img.width(), img.height());
        match img {
            DynamicImage::ImageLuma8(g) => Frame::from_gray8(g),
            DynamicImage::ImageLuma16(g) => Frame::from_gray16(g),
            DynamicImage::ImageRgb8(rgb) => Frame::from_rgb8(rgb),
            DynamicImage::ImageLumaA8(la) => Frame::from_samples(w, h, la.as_raw(), 2, 1, 255.0),
            DynamicImage::ImageLumaA16(la) => Frame::from_samples(w, h, la.as_raw(), 2, 1, 65535.0),
            DynamicImage::ImageRgba8(rgba) => Frame::from_samples(w, h, rgba.as_raw(), 4, 3, 255.0),
            DynamicImage::ImageRgb16(rgb) => Frame::from_samples(w, h, rgb.as_raw(), 3, 3, 65535.0),
            DynamicImage::ImageRgba16(rgba) => {
                Frame::from_samples(w, h, rgba.as_raw(), 4, 3, 65535.0)
            }
            other => Frame::from_rgb_f32_image(other),
        }
    }

    fn from_rgb_f32_image(img: &DynamicImage) -> Frame {
        let rgb = img.to_rgb32f();
        Frame {
            width: rgb.width(),
            height: rgb.height(),
            channels: 3,
            data: rgb.as_raw().iter().map(|v| v.clamp(0.0, 1.0)).collect(),
        }
    }

    /// True when `channels` is 1 or 3 and `data` holds exactly `width * height * channels` samples (the fields
    /// are public, so a hand-built frame may not be). Descriptors treat an inconsistent frame as black.
    pub fn is_consistent(&self) -> bool {
        (self.channels == 1 || self.channels == 3)
            && self.data.len() == self.pixel_count() * self.channels as usize
    }

    /// Number of pixels (`width * height`).
    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Sample at (x, y, channel); callers index within bounds.
    pub fn sample(&self, x: u32, y: u32, channel: u8) -> f32 {
        let index = (y as usize * self.width as usize + x as usize) * self.channels as usize
            + channel as usize;
        self.data[index]
    }

    /// Gray (1-channel) version using BT.601 luma; a gray frame is returned as a copy.
    pub fn to_gray(&self) -> Frame {
        if self.channels != 3 {
            return self.clone();
        }
        let [wr, wg, wb] = LUMA_WEIGHTS;
        Frame {
            width: self.width,
            height: self.height,
            channels: 1,
            data: self
                .data
                .chunks_exact(3)
                .map(|p| wr * p[0] + wg * p[1] + wb * p[2])
                .collect(),
        }
    }

    /// 8-bit gray image (BT.601 luma of a colour frame), samples scaled by 255 and rounded: what
    /// local-feature detectors read.
    pub fn to_gray8(&self) -> GrayImage {
        let gray = self.gray();
        let pixels = gray
            .data
            .iter()
            .map(|&v| (v * 255.0).round().clamp(0.0, 255.0) as u8)
            .collect();
        GrayImage::from_raw(self.width, self.height, pixels)
            .unwrap_or_else(|| GrayImage::new(self.width, self.height))
    }

    /// Gray view: borrows a gray frame, converts a colour one.
    pub fn gray(&self) -> std::borrow::Cow<'_, Frame> {
        if self.channels == 1 {
            std::borrow::Cow::Borrowed(self)
        } else {
            std::borrow::Cow::Owned(self.to_gray())
        }
    }

    /// RGB (3-channel) version; a gray frame has its sample replicated to all three channels.
    pub fn to_rgb(&self) -> Frame {
        if self.channels == 3 {
            return self.clone();
        }
        Frame {
            width: self.width,
            height: self.height,
            channels: 3,
            data: self.data.iter().flat_map(|&v| [v, v, v]).collect(),
        }
    }

    /// Resampled copy at `width x height`: area averaging where an axis shrinks, bilinear where it grows.
    pub fn resize(&self, width: u32, height: u32) -> Frame {
        super::resize::resize(self, width, height)
    }

    /// The frame at `size`, borrowing it unchanged when it already has that size.
    pub fn resized_to(&self, size: (u32, u32)) -> std::borrow::Cow<'_, Frame> {
        if (self.width, self.height) == size && self.is_consistent() {
            std::borrow::Cow::Borrowed(self)
        } else {
            std::borrow::Cow::Owned(self.resize(size.0, size.1))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn new_rejects_bad_channel_count_and_length() {
        assert!(Frame::new(2, 2, 2, vec![0.0; 8]).is_err());
        assert!(Frame::new(2, 2, 3, vec![0.0; 11]).is_err());
        assert!(Frame::new(2, 2, 3, vec![0.0; 12]).is_ok());
    }

    #[test]
    fn rgb8_scales_to_unit_range() {
        let img = RgbImage::from_pixel(2, 1, image::Rgb([255, 0, 51]));
        let frame = Frame::from_rgb8(&img);
        assert_eq!(frame.channels, 3);
        assert_eq!(frame.data, vec![1.0, 0.0, 0.2, 1.0, 0.0, 0.2]);
    }

    #[test]
    fn gray_of_pure_colours_uses_luma_weights() {
        let frame = Frame::new(3, 1, 3, vec![1., 0., 0., 0., 1., 0., 0., 0., 1.]).unwrap();
        let gray = frame.to_gray();
        assert_eq!(gray.channels, 1);
        for (got, want) in gray.data.iter().zip(LUMA_WEIGHTS) {
            assert!((got - want).abs() < 1e-6);
        }
    }

    #[test]
    fn rgba_drops_alpha() {
        let img = image::RgbaImage::from_pixel(1, 1, image::Rgba([255, 0, 0, 7]));
        let frame = Frame::from_dynamic(&DynamicImage::ImageRgba8(img));
        assert_eq!(frame.channels, 3);
        assert_eq!(frame.data, vec![1.0, 0.0, 0.0]);
    }

    #[test]
    fn gray16_scales_to_unit_range() {
        let img = ImageBuffer::<Luma<u16>, Vec<u16>>::from_raw(2, 1, vec![65535, 0]).unwrap();
        let frame = Frame::from_dynamic(&DynamicImage::ImageLuma16(img));
        assert_eq!(frame.channels, 1);
        assert_eq!(frame.data, vec![1.0, 0.0]);
    }
}
