//! API keys: made with a scope, a name and an optional expiry, looked up by their SHA-256 on
//! every request (no cache, so a revocation holds from the next request on, on every instance),
//! listed and revoked by id. The key itself is shown once, when it is made.

use super::records::*;
use super::{Result, Store, fill_random, hex, new_id, now_ms, on_db, sha256_hex};

/// A key as made: the record and the secret text (`lm_` and 64 hexadecimal digits).
pub struct NewKey {
    pub key: ApiKey,
    pub secret: String,
}

impl Store {
    /// A new API key for the organisation; only its hash is kept.
    pub async fn create_api_key(
        &self,
        org_id: &str,
        name: &str,
        scope: Scope,
        expires_at: Option<i64>,
    ) -> Result<NewKey> {
        let mut raw = [0u8; 32];
        fill_random(&mut raw);
        let secret = format!("lm_{}", hex(&raw));
        let key = ApiKey {
            id: new_id(),
            org_id: org_id.to_string(),
            name: name.to_string(),
            scope,
            prefix: secret[..11].to_string(),
            created_at: now_ms(),
            expires_at,
            revoked_at: None,
        };
        on_db!(self, pool => {
            sqlx::query(
                "INSERT INTO api_keys (key_hash, org_id, prefix, created_at, id, name, scope, expires_at) \
                 VALUES ($1, $2, $3, $4, $5, $6, $7, $8)",
            )
            .bind(sha256_hex(secret.as_bytes()))
            .bind(&key.org_id)
            .bind(&key.prefix)
            .bind(key.created_at)
            .bind(&key.id)
            .bind(&key.name)
            .bind(key.scope.as_str())
            .bind(key.expires_at)
            .execute(pool)
            .await?;
        });
        Ok(NewKey { key, secret })
    }

    /// The live key (not revoked, not expired) of that secret text, with its organisation.
    pub async fn key_for_secret(&self, secret: &str) -> Result<Option<(ApiKey, Org)>> {
        let hash = sha256_hex(secret.as_bytes());
        let found = on_db!(self, pool => {
            let row = sqlx::query("SELECT * FROM api_keys WHERE key_hash = $1")
                .bind(hash)
                .fetch_optional(pool)
                .await?;
            row.as_ref().map(ApiKey::from_row).transpose()?
        });
        let Some(key) = found.filter(|k| k.is_live(now_ms())) else {
            return Ok(None);
        };
        Ok(self.org(&key.org_id).await?.map(|org| (key, org)))
    }

    /// A key of the organisation, live or not.
    pub async fn api_key(&self, org_id: &str, id: &str) -> Result<Option<ApiKey>> {
        on_db!(self, pool => {
            let row = sqlx::query("SELECT * FROM api_keys WHERE id = $1 AND org_id = $2")
                .bind(id)
                .bind(org_id)
                .fetch_optional(pool)
                .await?;
            row.as_ref().map(ApiKey::from_row).transpose()
        })
    }

    /// Revokes a key of the organisation (a key revoked before keeps its time). `None`: no
    /// such key.
    pub async fn revoke_api_key(&self, org_id: &str, id: &str) -> Result<Option<ApiKey>> {
        on_db!(self, pool => {
            sqlx::query(
                "UPDATE api_keys SET revoked_at = COALESCE(revoked_at, $3) WHERE id = $1 AND org_id = $2",
            )
            .bind(id)
            .bind(org_id)
            .bind(now_ms())
            .execute(pool)
            .await?;
        });
        self.api_key(org_id, id).await
    }
}
