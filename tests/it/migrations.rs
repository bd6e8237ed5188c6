//! Schema migrations through sqlx's migrator: a database an older lidarmill left (its
//! migrations recorded in `schema_migrations`) upgrades with its data and runs no migration
//! twice; a newer one is refused untouched; concurrent starters all come up. On SQLite always,
//! on PostgreSQL (`TEST_DATABASE_URL`, by default the local server).

use crate::service::{TestDb, on_both_databases};
use lidarmill::store::{Db, Store, StoreError};
use sqlx::AssertSqlSafe;
use sqlx::sqlite::SqliteConnectOptions;
use std::str::FromStr;

/// The table the runner before sqlx's kept, as it made it.
const OLD_RUNNER_TABLE: &str = "CREATE TABLE IF NOT EXISTS schema_migrations (\
    version BIGINT PRIMARY KEY, name TEXT NOT NULL, applied_at BIGINT NOT NULL)";

/// The migrations' files, as the older lidarmill ran them.
const OLD_MIGRATIONS: [(i64, &str, &str); 2] = [
    (1, "init", "0001_init.sql"),
    (2, "trajectory_columns", "0002_trajectory_columns.sql"),
];

/// A pool on either backend, for statements the store has no method for.
enum Raw {
    Sqlite(sqlx::SqlitePool),
    Postgres(sqlx::PgPool),
}

impl Raw {
    async fn connect(db: &TestDb) -> Raw {
        if db.url.starts_with("sqlite:") {
            let opts = SqliteConnectOptions::from_str(&db.url)
                .unwrap_or_else(|e| panic!("{e}"))
                .create_if_missing(true);
            Raw::Sqlite(
                sqlx::SqlitePool::connect_with(opts)
                    .await
                    .unwrap_or_else(|e| panic!("{e}")),
            )
        } else {
            Raw::Postgres(
                sqlx::PgPool::connect(&db.url)
                    .await
                    .unwrap_or_else(|e| panic!("{e}")),
            )
        }
    }

    fn of(store: &Store) -> Raw {
        match &store.db {
            Db::Sqlite(p) => Raw::Sqlite(p.clone()),
            Db::Postgres(p) => Raw::Postgres(p.clone()),
        }
    }

    fn folder(&self) -> &'static str {
        match self {
            Raw::Sqlite(_) => "sqlite",
            Raw::Postgres(_) => "postgres",
        }
    }

    async fn exec(&self, sql: &str) {
        let q = sqlx::raw_sql(AssertSqlSafe(sql.to_string()));
        let r = match self {
            Raw::Sqlite(p) => q.execute(p).await.map(|_| ()),
            Raw::Postgres(p) => q.execute(p).await.map(|_| ()),
        };
        r.unwrap_or_else(|e| panic!("{sql}: {e}"));
    }

    /// The first column of every row: text.
    async fn texts(&self, sql: &str) -> Vec<String> {
        let q = AssertSqlSafe(sql.to_string());
        let r = match self {
            Raw::Sqlite(p) => sqlx::query_scalar::<_, String>(q).fetch_all(p).await,
            Raw::Postgres(p) => sqlx::query_scalar::<_, String>(q).fetch_all(p).await,
        };
        r.unwrap_or_else(|e| panic!("{sql}: {e}"))
    }

    async fn close(self) {
        match self {
            Raw::Sqlite(p) => p.close().await,
            Raw::Postgres(p) => p.close().await,
        }
    }
}

/// What an older lidarmill left: the migrations up to `versions` run and recorded in
/// `schema_migrations`, an organisation and a sensor.
async fn old_database(db: &TestDb, versions: usize) {
    std::fs::create_dir_all(&db.data).unwrap_or_else(|e| panic!("{e}"));
    let raw = Raw::connect(db).await;
    raw.exec(OLD_RUNNER_TABLE).await;
    for (version, name, file) in &OLD_MIGRATIONS[..versions] {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("migrations")
            .join(raw.folder())
            .join(file);
        let sql = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{e}"));
        raw.exec(&sql).await;
        raw.exec(&format!(
            "INSERT INTO schema_migrations (version, name, applied_at) \
             VALUES ({version}, '{name}', 1767225600000)"
        ))
        .await;
    }
    raw.exec(
        "INSERT INTO organisations (id, name, callback_secret, created_at) \
         VALUES ('org-1', 'old-survey', 'c2VjcmV0', 1767225600000)",
    )
    .await;
    raw.exec(
        "INSERT INTO sensors (id, org_id, name, config, created_at) \
         VALUES ('sensor-1', 'org-1', 'riegl', '{\"name\": \"riegl\"}', 1767225600000)",
    )
    .await;
    raw.close().await;
}

/// `version:execution_time` of every row of sqlx's table (-1: recorded without running).
async fn sqlx_rows(raw: &Raw) -> Vec<String> {
    raw.texts(
        "SELECT version || ':' || CASE WHEN execution_time = -1 THEN 'adopted' ELSE 'ran' END \
         || ':' || CASE WHEN success THEN 'ok' ELSE 'dirty' END \
         FROM _sqlx_migrations ORDER BY version",
    )
    .await
}

async fn old_database_upgrades(db: &TestDb) {
    old_database(db, 2).await;
    let store = db.store().await;
    let raw = Raw::of(&store);
    // both adopted, none run again (0001's CREATE TABLEs would have failed)
    assert_eq!(
        sqlx_rows(&raw).await,
        [
            "1:adopted:ok",
            "2:adopted:ok",
            "3:ran:ok",
            "4:ran:ok",
            "5:ran:ok"
        ]
    );
    assert_eq!(
        raw.texts("SELECT id || ' ' || name || ' ' || callback_secret FROM organisations")
            .await,
        ["org-1 old-survey c2VjcmV0"]
    );
    assert_eq!(
        raw.texts("SELECT org_id || ' ' || name || ' ' || config FROM sensors")
            .await,
        ["org-1 riegl {\"name\": \"riegl\"}"]
    );
    assert_eq!(
        raw.texts("SELECT version || ' ' || name FROM schema_migrations ORDER BY version")
            .await,
        ["1 init", "2 trajectory_columns"],
        "the old record is kept"
    );
    // the store works on the adopted schema: the organisation is found, not made again
    let org = store
        .org_by_name("old-survey")
        .await
        .unwrap_or_else(|e| panic!("{e}"))
        .unwrap_or_else(|| panic!("the old organisation"));
    assert_eq!(org.id, "org-1");
    store.close().await;

    // opening again changes nothing
    let store = db.store().await;
    let raw = Raw::of(&store);
    assert_eq!(
        sqlx_rows(&raw).await,
        [
            "1:adopted:ok",
            "2:adopted:ok",
            "3:ran:ok",
            "4:ran:ok",
            "5:ran:ok"
        ]
    );
    store.close().await;
}

on_both_databases!(
    a_database_of_the_old_runner_is_adopted_with_its_data_on_sqlite,
    a_database_of_the_old_runner_is_adopted_with_its_data_on_postgres,
    old_database_upgrades
);

async fn older_database_is_migrated_on(db: &TestDb) {
    // left before 0002 existed
    old_database(db, 1).await;
    let store = db.store().await;
    let raw = Raw::of(&store);
    assert_eq!(
        sqlx_rows(&raw).await,
        [
            "1:adopted:ok",
            "2:ran:ok",
            "3:ran:ok",
            "4:ran:ok",
            "5:ran:ok"
        ]
    );
    // 0002's column is there, and the row is still
    raw.exec("UPDATE organisations SET name = 'renamed' WHERE id = 'org-1'")
        .await;
    assert_eq!(
        raw.texts("SELECT COALESCE(trajectory_columns, 'none') FROM files")
            .await,
        Vec::<String>::new()
    );
    assert_eq!(
        raw.texts("SELECT name FROM organisations").await,
        ["renamed"]
    );
    store.close().await;
}

on_both_databases!(
    a_database_before_the_second_migration_gets_only_that_one_on_sqlite,
    a_database_before_the_second_migration_gets_only_that_one_on_postgres,
    older_database_is_migrated_on
);

async fn newer_database_is_refused(db: &TestDb) {
    old_database(db, 2).await;
    let raw = Raw::connect(db).await;
    raw.exec(
        "INSERT INTO schema_migrations (version, name, applied_at) \
         VALUES (99, 'from_the_future', 1767225600000)",
    )
    .await;
    let e = Store::open(&db.url, &db.data).await.err();
    let Some(StoreError::Conflict(m)) = e else {
        panic!("not refused: {e:?}");
    };
    assert!(m.contains("schema version 99"), "{m}");
    // untouched: sqlx's table was not even made
    let tables = match &raw {
        Raw::Sqlite(_) => {
            raw.texts("SELECT name FROM sqlite_master WHERE name = '_sqlx_migrations'")
                .await
        }
        Raw::Postgres(_) => {
            raw.texts("SELECT tablename::text FROM pg_tables WHERE tablename = '_sqlx_migrations'")
                .await
        }
    };
    assert!(tables.is_empty(), "{tables:?}");
    raw.close().await;
}

on_both_databases!(
    a_database_of_a_newer_lidarmill_is_refused_untouched_on_sqlite,
    a_database_of_a_newer_lidarmill_is_refused_untouched_on_postgres,
    newer_database_is_refused
);

async fn concurrent_starters(db: &TestDb) {
    let starters: Vec<_> = (0..6)
        .map(|_| {
            let (url, data) = (db.url.clone(), db.data.clone());
            tokio::spawn(async move { Store::open(&url, &data).await })
        })
        .collect();
    let mut stores = Vec::new();
    for s in starters {
        let store = s
            .await
            .unwrap_or_else(|e| panic!("{e}"))
            .unwrap_or_else(|e| panic!("a concurrent start failed: {e}"));
        stores.push(store);
    }
    let raw = Raw::of(&stores[0]);
    assert_eq!(
        sqlx_rows(&raw).await,
        ["1:ran:ok", "2:ran:ok", "3:ran:ok", "4:ran:ok", "5:ran:ok"]
    );
    for s in stores {
        s.close().await;
    }
}

on_both_databases!(
    concurrent_starters_migrate_once_on_sqlite,
    concurrent_starters_migrate_once_on_postgres,
    concurrent_starters
);

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_start_waits_for_a_sqlite_write_lock_held_past_the_busy_timeout() {
    // several processes starting at once migrate one after another, each under the write lock:
    // a start that finds the lock held longer than SQLite's busy timeout (10 s) waits on
    // instead of failing with "database is locked"
    let db = TestDb::sqlite("held_lock").await;
    Store::open(&db.url, &db.data)
        .await
        .unwrap_or_else(|e| panic!("{e}"))
        .close()
        .await;
    let opts = SqliteConnectOptions::from_str(&db.url).unwrap_or_else(|e| panic!("{e}"));
    let mut holder = sqlx::SqliteConnection::connect_with(&opts)
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    use sqlx::{Connection, Executor};
    holder
        .execute("BEGIN IMMEDIATE")
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    let held = std::time::Duration::from_secs(12);
    let release = tokio::spawn(async move {
        tokio::time::sleep(held).await;
        holder
            .execute("COMMIT")
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        holder.close().await.unwrap_or_else(|e| panic!("{e}"));
    });
    let t0 = std::time::Instant::now();
    let store = Store::open(&db.url, &db.data)
        .await
        .unwrap_or_else(|e| panic!("a start behind a held lock failed: {e}"));
    assert!(t0.elapsed() >= held - std::time::Duration::from_secs(1));
    release.await.unwrap_or_else(|e| panic!("{e}"));
    store.close().await;
}
