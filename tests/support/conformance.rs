//! Checks responses against the OpenAPI document the server serves: the status is one the operation
//! documents, the media type is one it lists for that status, and a JSON body validates against the
//! listed schema (with `$ref`s resolved in the document's `components`). Routes the document does not
//! have (the 404 and 405 fallbacks) must answer with a `Problem`.
//!
//! The integration suite sends every request through [`SendChecked::send_checked`], so each response
//! of the suite, error bodies included, is checked.

use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, OnceLock};

use reqwest::header::{HeaderMap, CONTENT_TYPE};
use reqwest::StatusCode;
use serde_json::Value;

type AnyError = Box<dyn std::error::Error + Send + Sync>;

/// The served document and the validators compiled from it so far.
pub struct Conformance {
    doc: Value,
    validators: Mutex<HashMap<String, std::sync::Arc<jsonschema::Validator>>>,
    checked: AtomicUsize,
}

static SERVED: OnceLock<Conformance> = OnceLock::new();

/// Fetches `/openapi.json` from a running server the first time (the first checked request does it
/// too); later servers of the same binary serve the same document (a test elsewhere checks it against
/// `openapi/openapi.json`).
pub async fn install(http: &reqwest::Client, base: &str) -> Result<(), AnyError> {
    if SERVED.get().is_some() {
        return Ok(());
    }
    let text = http
        .get(format!("{base}/openapi.json"))
        .send()
        .await?
        .text()
        .await?;
    let doc: Value = serde_json::from_str(&text)?;
    let _ = SERVED.set(Conformance {
        doc,
        validators: Mutex::new(HashMap::new()),
        checked: AtomicUsize::new(0),
    });
    Ok(())
}

/// How many responses were checked in this test binary.
pub fn checked() -> usize {
    SERVED.get().map_or(0, |c| c.checked.load(Ordering::SeqCst))
}

/// A response read to the end and checked.
pub struct Reply {
    status: StatusCode,
    headers: HeaderMap,
    body: bytes::Bytes,
}

impl Reply {
    pub fn status(&self) -> StatusCode {
        self.status
    }

    pub fn headers(&self) -> &HeaderMap {
        &self.headers
    }

    pub async fn text(self) -> Result<String, AnyError> {
        Ok(String::from_utf8(self.body.to_vec())?)
    }

    pub fn bytes(&self) -> &[u8] {
        &self.body
    }

    pub async fn json<T: serde::de::DeserializeOwned>(self) -> Result<T, AnyError> {
        Ok(serde_json::from_slice(&self.body)?)
    }
}

/// `send`, then the body is read and checked against the document.
pub trait SendChecked {
    fn send_checked(self) -> impl std::future::Future<Output = Result<Reply, AnyError>> + Send;
}

impl SendChecked for reqwest::RequestBuilder {
    async fn send_checked(self) -> Result<Reply, AnyError> {
        let (client, request) = self.build_split();
        let request = request?;
        let method = request.method().as_str().to_ascii_lowercase();
        let path = request.url().path().to_string();
        if SERVED.get().is_none() {
            // The first checked request of the binary fetches the document from the same server.
            let origin = request.url().origin().ascii_serialization();
            install(&client, &origin).await?;
        }
        let response = client.execute(request).await?;
        let status = response.status();
        let headers = response.headers().clone();
        let body = response.bytes().await?;
        let conformance = SERVED
            .get()
            .ok_or("conformance::install was not called before the first request")?;
        let content_type = headers.get(CONTENT_TYPE).and_then(|v| v.to_str().ok());
        conformance
            .check(&method, &path, status, content_type, &body)
            .map_err(|e| format!("{} {path} -> {status}: {e}", method.to_uppercase()))?;
        Ok(Reply {
            status,
            headers,
            body,
        })
    }
}

fn template_matches(template: &str, path: &str) -> bool {
    let mut t = template.split('/');
    let mut p = path.split('/');
    loop {
        match (t.next(), p.next()) {
            (None, None) => return true,
            (Some(ts), Some(ps)) if ts.starts_with('{') && ts.ends_with('}') && !ps.is_empty() => {}
            (Some(ts), Some(ps)) if ts == ps => {}
            _ => return false,
        }
    }
}

impl Conformance {
    fn validator(
        &self,
        key: &str,
        schema: &Value,
    ) -> Result<std::sync::Arc<jsonschema::Validator>, String> {
        let mut cache = self
            .validators
            .lock()
            .map_err(|_| "validator cache poisoned".to_string())?;
        if let Some(v) = cache.get(key) {
            return Ok(v.clone());
        }
        // The schema's `$ref`s point into the document, so the document's components travel with it.
        let mut root = serde_json::json!({"allOf": [schema]});
        root["components"] = self.doc["components"].clone();
        let validator =
            jsonschema::draft202012::new(&root).map_err(|e| format!("schema {key}: {e}"))?;
        let validator = std::sync::Arc::new(validator);
        cache.insert(key.to_string(), validator.clone());
        Ok(validator)
    }

    /// The documented response of an operation for `status`: exact code, then `4XX`/`5XX`, then
    /// `default`. Paths the document lacks answer with a Problem.
    fn documented(
        &self,
        method: &str,
        path: &str,
        status: StatusCode,
    ) -> Result<(String, Value), String> {
        let problem = || {
            serde_json::json!({"content": {"application/problem+json": {
                "schema": {"$ref": "#/components/schemas/Problem"}}}})
        };
        let paths = self.doc["paths"]
            .as_object()
            .ok_or("the document has no paths")?;
        let Some((template, item)) = paths.iter().find(|(t, _)| template_matches(t, path)) else {
            return Ok(("fallback".into(), problem()));
        };
        let Some(operation) = item.get(method) else {
            // 405 from the router: the method is not documented on this path.
            return Ok((format!("{template} (no {method})"), problem()));
        };
        let code = status.as_str().to_string();
        let class = format!("{}XX", &code[..1]);
        for key in [code.as_str(), class.as_str(), "default"] {
            if let Some(response) = operation["responses"].get(key) {
                return Ok((format!("{method} {template} {key}"), response.clone()));
            }
        }
        Err(format!(
            "status {status} is not documented for {method} {template}"
        ))
    }

    fn check(
        &self,
        method: &str,
        path: &str,
        status: StatusCode,
        content_type: Option<&str>,
        body: &[u8],
    ) -> Result<(), String> {
        self.checked.fetch_add(1, Ordering::SeqCst);
        let (key, response) = self.documented(method, path, status)?;
        let Some(content) = response.get("content").and_then(Value::as_object) else {
            return if body.is_empty() {
                Ok(())
            } else {
                Err(format!("{key} documents no body, got {} bytes", body.len()))
            };
        };
        let media = content_type
            .and_then(|c| c.split(';').next())
            .map(|m| m.trim().to_ascii_lowercase())
            .ok_or_else(|| format!("{key}: no content type"))?;
        let listed = content.get(&media).ok_or_else(|| {
            format!(
                "{key}: content type {media} is not one of {:?}",
                content.keys()
            )
        })?;
        let Some(schema) = listed.get("schema") else {
            return Ok(());
        };
        // Images (and other non-JSON media) are checked by their content type alone.
        if !media.ends_with("json") {
            return Ok(());
        }
        let value: Value =
            serde_json::from_slice(body).map_err(|e| format!("{key}: body is not JSON: {e}"))?;
        let validator = self.validator(&format!("{key} {media}"), schema)?;
        let errors: Vec<String> = validator
            .iter_errors(&value)
            .map(|e| format!("{} at {}", e, e.instance_path()))
            .take(5)
            .collect();
        if errors.is_empty() {
            Ok(())
        } else {
            Err(format!(
                "{key}: body does not match the schema: {errors:?}; body {value}"
            ))
        }
    }
}

#[test]
fn path_templates_match_segment_by_segment() {
    assert!(template_matches("/v1/places/{id}", "/v1/places/12"));
    assert!(!template_matches("/v1/places/{id}", "/v1/places/12/scenes"));
    assert!(!template_matches("/v1/places/{id}", "/v1/places/"));
    assert!(template_matches(
        "/v1/admin/jobs/{id}/cancel",
        "/v1/admin/jobs/3/cancel"
    ));
}

#[test]
fn a_body_off_its_schema_an_undocumented_status_and_a_wrong_media_type_are_reported() {
    let doc = serde_json::json!({
        "paths": {"/v1/things/{id}": {"get": {"responses": {
            "200": {"content": {"application/json": {"schema": {"$ref": "#/components/schemas/Thing"}}}},
            "4XX": {"content": {"application/problem+json": {"schema": {"$ref": "#/components/schemas/Problem"}}}}
        }}}},
        "components": {"schemas": {
            "Thing": {"type": "object", "required": ["payload"],
                      "properties": {"payload": {"type": "object"}}},
            "Problem": {"type": "object", "required": ["type"], "properties": {"type": {"type": "string"}}}
        }}
    });
    let c = Conformance {
        doc,
        validators: Mutex::new(HashMap::new()),
        checked: AtomicUsize::new(0),
    };
    let json = Some("application/json");
    let ok = StatusCode::OK;
    assert!(c
        .check("get", "/v1/things/1", ok, json, br#"{"payload": {}}"#)
        .is_ok());
    assert!(c
        .check("get", "/v1/things/1", ok, json, br#"{"payload": null}"#)
        .is_err());
    assert!(c
        .check(
            "get",
            "/v1/things/1",
            ok,
            Some("text/plain"),
            br#"{"payload": {}}"#
        )
        .is_err());
    let created = StatusCode::CREATED;
    assert!(c
        .check("get", "/v1/things/1", created, json, b"{}")
        .is_err());
    let problem = Some("application/problem+json");
    let missing = StatusCode::NOT_FOUND;
    assert!(c
        .check("get", "/v1/things/1", missing, problem, br#"{"type": "x"}"#)
        .is_ok());
    assert!(c
        .check("get", "/nowhere", missing, problem, br#"{"type": 3}"#)
        .is_err());
}
