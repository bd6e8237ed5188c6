-- An organisation's storage quota in bytes: its flights' files, its jobs' artifacts and the
-- declared sizes of its open resumable uploads, all together. NULL: no quota.
ALTER TABLE organisations ADD COLUMN quota_bytes BIGINT;
