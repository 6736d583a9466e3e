//! Bearer API keys. Roles are ordered query < robot < admin and a higher role includes the lower ones, so an
//! admin key may also query and upload.
//!
//! Keys are stored only as sha256 hashes. A presented key is hashed and compared with every stored hash in
//! constant time (`subtle`), with no early exit, so response time does not depend on how much of a hash
//! matched or which key it was.
//!
//! The hashes come from the store's in-memory copy ([`Store::cached_keys`](crate::store::Store::cached_keys)),
//! not from sled, so a request costs no storage read or JSON decoding. The copy is reloaded inside
//! `Store::create_key` / `Store::revoke_key` (what `POST` / `DELETE /v1/admin/keys` call) before they
//! return, so a new key works and a revoked one is refused from the moment the admin call answers. Keys
//! cannot change behind the server's back: `placerec keys create|revoke` must open the same sled
//! directory, which sled locks for one process, so they fail while the server runs. Hence an unknown key is
//! refused without re-reading the store (which would also let unknown keys make every request read sled).

use axum::extract::FromRequestParts;
use axum::http::header::AUTHORIZATION;
use axum::http::request::Parts;
use subtle::ConstantTimeEq;

use super::error::ApiError;
use super::AppState;
use crate::store::{sha256, Role};

/// The authenticated caller.
#[derive(Clone, Copy, Debug)]
pub struct Caller {
    pub key_id: u64,
    pub role: Role,
}

/// The token of an `Authorization` value whose scheme is `Bearer`. The scheme is matched without regard
/// to case (RFC 9110 §11.1), and any run of spaces may separate it from the token.
fn bearer_token(value: &str) -> Option<&str> {
    let (scheme, token) = value.trim_start().split_once(' ')?;
    let token = token.trim();
    (scheme.eq_ignore_ascii_case("bearer") && !token.is_empty()).then_some(token)
}

/// Checks the bearer key of a request against the store and the needed role.
pub fn authenticate(parts: &Parts, state: &AppState, needed: Role) -> Result<Caller, ApiError> {
    let header = parts
        .headers
        .get(AUTHORIZATION)
        .ok_or(ApiError::Unauthorized(
            "missing Authorization: Bearer <key>",
        ))?;
    let value = header
        .to_str()
        .map_err(|_| ApiError::Unauthorized("malformed Authorization header"))?;
    let key = bearer_token(value).ok_or(ApiError::Unauthorized(
        "expected Authorization: Bearer <key>",
    ))?;
    let presented = sha256(key.as_bytes());
    let keys = state.engine().store().cached_keys();
    let mut found = None;
    for (hash, record) in keys.iter() {
        if bool::from(hash.ct_eq(&presented)) {
            found = Some(record);
        }
    }
    let record = found.ok_or(ApiError::Unauthorized("unknown API key"))?;
    if record.revoked {
        return Err(ApiError::Unauthorized("this API key was revoked"));
    }
    if record.role < needed {
        return Err(ApiError::Forbidden { needed });
    }
    Ok(Caller {
        key_id: record.id,
        role: record.role,
    })
}

macro_rules! role_extractor {
    ($name:ident, $role:expr, $doc:literal) => {
        #[doc = $doc]
        pub struct $name(pub Caller);

        impl FromRequestParts<AppState> for $name {
            type Rejection = ApiError;

            async fn from_request_parts(
                parts: &mut Parts,
                state: &AppState,
            ) -> Result<Self, Self::Rejection> {
                authenticate(parts, state, $role).map($name)
            }
        }
    };
}

role_extractor!(
    QueryRole,
    Role::Query,
    "A caller with at least the query role."
);
role_extractor!(
    RobotRole,
    Role::Robot,
    "A caller with at least the robot role."
);
role_extractor!(AdminRole, Role::Admin, "A caller with the admin role.");

/// Who a key is: what a client (the console) needs to offer only what the key's role may do.
#[derive(serde::Serialize, Debug, utoipa::ToSchema)]
pub struct WhoAmI {
    pub key_id: u64,
    pub role: Role,
}

/// The presented key's id and role (any role; 401 for an unknown or revoked key).
#[utoipa::path(get, path = "/v1/whoami", tag = "auth",
    security(("bearer" = [])),
    responses((status = 200, body = WhoAmI), (status = "4XX", body = super::Problem, content_type = "application/problem+json")))]
pub async fn whoami(QueryRole(caller): QueryRole) -> axum::Json<WhoAmI> {
    axum::Json(WhoAmI {
        key_id: caller.key_id,
        role: caller.role,
    })
}

#[cfg(test)]
mod tests {
    use super::bearer_token;

    #[test]
    fn the_bearer_scheme_is_case_insensitive_and_the_token_is_not_empty() {
        for value in ["Bearer k1", "bearer k1", "BEARER k1", "bEaReR   k1 "] {
            assert_eq!(bearer_token(value), Some("k1"), "{value:?}");
        }
        for value in [
            "Basic k1",
            "Bearer",
            "Bearer   ",
            "Bearerk1",
            "",
            "Token k1",
        ] {
            assert_eq!(bearer_token(value), None, "{value:?}");
        }
    }
}
