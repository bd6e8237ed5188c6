-- API keys gain an id (to list and revoke them by), a name, a scope (read, write, admin), an
-- expiry and a revocation time. Keys made before could do everything: they become admin keys.
ALTER TABLE api_keys ADD COLUMN id TEXT;
ALTER TABLE api_keys ADD COLUMN name TEXT NOT NULL DEFAULT '';
ALTER TABLE api_keys ADD COLUMN scope TEXT NOT NULL DEFAULT 'admin';
ALTER TABLE api_keys ADD COLUMN expires_at BIGINT;
ALTER TABLE api_keys ADD COLUMN revoked_at BIGINT;
UPDATE api_keys SET id = 'key-' || substr(key_hash, 1, 32) WHERE id IS NULL;
CREATE UNIQUE INDEX api_keys_by_id ON api_keys (id);
CREATE INDEX api_keys_by_org ON api_keys (org_id, created_at, id);
-- lists page on (sort key, id)
CREATE INDEX jobs_by_org ON jobs (org_id, created_at, id);
CREATE INDEX flights_by_org ON flights (org_id, created_at, id);
CREATE INDEX sensors_by_org ON sensors (org_id, created_at, id);
