//! Decode, descriptor and geometric verification speed.
//!
//! Run: `cargo bench --bench descriptors -- --warm-up-time 1 --measurement-time 3`
//!
//! Two clocks: the usual wall-clock group, and a `cpu_*` group for the headline figures measured in this
//! thread's CPU time (clock_gettime's per-thread clock), which stays meaningful on a shared, loaded machine
//! where wall-clock figures swing with everyone else's builds.
//!
//! The 640x480 test image is procedural (smooth shading, edges, texture and noise, so the JPEG has realistic
//! entropy) and JPEG-encoded at quality 90 in the bench itself; no data files are needed.

use std::hint::black_box;

use criterion::measurement::{Measurement, ValueFormatter};
use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use image::codecs::jpeg::JpegEncoder;
use image::{ImageEncoder, RgbImage};
use placerec::features::{
    self, decode_gray, decode_gray_at, decode_image, describe_frame, DecodeLimits,
    DescriptorConfig, DescriptorKind, Frame, HogConfig,
};

fn procedural_rgb(width: u32, height: u32) -> RgbImage {
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut noise = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state % 17) as f32 - 8.0
    };
    RgbImage::from_fn(width, height, |x, y| {
        let (fx, fy) = (x as f32 / width as f32, y as f32 / height as f32);
        let sky = 200.0 - 120.0 * fy;
        let texture = 30.0 * ((x as f32 * 0.31).sin() * (y as f32 * 0.17).cos());
        let building = if (x / 80) % 2 == 0 && fy > 0.35 {
            -60.0
        } else {
            0.0
        };
        let windows = if fy > 0.45 && (x % 23 < 9) && (y % 31 < 12) {
            50.0
        } else {
            0.0
        };
        let base = sky + texture + building + windows + noise();
        let r = (base + 20.0 * fx).clamp(0.0, 255.0) as u8;
        let g = (base - 10.0 * fy).clamp(0.0, 255.0) as u8;
        let b = (base + 30.0 * (1.0 - fy)).clamp(0.0, 255.0) as u8;
        image::Rgb([r, g, b])
    })
}

fn jpeg_bytes(img: &RgbImage) -> Vec<u8> {
    let mut bytes = Vec::new();
    JpegEncoder::new_with_quality(&mut bytes, 90)
        .write_image(
            img.as_raw(),
            img.width(),
            img.height(),
            image::ExtendedColorType::Rgb8,
        )
        .expect("encode bench JPEG");
    bytes
}

fn bench_decode(c: &mut Criterion) {
    let img = procedural_rgb(640, 480);
    let jpeg = jpeg_bytes(&img);
    let limits = DecodeLimits::default();
    println!("bench JPEG 640x480 q90: {} bytes", jpeg.len());
    c.bench_function("decode_jpeg_640x480_to_frame", |b| {
        b.iter(|| decode_image(black_box(&jpeg), &limits).expect("decode"))
    });
    c.bench_function("decode_jpeg_640x480_image_crate_only", |b| {
        b.iter(|| image::load_from_memory(black_box(&jpeg)).expect("decode"))
    });
}

fn bench_hog(c: &mut Criterion) {
    let frame = Frame::from_rgb8(&procedural_rgb(640, 480));
    let gray = frame.to_gray();
    let native = HogConfig {
        working_size: None,
        ..HogConfig::default()
    };
    c.bench_function("hog_native_640x480_gray", |b| {
        b.iter(|| features::hog::hog_gray(black_box(&gray), &native))
    });
    let gray_320 = gray.resize(320, 240);
    c.bench_function("hog_native_320x240_gray", |b| {
        b.iter(|| features::hog::hog_gray(black_box(&gray_320), &native))
    });
    c.bench_function("hog_native_640x480_from_rgb", |b| {
        b.iter(|| features::hog(black_box(&frame), &native))
    });
}

fn bench_descriptors(c: &mut Criterion) {
    let frame_640 = Frame::from_rgb8(&procedural_rgb(640, 480));
    let frame_160 = frame_640.resize(160, 120);
    let cfg = DescriptorConfig::with_kinds(&DescriptorKind::ALL);
    for (name, frame) in [("160x120", &frame_160), ("640x480", &frame_640)] {
        for kind in DescriptorKind::ALL {
            let single = DescriptorConfig {
                kinds: vec![kind],
                ..cfg.clone()
            };
            c.bench_function(&format!("describe_{kind}_default_from_{name}_rgb"), |b| {
                b.iter(|| describe_frame(black_box(frame), &single))
            });
        }
        c.bench_function(&format!("describe_all_kinds_from_{name}_rgb"), |b| {
            b.iter(|| describe_frame(black_box(frame), &cfg))
        });
    }
    c.bench_function("resize_640x480_rgb_to_64x32", |b| {
        b.iter(|| black_box(&frame_640).resize(64, 32))
    });
    c.bench_function("to_gray_640x480", |b| {
        b.iter(|| black_box(&frame_640).to_gray())
    });
}

/// CPU time consumed by the calling thread, in nanoseconds.
struct ThreadCpuTime;

fn thread_cpu_ns() -> u64 {
    let mut now = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec through a pointer to a live, writable one.
    let status = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut now) };
    assert_eq!(
        status, 0,
        "clock_gettime(CLOCK_THREAD_CPUTIME_ID) is needed for the cpu_* benches"
    );
    now.tv_sec as u64 * 1_000_000_000 + now.tv_nsec as u64
}

impl Measurement for ThreadCpuTime {
    type Intermediate = u64;
    type Value = u64;
    fn start(&self) -> u64 {
        thread_cpu_ns()
    }
    fn end(&self, start: u64) -> u64 {
        thread_cpu_ns().saturating_sub(start)
    }
    fn add(&self, a: &u64, b: &u64) -> u64 {
        a + b
    }
    fn zero(&self) -> u64 {
        0
    }
    fn to_f64(&self, value: &u64) -> f64 {
        *value as f64
    }
    fn formatter(&self) -> &dyn ValueFormatter {
        &CpuNanos
    }
}

struct CpuNanos;

impl ValueFormatter for CpuNanos {
    fn scale_values(&self, typical: f64, values: &mut [f64]) -> &'static str {
        let (factor, unit) = if typical < 1e3 {
            (1.0, "ns cpu")
        } else if typical < 1e6 {
            (1e-3, "µs cpu")
        } else {
            (1e-6, "ms cpu")
        };
        values.iter_mut().for_each(|v| *v *= factor);
        unit
    }
    fn scale_throughputs(
        &self,
        _typical: f64,
        _t: &Throughput,
        values: &mut [f64],
    ) -> &'static str {
        values.iter_mut().for_each(|v| *v = 1e9 / *v);
        "iter/s cpu"
    }
    fn scale_for_machines(&self, _values: &mut [f64]) -> &'static str {
        "ns"
    }
}

fn bench_cpu_time(c: &mut Criterion<ThreadCpuTime>) {
    let img = procedural_rgb(640, 480);
    let jpeg = jpeg_bytes(&img);
    let limits = DecodeLimits::default();
    c.bench_function("cpu_decode_jpeg_640x480_to_frame", |b| {
        b.iter(|| decode_image(black_box(&jpeg), &limits).expect("decode"))
    });
    // What a gray-only query pays: the luma plane alone, straight to the gray working frame.
    c.bench_function("cpu_decode_jpeg_640x480_to_gray", |b| {
        b.iter(|| decode_gray(black_box(&jpeg), &limits).expect("decode"))
    });
    // The decoder gray queries used before (zune-jpeg, pure Rust): its full-size luma plane alone.
    c.bench_function("cpu_decode_jpeg_640x480_zune_luma_plane_only", |b| {
        b.iter(|| {
            let options = zune_jpeg::zune_core::options::DecoderOptions::default()
                .jpeg_set_out_colorspace(zune_jpeg::zune_core::colorspace::ColorSpace::Luma);
            zune_jpeg::JpegDecoder::new_with_options(
                zune_jpeg::zune_core::bytestream::ZCursor::new(black_box(&jpeg)),
                options,
            )
            .decode()
            .expect("decode")
        })
    });
    // The decoder's own share of a query: libjpeg-turbo's luma plane at the DCT scale a 128x64
    // working frame takes from 640x480 (2/8, 160x120), no frame built from it.
    c.bench_function(
        "cpu_decode_jpeg_640x480_luma_plane_at_quarter_scale_only",
        |b| {
            b.iter(|| {
                let mut decompress =
                    mozjpeg::Decompress::new_mem(black_box(&jpeg)).expect("header");
                decompress.scale(2);
                let mut started = decompress.grayscale().expect("start");
                let plane: Vec<u8> = started.read_scanlines().expect("decode");
                started.finish().expect("finish");
                plane
            })
        },
    );
    // What the default query pays: luma resampled straight to HOG's 128x64 working frame.
    let working = DescriptorConfig::default().shared_gray_size();
    c.bench_function("cpu_decode_jpeg_640x480_to_working_gray", |b| {
        b.iter(|| decode_gray_at(black_box(&jpeg), &limits, working).expect("decode"))
    });
    // A default query's whole CPU cost from bytes to descriptor, both ways.
    let service = DescriptorConfig::default();
    c.bench_function("cpu_query_jpeg_640x480_colour_decode_then_describe", |b| {
        b.iter(|| {
            describe_frame(
                &decode_image(black_box(&jpeg), &limits).expect("decode"),
                &service,
            )
        })
    });
    c.bench_function("cpu_query_jpeg_640x480_working_gray_then_describe", |b| {
        b.iter(|| {
            describe_frame(
                &decode_gray_at(black_box(&jpeg), &limits, working).expect("decode"),
                &service,
            )
        })
    });
    c.bench_function("cpu_decode_jpeg_640x480_to_frame_then_gray", |b| {
        b.iter(|| {
            decode_image(black_box(&jpeg), &limits)
                .expect("decode")
                .to_gray()
        })
    });
    let gray = Frame::from_rgb8(&img).to_gray();
    let native = HogConfig {
        working_size: None,
        ..HogConfig::default()
    };
    c.bench_function("cpu_hog_native_640x480_gray", |b| {
        b.iter(|| features::hog::hog_gray(black_box(&gray), &native))
    });
    let gray_320 = gray.resize(320, 240);
    c.bench_function("cpu_hog_native_320x240_gray", |b| {
        b.iter(|| features::hog::hog_gray(black_box(&gray_320), &native))
    });
    let frame_160 = Frame::from_rgb8(&img).resize(160, 120);
    let all = DescriptorConfig::with_kinds(&DescriptorKind::ALL);
    c.bench_function("cpu_describe_all_kinds_from_160x120_rgb", |b| {
        b.iter(|| describe_frame(black_box(&frame_160), &all))
    });
}

/// The stored features of `frame` seen under mild homographies, one per step `i` of `steps`
/// (step 0 is the frame itself): templates that all verify against it.
fn warped_views(
    frame: &image::GrayImage,
    steps: impl Iterator<Item = i32>,
    features: &placerec::geometry::FeatureConfig,
) -> Vec<placerec::geometry::LocalFeatures> {
    use imageproc::geometric_transformations::{warp, Interpolation, Projection};
    steps
        .map(|i| {
            let t = i as f32;
            let h = [
                1.0 - 0.02 * t,
                0.01 * t,
                6.0 * t, //
                -0.01 * t,
                1.0 + 0.01 * t,
                -4.0 * t, //
                0.00002 * t,
                0.0,
                1.0,
            ];
            let projection = Projection::from_matrix(h).expect("invertible");
            let view = warp(
                frame,
                &projection,
                Interpolation::Bilinear,
                image::Luma([0]),
            );
            placerec::geometry::detect(&view, features).expect("features")
        })
        .collect()
}

/// Geometric verification as a query would pay it (issue 14): local features of the 640x480 gray
/// query, then matching and RANSAC against a shortlist of 5 templates whose features are stored.
/// The templates are the query under 5 mild homographies, so every one verifies (the costly case:
/// an unrelated template is rejected after fewer rounds).
fn bench_cpu_verify(c: &mut Criterion<ThreadCpuTime>) {
    use placerec::geometry::{detect, verify, FeatureConfig, MatchConfig, RansacConfig};
    let gray = image::DynamicImage::ImageRgb8(procedural_rgb(640, 480)).to_luma8();
    let features = FeatureConfig::default();
    let templates = warped_views(&gray, 0..5, &features);
    let (matching, ransac) = (MatchConfig::default(), RansacConfig::default());
    let stored: usize = templates.iter().map(|t| t.to_bytes().len()).sum();
    eprintln!(
        "stored local features: {} bytes per template frame on average ({} keypoints at most)",
        stored / templates.len(),
        features.max_keypoints
    );
    let query = detect(&gray, &features).expect("features");
    let verified = templates
        .iter()
        .filter(|t| matches!(verify(t, &query, &matching, &ransac), Ok(Some(_))))
        .count();
    assert_eq!(verified, templates.len(), "every warped view should verify");
    c.bench_function("cpu_match_local_features_query_against_1_template", |b| {
        b.iter(|| placerec::geometry::match_features(black_box(&query), &templates[1], &matching))
    });
    c.bench_function("cpu_detect_local_features_640x480_gray", |b| {
        b.iter(|| detect(black_box(&gray), &features).expect("features"))
    });
    c.bench_function("cpu_verify_640x480_query_against_5_templates", |b| {
        b.iter(|| {
            let query = detect(black_box(&gray), &features).expect("features");
            templates
                .iter()
                .filter(|t| {
                    verify(t, &query, &matching, &ransac)
                        .expect("valid")
                        .is_some()
                })
                .count()
        })
    });
    // The whole query with `matching.verify` on, from JPEG bytes: the kept middle frame decoded at
    // its own size, the descriptor, the frame's features and the 5 verifications. Against
    // `cpu_query_jpeg_640x480_working_gray_then_describe` (the same query with verification off)
    // in the same run, the difference is what verification adds.
    let jpeg = jpeg_bytes(&procedural_rgb(640, 480));
    let limits = DecodeLimits::default();
    let service = DescriptorConfig::default();
    // The stored templates are views of the decoded query, as the service would hold them.
    let gray = decode_gray(&jpeg, &limits).expect("decode").to_gray8();
    let templates = warped_views(&gray, 1..=5, &features);
    let verify_query = |frame: Frame| {
        let descriptor = describe_frame(&frame, &service);
        let query = detect(&frame.to_gray8(), &features).expect("features");
        let verified = templates
            .iter()
            .filter(|t| {
                verify(t, &query, &matching, &ransac)
                    .expect("valid")
                    .is_some()
            })
            .count();
        (descriptor, verified)
    };
    // What the service pays (a gray-only descriptor): the luma plane at the frame's own size.
    c.bench_function(
        "cpu_query_jpeg_640x480_verify_on_against_5_templates",
        |b| b.iter(|| verify_query(decode_gray(black_box(&jpeg), &limits).expect("decode"))),
    );
    // The same with the frame decoded in colour, as a colour descriptor or a second stage needs.
    c.bench_function(
        "cpu_query_jpeg_640x480_verify_on_colour_decode_against_5_templates",
        |b| b.iter(|| verify_query(decode_image(black_box(&jpeg), &limits).expect("decode"))),
    );
}

criterion_group!(benches, bench_decode, bench_hog, bench_descriptors);
criterion_group! {
    name = cpu_benches;
    config = Criterion::default().with_measurement(ThreadCpuTime);
    targets = bench_cpu_time, bench_cpu_verify
}
criterion_main!(benches, cpu_benches);
