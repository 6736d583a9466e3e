//! Settings of a small test server: loopback port 0, a temp data directory, 2-frame scenes, small
//! bodies and a short debounce, so tests are fast and failures show up as limits, not as timeouts.

use std::path::Path;

use placerec::api::settings::Settings;

pub fn test_settings(dir: &Path) -> Settings {
    let mut s = Settings::default();
    s.listen = "127.0.0.1:0".parse().unwrap_or(s.listen);
    s.data_dir = dir.to_path_buf();
    s.frames_per_scene = 2;
    s.limits.frames_per_upload = 2;
    s.limits.frames_per_query = 2;
    s.limits.body_bytes = 2 * 1024 * 1024;
    s.limits.json_bytes = 64 * 1024;
    s.limits.max_pixels = 1_000_000;
    s.limits.request_timeout_ms = 5_000;
    s.jobs.debounce_ms = 100;
    s
}
