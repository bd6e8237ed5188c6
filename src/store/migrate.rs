//! Schema migrations, embedded in the binary: `migrations/sqlite/NNNN_*.sql` and
//! `migrations/postgres/NNNN_*.sql`, same numbering. Each runs once, in a transaction that
//! also records it in `schema_migrations`; concurrent starters (several workers at once) are
//! serialised by an advisory lock on PostgreSQL and by `BEGIN IMMEDIATE` on SQLite.

use super::{BeginWrite, Db, Result, Store, StoreError, now_ms, on_db};
use sqlx::{AssertSqlSafe, Row};

/// (version, name, SQLite text, PostgreSQL text)
const MIGRATIONS: &[(i64, &str, &str, &str)] = &[
    (
        1,
        "init",
        include_str!("../../migrations/sqlite/0001_init.sql"),
        include_str!("../../migrations/postgres/0001_init.sql"),
    ),
    (
        2,
        "trajectory_columns",
        include_str!("../../migrations/sqlite/0002_trajectory_columns.sql"),
        include_str!("../../migrations/postgres/0002_trajectory_columns.sql"),
    ),
    (
        3,
        "key_scopes",
        include_str!("../../migrations/sqlite/0003_key_scopes.sql"),
        include_str!("../../migrations/postgres/0003_key_scopes.sql"),
    ),
];

const CREATE_TABLE: &str = "CREATE TABLE IF NOT EXISTS schema_migrations (\
    version BIGINT PRIMARY KEY, name TEXT NOT NULL, applied_at BIGINT NOT NULL)";

/// Applies the migrations the database has not seen.
pub async fn run(store: &Store) -> Result<()> {
    let postgres = matches!(store.db, Db::Postgres(_));
    on_db!(store, pool => {
        // one migrator at a time: BEGIN IMMEDIATE on SQLite, an advisory lock on PostgreSQL
        let mut tx = pool.begin_write().await?;
        if postgres {
            // any constant shared by every lidarmill process: "lidarmill" in ASCII
            sqlx::query("SELECT pg_advisory_xact_lock(7596733938223165805)")
                .execute(&mut *tx)
                .await?;
        }
        sqlx::query(CREATE_TABLE).execute(&mut *tx).await?;
        let applied: i64 = sqlx::query("SELECT CAST(COALESCE(MAX(version), 0) AS BIGINT) AS v FROM schema_migrations")
            .fetch_one(&mut *tx)
            .await?
            .try_get("v")?;
        check_known(applied)?;
        for (version, name, sqlite, pg) in MIGRATIONS.iter().filter(|m| m.0 > applied) {
            let sql = if postgres { *pg } else { *sqlite };
            sqlx::raw_sql(AssertSqlSafe(sql)).execute(&mut *tx).await?;
            sqlx::query("INSERT INTO schema_migrations (version, name, applied_at) VALUES ($1, $2, $3)")
                .bind(version)
                .bind(name)
                .bind(now_ms())
                .execute(&mut *tx)
                .await?;
        }
        tx.commit().await?;
    });
    Ok(())
}

/// A database migrated by a newer lidarmill is not touched.
fn check_known(applied: i64) -> Result<()> {
    let newest = MIGRATIONS.last().map(|m| m.0).unwrap_or(0);
    if applied > newest {
        return Err(StoreError::Conflict(format!(
            "the database is at schema version {applied}, newer than this lidarmill knows ({newest}); upgrade lidarmill"
        )));
    }
    Ok(())
}
