//! GIST-like descriptor: Gabor energies on a pyramid, averaged on a grid.
//!
//! The gray frame is resampled to the working size; each pyramid level halves it (area averaging). At every
//! level the same complex Gabor filter bank is applied: an isotropic Gaussian envelope (sigma = 0.56 x
//! wavelength, about one octave of bandwidth) times a complex carrier whose wave vector points at angle
//! `k * 180 / orientations` degrees (0 degrees = carrier along x, so it responds to vertical stripes). So the
//! coarser levels see wavelengths of 2x, 4x ... the base wavelength at the working size, like the scales of
//! the original GIST, without large kernels.
//!
//! With an isotropic envelope a Gabor kernel is separable into two 1-D complex kernels, so each filter costs
//! one real-by-complex pass along x and one complex-by-complex pass along y. The kernel's DC response is
//! removed exactly by subtracting a matching multiple of the Gaussian-blurred image (itself separable), so
//! uniform regions and brightness offsets give zero energy. Energy = |response|, averaged per grid cell.

use serde::{Deserialize, Serialize};

use super::Frame;

/// Envelope sigma as a multiple of the wavelength: about one octave of frequency bandwidth.
const SIGMA_PER_WAVELENGTH: f32 = 0.56;
/// Kernel half-width in sigmas; the envelope is below 1% beyond it.
const KERNEL_RADIUS_SIGMAS: f32 = 3.0;

/// GIST-like parameters. Length at the defaults: 3 scales x 8 orientations x 4x4 cells = **384**.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct GistConfig {
    /// Size the gray frame is resampled to (the finest pyramid level).
    pub working_size: (u32, u32),
    /// Pyramid levels (scales); each halves the previous level.
    pub scales: u32,
    /// Carrier orientations over 0..180 degrees.
    pub orientations: u32,
    /// Carrier wavelength in pixels at each level.
    pub wavelength: f32,
    /// Cells across and down for the energy averages.
    pub grid: (u32, u32),
}

impl Default for GistConfig {
    fn default() -> Self {
        GistConfig {
            working_size: (64, 64),
            scales: 3,
            orientations: 8,
            wavelength: 4.0,
            grid: (4, 4),
        }
    }
}

impl GistConfig {
    /// Descriptor length: `scales * orientations * grid.0 * grid.1`.
    pub fn len(&self) -> usize {
        self.scales as usize
            * self.orientations as usize
            * self.grid.0 as usize
            * self.grid.1 as usize
    }

    /// True when the configuration yields no values.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// GIST-like descriptor of `frame`; order: scale, then orientation, then cells row-major.
pub fn gist(frame: &Frame, cfg: &GistConfig) -> Vec<f32> {
    let gray = frame.gray();
    let mut level = gray.resized_to(cfg.working_size).into_owned();
    let mut out = Vec::with_capacity(cfg.len());
    let kernels: Vec<Gabor1d> = (0..cfg.orientations)
        .map(|k| {
            let angle = k as f32 * std::f32::consts::PI / cfg.orientations as f32;
            Gabor1d::new(cfg.wavelength, angle)
        })
        .collect();
    let cells = cfg.grid.0 as usize * cfg.grid.1 as usize;
    for scale in 0..cfg.scales {
        if scale > 0 {
            level = level.resize((level.width / 2).max(1), (level.height / 2).max(1));
        }
        let mut filter = LevelFilter::new(&level);
        for kernel in &kernels {
            let energy = filter.energy(kernel);
            out.extend(grid_means(&energy, level.width, level.height, cfg.grid));
        }
    }
    out.resize(cfg.scales as usize * kernels.len() * cells, 0.0);
    out
}

/// The separable factors of one complex Gabor kernel, plus what removing its DC needs.
struct Gabor1d {
    radius: usize,
    x_re: Vec<f32>,
    x_im: Vec<f32>,
    y_re: Vec<f32>,
    y_im: Vec<f32>,
    envelope: Vec<f32>,
    /// (sum of the 2-D kernel) / (sum of the 2-D envelope), complex.
    dc: (f32, f32),
}

impl Gabor1d {
    fn new(wavelength: f32, angle: f32) -> Gabor1d {
        let sigma = SIGMA_PER_WAVELENGTH * wavelength;
        let radius = (KERNEL_RADIUS_SIGMAS * sigma).ceil().max(1.0) as usize;
        let omega = 2.0 * std::f32::consts::PI / wavelength;
        let (kx, ky) = (omega * angle.cos(), omega * angle.sin());
        let taps = -(radius as isize)..=radius as isize;
        let envelope: Vec<f32> = taps
            .clone()
            .map(|t| (-(t * t) as f32 / (2.0 * sigma * sigma)).exp())
            .collect();
        let env_sum: f32 = envelope.iter().sum();
        let envelope: Vec<f32> = envelope.iter().map(|e| e / env_sum).collect();
        let carrier = |k: f32| -> (Vec<f32>, Vec<f32>) {
            taps.clone()
                .zip(&envelope)
                .map(|(t, e)| (e * (k * t as f32).cos(), e * (k * t as f32).sin()))
                .unzip()
        };
        let (x_re, x_im) = carrier(kx);
        let (y_re, y_im) = carrier(ky);
        let sum = |v: &[f32]| v.iter().sum::<f32>();
        let (sx, sy) = ((sum(&x_re), sum(&x_im)), (sum(&y_re), sum(&y_im)));
        // The envelope sums to 1 per axis, so the 2-D envelope sum is 1 and dc = sx * sy.
        let dc = (sx.0 * sy.0 - sx.1 * sy.1, sx.0 * sy.1 + sx.1 * sy.0);
        Gabor1d {
            radius,
            x_re,
            x_im,
            y_re,
            y_im,
            envelope,
            dc,
        }
    }
}

/// Scratch buffers for filtering one pyramid level; the Gaussian blur (for DC removal) is cached per radius.
struct LevelFilter<'a> {
    level: &'a Frame,
    blurred: Option<(usize, Vec<f32>)>,
    padded: Vec<f32>,
    mid_re: Vec<f32>,
    mid_im: Vec<f32>,
}

impl<'a> LevelFilter<'a> {
    fn new(level: &'a Frame) -> Self {
        let n = level.pixel_count();
        LevelFilter {
            level,
            blurred: None,
            padded: Vec::new(),
            mid_re: vec![0.0; n],
            mid_im: vec![0.0; n],
        }
    }

    fn energy(&mut self, kernel: &Gabor1d) -> Vec<f32> {
        let (width, height) = (self.level.width as usize, self.level.height as usize);
        let n = width * height;
        if self.blurred.as_ref().map(|(r, _)| *r) != Some(kernel.radius) {
            let mut blur_mid = vec![0.0; n];
            let mut unused = vec![0.0; n];
            let zeros = vec![0.0; kernel.envelope.len()];
            convolve_rows(
                &self.level.data,
                width,
                kernel.radius,
                &kernel.envelope,
                &zeros,
                &mut self.padded,
                &mut blur_mid,
                &mut unused,
            );
            let mut blurred = vec![0.0; n];
            let mut unused_im = vec![0.0; n];
            convolve_columns(
                (&blur_mid, &unused),
                width,
                height,
                kernel.radius,
                (&kernel.envelope, &zeros),
                (&mut blurred, &mut unused_im),
            );
            self.blurred = Some((kernel.radius, blurred));
        }
        convolve_rows(
            &self.level.data,
            width,
            kernel.radius,
            &kernel.x_re,
            &kernel.x_im,
            &mut self.padded,
            &mut self.mid_re,
            &mut self.mid_im,
        );
        let mut re = vec![0.0; n];
        let mut im = vec![0.0; n];
        convolve_columns(
            (&self.mid_re, &self.mid_im),
            width,
            height,
            kernel.radius,
            (&kernel.y_re, &kernel.y_im),
            (&mut re, &mut im),
        );
        let blurred = self
            .blurred
            .as_ref()
            .map(|(_, b)| b.as_slice())
            .unwrap_or(&[]);
        let (dc_re, dc_im) = kernel.dc;
        re.iter()
            .zip(&im)
            .zip(blurred)
            .map(|((&r, &i), &b)| {
                let (r, i) = (r - dc_re * b, i - dc_im * b);
                (r * r + i * i).sqrt()
            })
            .collect()
    }
}

/// Real rows convolved with a complex kernel (borders replicated).
#[allow(clippy::too_many_arguments)]
fn convolve_rows(
    data: &[f32],
    width: usize,
    radius: usize,
    k_re: &[f32],
    k_im: &[f32],
    padded: &mut Vec<f32>,
    out_re: &mut [f32],
    out_im: &mut [f32],
) {
    if width == 0 {
        return;
    }
    for (y, row) in data.chunks_exact(width).enumerate() {
        padded.clear();
        padded.extend(std::iter::repeat_n(row[0], radius));
        padded.extend_from_slice(row);
        padded.extend(std::iter::repeat_n(row[width - 1], radius));
        let re = &mut out_re[y * width..(y + 1) * width];
        let im = &mut out_im[y * width..(y + 1) * width];
        re.iter_mut().for_each(|v| *v = 0.0);
        im.iter_mut().for_each(|v| *v = 0.0);
        for (t, (&kr, &ki)) in k_re.iter().zip(k_im).enumerate() {
            let src = &padded[t..t + width];
            for ((r, i), &s) in re.iter_mut().zip(im.iter_mut()).zip(src) {
                *r += kr * s;
                *i += ki * s;
            }
        }
    }
}

/// Complex image convolved along columns with a complex kernel (borders replicated).
fn convolve_columns(
    (in_re, in_im): (&[f32], &[f32]),
    width: usize,
    height: usize,
    radius: usize,
    (k_re, k_im): (&[f32], &[f32]),
    (out_re, out_im): (&mut [f32], &mut [f32]),
) {
    for y in 0..height {
        let re = &mut out_re[y * width..(y + 1) * width];
        let im = &mut out_im[y * width..(y + 1) * width];
        re.iter_mut().for_each(|v| *v = 0.0);
        im.iter_mut().for_each(|v| *v = 0.0);
        for (t, (&kr, &ki)) in k_re.iter().zip(k_im).enumerate() {
            let src_y = (y + t).saturating_sub(radius).min(height - 1);
            let a_re = &in_re[src_y * width..(src_y + 1) * width];
            let a_im = &in_im[src_y * width..(src_y + 1) * width];
            for (((r, i), &ar), &ai) in re.iter_mut().zip(im.iter_mut()).zip(a_re).zip(a_im) {
                *r += ar * kr - ai * ki;
                *i += ar * ki + ai * kr;
            }
        }
    }
}

/// Means of `values` (width x height) over a grid of cells; cells with no pixels are 0.
fn grid_means(values: &[f32], width: u32, height: u32, grid: (u32, u32)) -> Vec<f32> {
    let (width, height) = (width as usize, height as usize);
    let (gx, gy) = (grid.0 as usize, grid.1 as usize);
    let mut sums = vec![0.0f32; gx * gy];
    let mut counts = vec![0u32; gx * gy];
    if width == 0 || height == 0 {
        return sums;
    }
    for y in 0..height {
        let cell_row = y * gy / height * gx;
        for x in 0..width {
            let cell = cell_row + x * gx / width;
            sums[cell] += values[y * width + x];
            counts[cell] += 1;
        }
    }
    sums.iter()
        .zip(&counts)
        .map(|(&s, &c)| if c > 0 { s / c as f32 } else { 0.0 })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(width: u32, height: u32, f: impl FnMut(u32, u32) -> f32) -> Frame {
        Frame::gray_from_fn(width, height, f)
    }

    /// Per (scale, orientation) mean energy over all cells.
    fn energies(descriptor: &[f32], cfg: &GistConfig) -> Vec<Vec<f32>> {
        let cells = (cfg.grid.0 * cfg.grid.1) as usize;
        descriptor
            .chunks_exact(cells * cfg.orientations as usize)
            .map(|scale| {
                scale
                    .chunks_exact(cells)
                    .map(|c| c.iter().sum::<f32>() / cells as f32)
                    .collect()
            })
            .collect()
    }

    #[test]
    fn default_length_is_384() {
        assert_eq!(GistConfig::default().len(), 384);
        let frame = image(100, 50, |x, y| ((x * y) % 7) as f32 / 7.0);
        assert_eq!(gist(&frame, &GistConfig::default()).len(), 384);
    }

    #[test]
    fn uniform_image_has_zero_energy() {
        let descriptor = gist(&image(64, 64, |_, _| 0.8), &GistConfig::default());
        assert!(descriptor.iter().all(|&v| v.abs() < 1e-5), "{descriptor:?}");
    }

    #[test]
    fn vertical_stripes_excite_the_zero_degree_filter_most() {
        let cfg = GistConfig::default();
        let stripes = image(64, 64, |x, _| {
            0.5 + 0.5 * (2.0 * std::f32::consts::PI * x as f32 / cfg.wavelength).cos()
        });
        let e = energies(&gist(&stripes, &cfg), &cfg);
        let finest = &e[0];
        let best = finest
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .map(|(i, _)| i);
        assert_eq!(best, Some(0), "{finest:?}");
        // The orthogonal (90 degree, index 4) filter sees the stripes' DC-free part only weakly.
        assert!(finest[0] > 10.0 * finest[4], "{finest:?}");
    }

    #[test]
    fn horizontal_stripes_excite_the_90_degree_filter_most() {
        let cfg = GistConfig::default();
        let stripes = image(64, 64, |_, y| if (y / 2) % 2 == 0 { 0.0 } else { 1.0 });
        let e = energies(&gist(&stripes, &cfg), &cfg);
        let finest = &e[0];
        let half = cfg.orientations as usize / 2;
        assert!(finest.iter().all(|&v| v <= finest[half]), "{finest:?}");
        assert!(finest[half] > 10.0 * finest[0], "{finest:?}");
    }

    #[test]
    fn brightness_offset_does_not_change_energies() {
        let cfg = GistConfig::default();
        let base = |x: u32, y: u32| ((x * 3 + y * 5) % 13) as f32 / 40.0;
        let a = gist(&image(64, 64, base), &cfg);
        let b = gist(&image(64, 64, |x, y| base(x, y) + 0.3), &cfg);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-4, "{x} vs {y}");
        }
    }

    #[test]
    fn random_image_is_finite_and_deterministic() {
        let mut state = 99u64;
        let frame = image(80, 60, |_, _| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state % 1000) as f32 / 999.0
        });
        let cfg = GistConfig::default();
        let a = gist(&frame, &cfg);
        assert!(a.iter().all(|v| v.is_finite() && *v >= 0.0));
        assert_eq!(a, gist(&frame, &cfg));
    }
}
