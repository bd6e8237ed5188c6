//! API keys of the caller's organisation: made with a name, a scope and an optional expiry,
//! listed, revoked. Only an `admin` key may manage keys (`lidarmill token create` makes the
//! first one). The key text is answered once, when it is made; only its SHA-256 is kept.

use super::error::{ApiError, Json, Path};
use super::lists::{CURSOR_DOC, LIMIT_DOC, List, QueryParams};
use super::time::{format_ms, format_opt, parse_ms};
use super::{AppState, Auth, CallerKey, St};
use crate::store::{ApiKey, Scope, now_ms};
use axum::Extension;
use axum::Router;
use axum::http::StatusCode;
use axum::routing::{get, post};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/v1/keys", post(create_key).get(list_keys))
        .route("/v1/keys/{id}", get(get_key))
        .route("/v1/keys/{id}/revoke", post(revoke_key))
}

/// What a key may do.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, ToSchema, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum KeyScope {
    /// Read everything of the organisation, change nothing.
    Read,
    /// Read and change sensors, flights, files and jobs.
    Write,
    /// Everything, and manage keys.
    Admin,
}

impl From<KeyScope> for Scope {
    fn from(s: KeyScope) -> Scope {
        match s {
            KeyScope::Read => Scope::Read,
            KeyScope::Write => Scope::Write,
            KeyScope::Admin => Scope::Admin,
        }
    }
}

impl From<Scope> for KeyScope {
    fn from(s: Scope) -> KeyScope {
        match s {
            Scope::Read => KeyScope::Read,
            Scope::Write => KeyScope::Write,
            Scope::Admin => KeyScope::Admin,
        }
    }
}

#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewKeyRequest {
    /// What the key is for (`wallboard`, `flight planning`), 1 to 200 characters.
    #[schema(min_length = 1, max_length = 200, pattern = r"\S")]
    pub name: String,
    pub scope: KeyScope,
    /// When it stops working (RFC 3339, in the future); none: never.
    #[schema(format = DateTime)]
    pub expires_at: Option<String>,
}

#[derive(Serialize, ToSchema)]
pub struct KeyView {
    pub id: String,
    pub name: String,
    pub scope: KeyScope,
    /// The key's first characters, to tell keys apart.
    pub prefix: String,
    #[schema(format = DateTime)]
    pub created_at: String,
    #[schema(format = DateTime)]
    pub expires_at: Option<String>,
    #[schema(format = DateTime)]
    pub revoked_at: Option<String>,
    /// Not revoked and not expired.
    pub active: bool,
}

#[derive(Serialize, ToSchema)]
pub struct NewKeyView {
    #[serde(flatten)]
    pub view: KeyView,
    /// The key: `Authorization: Bearer KEY`. Shown this once; it cannot be read again.
    pub key: String,
}

fn key_view(k: &ApiKey) -> KeyView {
    KeyView {
        id: k.id.clone(),
        name: k.name.clone(),
        scope: k.scope.into(),
        prefix: k.prefix.clone(),
        created_at: format_ms(k.created_at),
        expires_at: format_opt(k.expires_at),
        revoked_at: format_opt(k.revoked_at),
        active: k.is_live(now_ms()),
    }
}

#[utoipa::path(post, path = "/v1/keys", tag = "keys", request_body = NewKeyRequest,
    responses((status = 201, description = "the key, shown this once", body = NewKeyView)))]
pub async fn create_key(
    state: St,
    Auth(org): Auth,
    Json(body): Json<NewKeyRequest>,
) -> Result<super::own::Created<NewKeyView>, ApiError> {
    let name = super::own::check_display_name("name", &body.name, 200)?;
    let expires_at = match &body.expires_at {
        None => None,
        Some(t) => {
            let ms =
                parse_ms(t).map_err(|e| ApiError::Unprocessable(format!("expires_at: {e}")))?;
            if ms <= now_ms() {
                return Err(ApiError::Unprocessable(format!(
                    "expires_at: {t} is not in the future"
                )));
            }
            Some(ms)
        }
    };
    let made = state
        .store
        .create_api_key(&org.id, name, body.scope.into(), expires_at)
        .await?;
    tracing::info!(target: "lidarmill::keys", org = %org.id, key = %made.key.id,
        scope = made.key.scope.as_str(), "API key made");
    Ok(super::own::created(
        StatusCode::CREATED,
        format!("/v1/keys/{}", made.key.id),
        NewKeyView {
            view: key_view(&made.key),
            key: made.secret,
        },
    ))
}

#[utoipa::path(get, path = "/v1/keys", tag = "keys",
    params(("limit" = Option<i64>, Query, minimum = 1, maximum = 1000, description = LIMIT_DOC),
           ("cursor" = Option<String>, Query, description = CURSOR_DOC)),
    responses((status = 200, description = "the organisation's keys, oldest first, revoked ones too", body = List<KeyView>)))]
pub async fn list_keys(
    state: St,
    Auth(org): Auth,
    q: QueryParams,
) -> Result<Json<List<KeyView>>, ApiError> {
    q.only(&["limit", "cursor"])?;
    let page = q.page("created_at", false)?;
    let keys = state.store.list_api_keys(&org.id, &page).await?;
    Ok(Json(q.list("created_at", keys, key_view)))
}

#[utoipa::path(get, path = "/v1/keys/{id}", tag = "keys", params(("id" = String, Path)),
    responses((status = 200, body = KeyView)))]
pub async fn get_key(
    state: St,
    Auth(org): Auth,
    Path(id): Path<String>,
) -> Result<Json<KeyView>, ApiError> {
    let key = state
        .store
        .api_key(&org.id, &id)
        .await?
        .ok_or_else(|| ApiError::not_found("key", &id))?;
    Ok(Json(key_view(&key)))
}

#[utoipa::path(post, path = "/v1/keys/{id}/revoke", tag = "keys", params(("id" = String, Path)),
    responses((status = 200, description = "revoked (or revoked before): the key fails from its next request on; it stays listed, with `revoked_at`", body = KeyView),
              (status = 409, description = "the key of this request: a key is revoked with another admin key (or made anew with `lidarmill token create`), so that no one locks themselves out by mistake", body = super::error::Problem)))]
pub async fn revoke_key(
    state: St,
    Auth(org): Auth,
    Extension(CallerKey(caller)): Extension<CallerKey>,
    Path(id): Path<String>,
) -> Result<Json<KeyView>, ApiError> {
    if caller.id == id {
        return Err(ApiError::Conflict(
            "this is the key of the request: revoke it with another admin key".into(),
        ));
    }
    let key = state
        .store
        .revoke_api_key(&org.id, &id)
        .await?
        .ok_or_else(|| ApiError::not_found("key", &id))?;
    tracing::info!(target: "lidarmill::keys", org = %org.id, key = %key.id, "API key revoked");
    Ok(Json(key_view(&key)))
}
