//! Schema migrations, embedded in the binary: `migrations/sqlite/NNNN_*.sql` and
//! `migrations/postgres/NNNN_*.sql`, same numbering, applied by sqlx's [`Migrator`] and
//! recorded in its `_sqlx_migrations` table (version, description, SHA-384 of the text,
//! success). Adding a migration is the two files and one line in [`MIGRATIONS`].
//!
//! The texts are embedded with `include_str!` and the [`Migrator`] is built from them here,
//! rather than by `sqlx::migrate!`: that macro needs sqlx's `macros` feature, whose proc macro
//! depends on sqlx itself, so that sqlx, its drivers, tokio and the bundled SQLite (a C build)
//! are compiled a second time for the host, and sqlx's drivers once more with their `offline`
//! feature: 136 units more in `cargo build --release`'s graph (357 against 233), on every clean
//! build, for what one line per migration does. A test checks that the list names every file
//! of both folders.
//!
//! Each migration runs once, in a transaction that also records it. Concurrent starters
//! (several workers at once) are serialised: on PostgreSQL by sqlx's own advisory lock over
//! the database (taken here before the adoption below and held through the migrator, which
//! takes it again on the same session), on a connection of its own that is closed after, so
//! that no lock can outlive a failure in a pooled connection; on SQLite, where sqlx takes no
//! lock, by one `BEGIN IMMEDIATE` transaction around everything (each migration is a
//! savepoint in it, so a SQLite migration cannot be a `-- no-transaction` one).
//!
//! Databases made before sqlx ran the migrations recorded them in `schema_migrations`
//! (version, name, applied_at): the versions found there are adopted into `_sqlx_migrations`
//! as applied (sqlx's "skip": the row without running the text, `execution_time` -1), so that
//! none runs twice; `schema_migrations` itself is left as it is. A database at a version this
//! lidarmill does not know (migrated by a newer one) is not touched.

use super::{Db, Result, Store, StoreError};
use sqlx::migrate::{Migrate, MigrateError, Migration, MigrationType, Migrator};
use sqlx::{Connection, PgConnection, SqlSafeStr, SqliteConnection};
use std::collections::HashSet;

/// One migration's two texts, named by their files' stem (`NNNN_name`).
struct Embedded {
    version: i64,
    stem: &'static str,
    sqlite: &'static str,
    postgres: &'static str,
}

/// `migrations/{sqlite,postgres}/<stem>.sql`; the version is the stem's leading number.
macro_rules! embedded {
    ($stem:literal) => {
        Embedded {
            version: version_of($stem),
            stem: $stem,
            sqlite: include_str!(concat!("../../migrations/sqlite/", $stem, ".sql")),
            postgres: include_str!(concat!("../../migrations/postgres/", $stem, ".sql")),
        }
    };
}

/// The migrations, oldest first: one line each.
#[rustfmt::skip]
const MIGRATIONS: &[Embedded] = &[
    embedded!("0001_init"),
    embedded!("0002_trajectory_columns"),
    embedded!("0003_key_scopes"),
    embedded!("0004_storage_quota"),
    embedded!("0005_job_tasks"),
];

/// sqlx's table of applied migrations.
const TABLE: &str = "_sqlx_migrations";

/// The leading number of `NNNN_name` (a compile error, in [`MIGRATIONS`], for another form).
const fn version_of(stem: &str) -> i64 {
    let b = stem.as_bytes();
    let mut i = 0;
    let mut v = 0i64;
    while i < b.len() && b[i].is_ascii_digit() {
        v = v * 10 + (b[i] - b'0') as i64;
        i += 1;
    }
    assert!(
        i > 0 && i < b.len() && b[i] == b'_' && v > 0,
        "a migration's file is named NNNN_name.sql"
    );
    v
}

/// The migrator of one backend's texts.
fn migrator(postgres: bool) -> Migrator {
    Migrator::with_migrations(
        MIGRATIONS
            .iter()
            .map(|m| {
                let description = m.stem.split_once('_').map_or(m.stem, |(_, d)| d);
                let sql = if postgres { m.postgres } else { m.sqlite };
                Migration::new(
                    m.version,
                    description.replace('_', " ").into(),
                    MigrationType::Simple,
                    sql.into_sql_str(),
                    false,
                )
            })
            .collect(),
    )
}

/// Applies the migrations the database has not seen.
pub async fn run(store: &Store) -> Result<()> {
    match &store.db {
        Db::Sqlite(pool) => {
            let mut conn = pool.acquire().await?;
            // one migrator at a time: sqlx takes no lock on SQLite
            let mut tx = conn.begin_with("BEGIN IMMEDIATE").await?;
            let old = sqlite_old_versions(&mut tx).await?;
            let migrator = migrator(false);
            adopt(&mut *tx, &migrator, &old).await?;
            run_migrator(&migrator, &mut *tx).await?;
            tx.commit().await?;
        }
        Db::Postgres(pool) => {
            // a connection of its own: closing it releases the session's advisory lock
            // whatever happened
            let mut conn = pool.acquire().await?.detach();
            let done = async {
                conn.lock().await.map_err(migrate_error)?;
                let old = postgres_old_versions(&mut conn).await?;
                let migrator = migrator(true);
                adopt(&mut conn, &migrator, &old).await?;
                run_migrator(&migrator, &mut conn).await?;
                conn.unlock().await.map_err(migrate_error)
            }
            .await;
            let _ = conn.close().await;
            done?;
        }
    }
    Ok(())
}

/// Applies what the database has not seen, on `conn` within the caller's lock or transaction
/// (sqlx takes its PostgreSQL lock again, on the same session). `Migrator::run` takes an
/// `Acquire`, whose lifetimes keep a `Store::open` future from being `Send` (it could not be
/// spawned); sqlx's `run_direct` takes the connection itself.
async fn run_migrator<C: Migrate>(migrator: &Migrator, conn: &mut C) -> Result<()> {
    migrator
        .run_direct(None, conn, false)
        .await
        .map_err(migrate_error)
}

/// Records the versions `old` found in `schema_migrations` as applied in sqlx's table.
async fn adopt<C: Migrate + ?Sized>(conn: &mut C, migrator: &Migrator, old: &[i64]) -> Result<()> {
    if let Some(&newest_old) = old.iter().max() {
        check_known(newest_old)?;
        conn.ensure_migrations_table(TABLE)
            .await
            .map_err(migrate_error)?;
        let applied: HashSet<i64> = conn
            .list_applied_migrations(TABLE)
            .await
            .map_err(migrate_error)?
            .into_iter()
            .map(|m| m.version)
            .collect();
        let mut adopted = Vec::new();
        for m in migrator.iter().filter(|m| old.contains(&m.version)) {
            if !applied.contains(&m.version) {
                conn.skip(TABLE, m).await.map_err(migrate_error)?;
                adopted.push(m.version);
            }
        }
        if !adopted.is_empty() {
            tracing::info!(
                versions = ?adopted,
                "schema versions recorded in schema_migrations adopted as applied"
            );
        }
    }
    Ok(())
}

/// The versions in `schema_migrations`, none without the table.
async fn sqlite_old_versions(conn: &mut SqliteConnection) -> Result<Vec<i64>> {
    let exists: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM sqlite_master WHERE type = 'table' AND name = 'schema_migrations'",
    )
    .fetch_one(&mut *conn)
    .await?;
    if exists == 0 {
        return Ok(Vec::new());
    }
    Ok(
        sqlx::query_scalar("SELECT version FROM schema_migrations ORDER BY version")
            .fetch_all(&mut *conn)
            .await?,
    )
}

/// The versions in `schema_migrations` of the search path, none without the table.
async fn postgres_old_versions(conn: &mut PgConnection) -> Result<Vec<i64>> {
    let exists: bool = sqlx::query_scalar("SELECT to_regclass('schema_migrations') IS NOT NULL")
        .fetch_one(&mut *conn)
        .await?;
    if !exists {
        return Ok(Vec::new());
    }
    Ok(
        sqlx::query_scalar("SELECT version FROM schema_migrations ORDER BY version")
            .fetch_all(&mut *conn)
            .await?,
    )
}

/// A database migrated by a newer lidarmill is not touched.
fn check_known(applied: i64) -> Result<()> {
    let newest = MIGRATIONS.last().map(|m| m.version).unwrap_or(0);
    if applied > newest {
        return Err(StoreError::Conflict(format!(
            "the database is at schema version {applied}, newer than this lidarmill knows ({newest}); upgrade lidarmill"
        )));
    }
    Ok(())
}

fn migrate_error(e: MigrateError) -> StoreError {
    match e {
        // applied, but not among ours: a newer lidarmill's
        MigrateError::VersionMissing(v) => match check_known(v) {
            Err(newer) => newer,
            Ok(()) => StoreError::Db(MigrateError::VersionMissing(v).into()),
        },
        MigrateError::Execute(e) => StoreError::Db(e),
        other => StoreError::Db(other.into()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The stems of a folder's `.sql` files, sorted.
    fn stems(folder: &str) -> Vec<String> {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(folder);
        let mut out: Vec<String> = std::fs::read_dir(&dir)
            .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                name.strip_suffix(".sql").map(str::to_string)
            })
            .collect();
        out.sort();
        out
    }

    #[test]
    fn the_list_names_every_migration_file_of_both_folders_in_order() {
        let listed: Vec<String> = MIGRATIONS.iter().map(|m| m.stem.to_string()).collect();
        assert_eq!(stems("migrations/sqlite"), listed);
        assert_eq!(stems("migrations/postgres"), listed);
        let versions: Vec<i64> = MIGRATIONS.iter().map(|m| m.version).collect();
        let expected: Vec<i64> = (1..=MIGRATIONS.len() as i64).collect();
        assert_eq!(versions, expected, "versions count up from 1 without gaps");
    }

    #[test]
    fn migrations_are_named_and_hashed_as_sqlx_names_and_hashes_them() {
        let m = migrator(false);
        let first = m.iter().next().unwrap_or_else(|| panic!("no migrations"));
        assert_eq!(first.version, 1);
        assert_eq!(first.description, "init");
        let second = m.iter().nth(1).unwrap_or_else(|| panic!("one migration"));
        assert_eq!(second.description, "trajectory columns");
        // sqlx's checksum is the SHA-384 of the text: its FIPS 180-2 vector for "abc"
        let abc = Migration::new(
            1,
            "abc".into(),
            MigrationType::Simple,
            "abc".into_sql_str(),
            false,
        );
        assert_eq!(
            super::super::hex(&abc.checksum),
            "cb00753f45a35e8bb5a03d699ac65007272c32ab0eded1631a8b605a43ff5bed\
             8086072ba1e7cc2358baeca134c825a7"
        );
        {
            use sha2::Digest;
            let own = sha2::Sha384::digest(MIGRATIONS[0].sqlite.as_bytes());
            assert_eq!(*first.checksum, own[..]);
        }
        let pg = migrator(true);
        assert_ne!(
            pg.iter().next().map(|m| m.checksum.clone()),
            Some(first.checksum.clone())
        );
    }

    #[test]
    fn a_version_is_the_leading_number_of_the_file_stem() {
        assert_eq!(version_of("0001_init"), 1);
        assert_eq!(version_of("0012_api_key_scopes"), 12);
    }

    #[test]
    fn a_newer_database_is_refused_with_its_version() {
        let newest = MIGRATIONS.len() as i64;
        assert!(check_known(newest).is_ok());
        let Err(StoreError::Conflict(m)) = check_known(newest + 1) else {
            panic!("a newer version is a conflict");
        };
        assert!(m.contains(&format!("schema version {}", newest + 1)), "{m}");
        let Err(StoreError::Conflict(_)) =
            Err::<(), _>(migrate_error(MigrateError::VersionMissing(newest + 1)))
        else {
            panic!("an unknown applied version is a conflict");
        };
    }
}
