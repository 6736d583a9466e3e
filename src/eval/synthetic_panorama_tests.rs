use super::*;
use crate::eval::synthetic::{condition_by_name, standard_conditions};

fn small() -> PanoramaConfig {
    PanoramaConfig {
        width: 144,
        height: 36,
        seed: 7,
        ..PanoramaConfig::default()
    }
}

fn summer() -> Condition {
    condition_by_name("summer").unwrap()
}

fn render(place: u64, cond: &Condition, direction: Direction, cfg: &PanoramaConfig) -> Panorama {
    render_panorama(place, cond, direction, cfg).unwrap()
}

/// Bands (and colour channels) per column of an azimuth profile.
const BANDS: usize = 12;

/// The mean colour of every column in four bands above the horizon: the azimuth profile a
/// heading estimator can correlate. Below the horizon the road looks alike ahead and behind
/// (180° apart), so the ground rows would only blur the peak.
fn column_profile(img: &RgbImage) -> Vec<[f64; BANDS]> {
    let (w, h) = img.dimensions();
    let sky_rows = h / 2;
    (0..w)
        .map(|x| {
            let mut bands = [0.0; BANDS];
            for y in 0..sky_rows {
                let p = img.get_pixel(x, y).0;
                let band = (y * 4 / sky_rows) as usize;
                for c in 0..3 {
                    bands[band * 3 + c] += p[c] as f64 * 4.0 / sky_rows as f64;
                }
            }
            bands
        })
        .collect()
}

/// Normalised correlation of `b[x]` with `a[x + shift]` (circular), band by band.
fn correlation_at(a: &[[f64; BANDS]], b: &[[f64; BANDS]], shift: usize) -> f64 {
    let n = a.len();
    let mean = |v: &[[f64; BANDS]], band: usize| v.iter().map(|c| c[band]).sum::<f64>() / n as f64;
    let (mut num, mut da, mut db) = (0.0, 0.0, 0.0);
    for band in 0..BANDS {
        let (ma, mb) = (mean(a, band), mean(b, band));
        for x in 0..n {
            let va = a[(x + shift) % n][band] - ma;
            let vb = b[x][band] - mb;
            num += va * vb;
            da += va * va;
            db += vb * vb;
        }
    }
    num / (da * db).sqrt().max(1e-9)
}

/// The best correlation within `slack` columns of `shift`: parallax between the lanes moves
/// near objects by a column or two, so the exact shift alone undersells a true match.
fn correlation_near(a: &[[f64; BANDS]], b: &[[f64; BANDS]], shift: usize, slack: usize) -> f64 {
    let n = a.len();
    (0..=2 * slack)
        .map(|k| correlation_at(a, b, (shift + n + k - slack) % n))
        .fold(f64::NEG_INFINITY, f64::max)
}

fn best_shift(a: &[[f64; BANDS]], b: &[[f64; BANDS]]) -> (usize, f64) {
    (0..a.len())
        .map(|s| (s, correlation_at(a, b, s)))
        .max_by(|x, y| x.1.total_cmp(&y.1))
        .unwrap()
}

/// The circular column shift that maps `a` onto `b` by their true yaws (module doc).
fn expected_shift(a: &PanoramaPose, b: &PanoramaPose, width: u32) -> usize {
    let shift = ((b.yaw_deg - a.yaw_deg) * width as f32 / 360.0).round() as i64;
    shift.rem_euclid(width as i64) as usize
}

fn circular_distance(a: usize, b: usize, n: usize) -> usize {
    let d = a.abs_diff(b) % n;
    d.min(n - d)
}

#[test]
fn render_is_deterministic_and_seed_dependent() {
    let cond = condition_by_name("dusk").unwrap();
    let a = render(5, &cond, Direction::Reverse, &small());
    let b = render(5, &cond, Direction::Reverse, &small());
    assert_eq!(a.image.dimensions(), (144, 36));
    assert_eq!(a.image.as_raw(), b.image.as_raw());
    assert_eq!(a.depth_mm.as_raw(), b.depth_mm.as_raw());
    assert_eq!(a.pose, b.pose);
    let other = PanoramaConfig { seed: 8, ..small() };
    assert_ne!(
        a.image.as_raw(),
        render(5, &cond, Direction::Reverse, &other).image.as_raw()
    );
}

#[test]
fn reverse_traversal_is_the_same_place_turned_by_its_yaw() {
    let cfg = small();
    let cond = summer();
    let mut off_by = Vec::new();
    for place in 0u64..30 {
        let forward = render(place, &cond, Direction::Forward, &cfg);
        let reverse = render(place, &cond, Direction::Reverse, &cfg);
        let expected = expected_shift(&forward.pose, &reverse.pose, cfg.width);
        let (f, r) = (
            column_profile(&forward.image),
            column_profile(&reverse.image),
        );
        let (found, _) = best_shift(&f, &r);
        off_by.push(circular_distance(found, expected, cfg.width as usize));
        // Another place, aligned the same way, is not a match.
        let elsewhere = render(place + 6, &cond, Direction::Forward, &cfg);
        let other = correlation_near(&column_profile(&elsewhere.image), &r, expected, 3);
        let same = correlation_near(&f, &r, expected, 3);
        assert!(
            same > other + 0.2,
            "place {place}: same {same}, other place {other}"
        );
    }
    assert!(
        off_by.iter().all(|&d| d <= 3),
        "peak off the true shift by {off_by:?} columns"
    );
}

#[test]
fn headings_follow_the_jitter_and_the_direction() {
    let cfg = small();
    let cond = summer();
    let mut yaws = Vec::new();
    for place in 0..40 {
        let forward = panorama_pose(place, &cond, Direction::Forward, &cfg);
        let reverse = panorama_pose(place, &cond, Direction::Reverse, &cfg);
        assert!(forward.yaw_deg.abs() <= 10.0, "{forward:?}");
        assert!(wrap_degrees(reverse.yaw_deg - 180.0).abs() <= 10.0);
        assert!((forward.route_position - place as f32 * PLACE_SPACING).abs() <= 0.05);
        assert_eq!(forward.lateral_offset, 0.0);
        assert_eq!(reverse.lateral_offset, REVERSE_LANE_OFFSET);
        yaws.push(forward.yaw_deg);
    }
    // The jitter spreads over its range, so a heading estimator cannot assume 0.
    assert!(yaws.iter().any(|&y| y > 5.0) && yaws.iter().any(|&y| y < -5.0));
    let still = PanoramaConfig {
        max_yaw_jitter_deg: 0.0,
        max_route_jitter: 0.0,
        ..cfg
    };
    let pose = panorama_pose(3, &cond, Direction::Reverse, &still);
    assert_eq!(pose.yaw_deg, 180.0);
    assert_eq!(pose.route_position, 3.0 * PLACE_SPACING);
}

#[test]
fn wrap_degrees_lands_in_the_half_open_circle() {
    assert_eq!(wrap_degrees(180.0), 180.0);
    assert_eq!(wrap_degrees(-180.0), 180.0);
    assert_eq!(wrap_degrees(190.0), -170.0);
    assert_eq!(wrap_degrees(-10.0), -10.0);
    assert_eq!(wrap_degrees(720.0), 0.0);
}

#[test]
fn depth_reads_nothing_in_the_sky_and_plausible_metres_on_the_ground() {
    // The full sphere, so the top rows look far above any object.
    let cfg = PanoramaConfig {
        width: 144,
        height: 72,
        ..small()
    };
    let elevations = row_elevations(&cfg);
    for cond in standard_conditions() {
        let pano = render(4, &cond, Direction::Forward, &cfg);
        let depth = &pano.depth_mm;
        for (y, &elevation) in elevations.iter().enumerate() {
            let row = (0..cfg.width).map(|x| depth.get_pixel(x, y as u32).0[0]);
            if elevation.to_degrees() > 70.0 {
                assert!(row.clone().all(|d| d == 0), "{}: row {y}", cond.name);
            }
            // Where the ground itself is within range, every pixel reads at most that far.
            let ground_m = CAMERA_HEIGHT / (-elevation).sin() * METRES_PER_UNIT;
            if elevation < 0.0 && ground_m < MAX_RANGE_M {
                for d in row {
                    let metres = d as f32 / 1000.0;
                    assert!(
                        (0.5..=MAX_RANGE_M).contains(&metres) && metres <= ground_m + 0.01,
                        "{}: row {y} reads {metres} m, ground at {ground_m} m",
                        cond.name
                    );
                }
            }
        }
    }
}

#[test]
fn only_cars_and_leafless_crowns_change_depth_between_conditions() {
    let conds = standard_conditions();
    // At one pose (no jitter), so any difference is the condition's.
    let still = PanoramaConfig {
        max_yaw_jitter_deg: 0.0,
        max_route_jitter: 0.0,
        ..small()
    };
    let a = render(6, &conds[0], Direction::Forward, &still);
    let elevations = row_elevations(&still);
    for cond in &conds[1..] {
        let b = render(6, cond, Direction::Forward, &still);
        for (x, y, pa) in a.depth_mm.enumerate_pixels() {
            let pb = b.depth_mm.get_pixel(x, y);
            let see_through = cond.foliage == Foliage::Bare && (pb.0[0] == 0 || pb.0[0] > pa.0[0]);
            if pa != pb && !see_through {
                // Leafless crowns show what is behind them; otherwise only a car can make the difference: below the horizon (cars are lower than
                // the camera) and within a car's reach of the camera (at most 1.9 units across
                // and along the road, plus half a car).
                let elevation = elevations[y as usize];
                let car = [pa.0[0], pb.0[0]].into_iter().filter(|&d| d > 0).min();
                let reach_m = 3.1 * METRES_PER_UNIT / elevation.cos();
                assert!(
                    elevation < 0.0 && car.is_some_and(|d| d as f32 / 1000.0 <= reach_m),
                    "{}: ({x}, {y}) {} vs {}",
                    cond.name,
                    pa.0[0],
                    pb.0[0]
                );
            }
        }
    }
}

#[test]
fn invalid_sizes_are_typed_errors() {
    for (width, height) in [(70, 36), (144, 7), (35, 8), (0, 0)] {
        let cfg = PanoramaConfig {
            width,
            height,
            ..small()
        };
        assert!(
            matches!(
                render_panorama(0, &summer(), Direction::Forward, &cfg),
                Err(PanoramaError::InvalidSize { width: w, height: h, .. }) if w == width && h == height
            ),
            "{width}x{height}"
        );
    }
    let sphere = PanoramaConfig {
        width: 72,
        height: 36,
        ..small()
    };
    assert!(sphere.validate().is_ok());
    assert_eq!(sphere.vertical_fov_deg(), 180.0);
    assert_eq!(PanoramaConfig::default().vertical_fov_deg(), 90.0);
}

#[test]
fn write_panorama_dataset_lays_out_the_documented_files() {
    let dir = tempfile::tempdir().unwrap();
    let conds: Vec<Condition> = ["summer", "fog"]
        .iter()
        .map(|n| condition_by_name(n).unwrap())
        .collect();
    let cfg = small();
    let count = std::sync::atomic::AtomicUsize::new(0);
    let bump = || {
        count.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    };
    let manifest =
        write_panorama_dataset(dir.path(), 3, &conds, &cfg, &Direction::BOTH, true, &bump).unwrap();
    assert_eq!(count.into_inner(), 12);
    let folders: Vec<&str> = manifest.folders.iter().map(|f| f.folder.as_str()).collect();
    assert_eq!(folders, ["summer", "fog", "summer-reverse", "fog-reverse"]);
    let root = dir.path();
    let written: PanoramaManifest =
        serde_json::from_str(&std::fs::read_to_string(root.join(MANIFEST_FILE)).unwrap()).unwrap();
    assert_eq!(written, manifest);
    assert_eq!(written.projection, "equirectangular");
    assert_eq!((written.width, written.height), (144, 36));
    assert_eq!(written.vertical_fov_deg, 90.0);
    assert_eq!(written.column_azimuth, COLUMN_AZIMUTH);

    for folder in &manifest.folders {
        let path = root.join(&folder.folder);
        let mut names: Vec<String> = std::fs::read_dir(&path)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(
            names,
            [
                "depth",
                "frame-00000.png",
                "frame-00001.png",
                "frame-00002.png",
                "headings.json"
            ]
        );
        let headings = read_headings(&path).unwrap();
        assert_eq!(headings.direction, folder.direction);
        assert_eq!(headings.frames.len(), 3);
        let cond = condition_by_name(&folder.condition).unwrap();
        for place in 0..3 {
            let name = frame_file_name(place);
            let truth = render(place, &cond, folder.direction, &cfg);
            assert_eq!(headings.frames[&name], truth.pose);
            let img = image::open(path.join(&name)).unwrap().to_rgb8();
            assert_eq!(img.as_raw(), truth.image.as_raw());
            let depth = image::open(path.join(DEPTH_DIR).join(&name)).unwrap();
            let depth = depth.as_luma16().expect("a 16-bit gray depth PNG");
            assert_eq!(depth.as_raw(), truth.depth_mm.as_raw());
        }
    }
    // The folders read as an ordinary folder dataset: depth/ is not a frame.
    let dataset = crate::eval::dataset::FolderDataset::open(root).unwrap();
    assert_eq!(dataset.conditions.len(), 4);
    assert!(dataset.conditions.iter().all(|c| c.files.len() == 3));
}

#[test]
fn without_depth_or_reverse_only_the_forward_frames_are_written() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = write_panorama_dataset(
        dir.path(),
        2,
        &[summer()],
        &small(),
        &[Direction::Forward],
        false,
        &|| {},
    )
    .unwrap();
    assert!(manifest.depth.is_none());
    assert!(dir.path().join("summer").join(HEADINGS_FILE).is_file());
    assert!(!dir.path().join("summer").join(DEPTH_DIR).exists());
    assert!(!dir.path().join("summer-reverse").exists());
    let twice = write_panorama_dataset(
        dir.path(),
        2,
        &[summer(), summer()],
        &small(),
        &[Direction::Forward],
        false,
        &|| {},
    );
    assert!(matches!(twice, Err(PanoramaError::Invalid(_))));
}
