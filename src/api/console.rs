//! The web console: a static page and its script and style, compiled into the binary so that
//! `placerec serve` needs no frontend build and no network beyond itself. The page signs in
//! with an API key and talks to the same `/v1` routes as any client; nothing here bypasses a
//! role check.
//!
//! The assets are plain files in `src/api/console/` (no bundler): edit them and rebuild.

use std::sync::OnceLock;

use axum::http::header::{CACHE_CONTROL, CONTENT_SECURITY_POLICY, CONTENT_TYPE, ETAG};
use axum::http::{HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};

use super::frames::if_none_match;
use super::{ApiError, ApiPath};

/// The page's own origin only: no inline script or style, no CDN; images also from the
/// object URLs the script makes of fetched frames, video from the camera.
const CONTENT_POLICY: &str = "default-src 'self'; img-src 'self' blob: data:; \
     media-src 'self' blob: mediastream:; style-src 'self'; script-src 'self'; \
     connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'";

struct Asset {
    name: &'static str,
    content_type: &'static str,
    body: &'static [u8],
}

const ASSETS: &[Asset] = &[
    Asset {
        name: "index.html",
        content_type: "text/html; charset=utf-8",
        body: include_bytes!("console/index.html"),
    },
    Asset {
        name: "console.js",
        content_type: "text/javascript; charset=utf-8",
        body: include_bytes!("console/console.js"),
    },
    Asset {
        name: "console.css",
        content_type: "text/css; charset=utf-8",
        body: include_bytes!("console/console.css"),
    },
];

/// Strong ETags of the assets (a hash of each body), computed once.
fn etags() -> &'static [String] {
    static ETAGS: OnceLock<Vec<String>> = OnceLock::new();
    ETAGS.get_or_init(|| {
        ASSETS
            .iter()
            .map(|a| format!("\"{}\"", hex::encode(&crate::store::sha256(a.body)[..12])))
            .collect()
    })
}

fn serve(name: &str, headers: &HeaderMap) -> Result<Response, ApiError> {
    let index = ASSETS
        .iter()
        .position(|a| a.name == name)
        .ok_or_else(|| ApiError::NoRoute(format!("/console/{name}")))?;
    let asset = &ASSETS[index];
    let etag = &etags()[index];
    let etag_value = HeaderValue::from_str(etag).map_err(|e| ApiError::Internal(e.to_string()))?;
    // Revalidate every time: an upgraded server must not run yesterday's script.
    let common = [
        (ETAG, etag_value),
        (CACHE_CONTROL, HeaderValue::from_static("no-cache")),
        (
            CONTENT_SECURITY_POLICY,
            HeaderValue::from_static(CONTENT_POLICY),
        ),
        (
            axum::http::header::X_CONTENT_TYPE_OPTIONS,
            HeaderValue::from_static("nosniff"),
        ),
    ];
    if if_none_match(headers, etag) {
        return Ok((StatusCode::NOT_MODIFIED, common).into_response());
    }
    Ok((
        [(CONTENT_TYPE, HeaderValue::from_static(asset.content_type))],
        common,
        asset.body,
    )
        .into_response())
}

/// `GET /`: the console page.
pub async fn index(headers: HeaderMap) -> Result<Response, ApiError> {
    serve("index.html", &headers)
}

/// `GET /console/{file}`: the console's script and style.
pub async fn asset(
    ApiPath(file): ApiPath<String>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    serve(&file, &headers)
}
