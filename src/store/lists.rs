//! Collections read a page at a time: keyset pagination over `(sort key, id)`, with filters.
//!
//! A page is asked for with a [`PageRequest`]: at most `limit` rows after the [`Cursor`] of the
//! last row of the page before, in the order of one integer column (`created_at`, `flown_at`,
//! `version`) ascending or descending, ties broken by the text id in the same direction. The
//! query is `WHERE <filters> AND (key > $k OR (key = $k AND id > $id)) ORDER BY key, id LIMIT
//! n + 1` (with `<` and `DESC` for a descending order): the extra row says whether a next page
//! exists. Rows added while a client pages land in their place in the order, so no row is ever
//! seen twice or skipped; rows added behind the cursor appear on later pages of an ascending
//! list only when they sort after it (ids made by [`super::new_id`] are UUID v7, which sort by
//! creation).
//!
//! The SQL is written once for both databases: `$n` parameters, which SQLite and PostgreSQL
//! both bind by number.

use super::records::*;
use super::{Result, Store, on_db};
use sqlx::AssertSqlSafe;

/// The position after the last row of a page: its sort key and its id.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Cursor {
    pub key: i64,
    pub id: String,
}

/// One page's request.
#[derive(Clone, Debug)]
pub struct PageRequest {
    /// 1 to [`MAX_PAGE`].
    pub limit: i64,
    pub after: Option<Cursor>,
    pub descending: bool,
}

/// Rows at most on one page.
pub const MAX_PAGE: i64 = 1000;
/// Rows on a page when the client does not say.
pub const DEFAULT_PAGE: i64 = 100;

impl Default for PageRequest {
    fn default() -> Self {
        PageRequest {
            limit: DEFAULT_PAGE,
            after: None,
            descending: false,
        }
    }
}

/// A page of rows, and the cursor of the next one (`None` on the last page).
#[derive(Clone, Debug)]
pub struct Page<T> {
    pub items: Vec<T>,
    pub next: Option<Cursor>,
}

/// What jobs to list.
#[derive(Clone, Debug, Default)]
pub struct JobFilter {
    /// Any of these states (none: every state).
    pub states: Vec<String>,
    /// Any of these types.
    pub types: Vec<String>,
    pub flight_id: Option<String>,
    pub sensor_id: Option<String>,
    /// `created_at >= from`, in ms.
    pub created_from: Option<i64>,
    /// `created_at < to`, in ms.
    pub created_to: Option<i64>,
}

/// The order of flights.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FlightOrder {
    CreatedAt,
    FlownAt,
}

/// What flights to list.
#[derive(Clone, Debug, Default)]
pub struct FlightFilter {
    pub sensor_id: Option<String>,
    /// `flown_at >= from`, in ms.
    pub flown_from: Option<i64>,
    /// `flown_at < to`, in ms.
    pub flown_to: Option<i64>,
    /// The name contains this text, case-insensitively.
    pub name_contains: Option<String>,
}

enum Bind {
    Text(String),
    Int(i64),
}

/// A query with numbered parameters, built a clause at a time.
struct Sql {
    text: String,
    binds: Vec<Bind>,
}

impl Sql {
    fn new(text: &str) -> Sql {
        Sql {
            text: text.to_string(),
            binds: Vec::new(),
        }
    }

    /// `SELECT * FROM table WHERE column = $1`, bound to `value`: the start of every list.
    fn rows_where(table: &str, column: &str, value: &str) -> Sql {
        let mut sql = Sql::new(&format!("SELECT * FROM {table} WHERE {column} = "));
        let p = sql.bind_text(value);
        sql.text.push_str(&p);
        sql
    }

    /// `$n` for a new text parameter.
    fn bind_text(&mut self, v: &str) -> String {
        self.binds.push(Bind::Text(v.to_string()));
        format!("${}", self.binds.len())
    }

    /// `$n` for a new integer parameter.
    fn bind_int(&mut self, v: i64) -> String {
        self.binds.push(Bind::Int(v));
        format!("${}", self.binds.len())
    }

    fn and(&mut self, clause: &str) {
        self.text.push_str(" AND ");
        self.text.push_str(clause);
    }

    /// `column IN ($a, $b, ...)`, nothing when `values` is empty.
    fn any_of(&mut self, column: &str, values: &[String]) {
        if values.is_empty() {
            return;
        }
        let params: Vec<String> = values.iter().map(|v| self.bind_text(v)).collect();
        self.and(&format!("{column} IN ({})", params.join(", ")));
    }

    /// The keyset condition, the order and the limit (one row more than the page).
    fn page(&mut self, key: &str, id: &str, page: &PageRequest) {
        let (cmp, dir) = if page.descending {
            ("<", "DESC")
        } else {
            (">", "ASC")
        };
        if let Some(c) = &page.after {
            let k = self.bind_int(c.key);
            let i = self.bind_text(&c.id);
            self.and(&format!(
                "({key} {cmp} {k} OR ({key} = {k} AND {id} {cmp} {i}))"
            ));
        }
        let n = self.bind_int(page.limit.clamp(1, MAX_PAGE) + 1);
        self.text
            .push_str(&format!(" ORDER BY {key} {dir}, {id} {dir} LIMIT {n}"));
    }
}

/// Text for a `LIKE` pattern that matches `s` anywhere, with `\` escaping its wildcards.
fn contains_pattern(s: &str) -> String {
    let mut p = String::with_capacity(s.len() + 2);
    p.push('%');
    for c in s.to_lowercase().chars() {
        if matches!(c, '%' | '_' | '\\') {
            p.push('\\');
        }
        p.push(c);
    }
    p.push('%');
    p
}

impl Store {
    /// Runs `sql` and reads its rows with `read`.
    async fn page_of<T>(
        &self,
        sql: Sql,
        page: &PageRequest,
        read: impl Fn(&dyn RowGet) -> Result<T>,
        cursor_of: impl Fn(&T) -> Cursor,
    ) -> Result<Page<T>> {
        let Sql { text, binds } = sql;
        let mut items: Vec<T> = on_db!(self, pool => {
            let mut q = sqlx::query(AssertSqlSafe(text));
            for b in binds {
                q = match b {
                    Bind::Text(s) => q.bind(s),
                    Bind::Int(i) => q.bind(i),
                };
            }
            let rows = q.fetch_all(pool).await?;
            rows.iter().map(|r| read(r)).collect::<Result<Vec<T>>>()?
        });
        let limit = page.limit.clamp(1, MAX_PAGE) as usize;
        let next = if items.len() > limit {
            items.truncate(limit);
            items.last().map(&cursor_of)
        } else {
            None
        };
        Ok(Page { items, next })
    }

    /// The organisation's jobs, across its flights, filtered, a page at a time by `created_at`.
    pub async fn list_jobs(
        &self,
        org_id: &str,
        filter: &JobFilter,
        page: &PageRequest,
    ) -> Result<Page<Job>> {
        let mut sql = Sql::rows_where("jobs", "org_id", org_id);
        sql.any_of("state", &filter.states);
        sql.any_of("type", &filter.types);
        if let Some(f) = &filter.flight_id {
            let p = sql.bind_text(f);
            sql.and(&format!("flight_id = {p}"));
        }
        if let Some(s) = &filter.sensor_id {
            let p = sql.bind_text(s);
            sql.and(&format!(
                "flight_id IN (SELECT id FROM flights WHERE sensor_id = {p})"
            ));
        }
        if let Some(t) = filter.created_from {
            let p = sql.bind_int(t);
            sql.and(&format!("created_at >= {p}"));
        }
        if let Some(t) = filter.created_to {
            let p = sql.bind_int(t);
            sql.and(&format!("created_at < {p}"));
        }
        sql.page("created_at", "id", page);
        self.page_of(
            sql,
            page,
            |r| r.job(),
            |j| Cursor {
                key: j.created_at,
                id: j.id.clone(),
            },
        )
        .await
    }

    /// The organisation's flights, filtered, a page at a time.
    pub async fn list_flights(
        &self,
        org_id: &str,
        filter: &FlightFilter,
        order: FlightOrder,
        page: &PageRequest,
    ) -> Result<Page<Flight>> {
        let mut sql = Sql::rows_where("flights", "org_id", org_id);
        if let Some(s) = &filter.sensor_id {
            let p = sql.bind_text(s);
            sql.and(&format!("sensor_id = {p}"));
        }
        if let Some(t) = filter.flown_from {
            let p = sql.bind_int(t);
            sql.and(&format!("flown_at >= {p}"));
        }
        if let Some(t) = filter.flown_to {
            let p = sql.bind_int(t);
            sql.and(&format!("flown_at < {p}"));
        }
        if let Some(q) = &filter.name_contains {
            let p = sql.bind_text(&contains_pattern(q));
            sql.and(&format!("LOWER(name) LIKE {p} ESCAPE '\\'"));
        }
        let key = match order {
            FlightOrder::CreatedAt => "created_at",
            FlightOrder::FlownAt => "flown_at",
        };
        sql.page(key, "id", page);
        self.page_of(
            sql,
            page,
            |r| r.flight(),
            |f| Cursor {
                key: match order {
                    FlightOrder::CreatedAt => f.created_at,
                    FlightOrder::FlownAt => f.flown_at,
                },
                id: f.id.clone(),
            },
        )
        .await
    }

    /// The organisation's sensors, a page at a time by `created_at`.
    pub async fn list_sensors(&self, org_id: &str, page: &PageRequest) -> Result<Page<Sensor>> {
        let mut sql = Sql::rows_where("sensors", "org_id", org_id);
        sql.page("created_at", "id", page);
        self.page_of(
            sql,
            page,
            |r| r.sensor(),
            |s| Cursor {
                key: s.created_at,
                id: s.id.clone(),
            },
        )
        .await
    }

    /// A sensor's calibration sets, a page at a time by version.
    pub async fn list_calibrations(
        &self,
        sensor_id: &str,
        page: &PageRequest,
    ) -> Result<Page<CalibrationSet>> {
        let mut sql = Sql::rows_where("calibration_sets", "sensor_id", sensor_id);
        sql.page("version", "sensor_id", page);
        self.page_of(
            sql,
            page,
            |r| r.calibration_set(),
            |c| Cursor {
                key: c.version,
                id: c.sensor_id.clone(),
            },
        )
        .await
    }

    /// A job's artifacts, a page at a time by (`created_at`, name).
    pub async fn list_artifacts(&self, job_id: &str, page: &PageRequest) -> Result<Page<Artifact>> {
        let mut sql = Sql::rows_where("artifacts", "job_id", job_id);
        // one commit makes a job's artifacts: in effect by name
        sql.page("created_at", "name", page);
        self.page_of(
            sql,
            page,
            |r| r.artifact(),
            |a| Cursor {
                key: a.created_at,
                id: a.name.clone(),
            },
        )
        .await
    }

    /// The organisation's API keys, a page at a time by `created_at`.
    pub async fn list_api_keys(&self, org_id: &str, page: &PageRequest) -> Result<Page<ApiKey>> {
        let mut sql = Sql::rows_where("api_keys", "org_id", org_id);
        sql.page("created_at", "id", page);
        self.page_of(
            sql,
            page,
            |r| r.api_key(),
            |k| Cursor {
                key: k.created_at,
                id: k.id.clone(),
            },
        )
        .await
    }
}

/// Rows of either backend read into records, for [`Store::page_of`].
trait RowGet {
    fn job(&self) -> Result<Job>;
    fn flight(&self) -> Result<Flight>;
    fn sensor(&self) -> Result<Sensor>;
    fn calibration_set(&self) -> Result<CalibrationSet>;
    fn artifact(&self) -> Result<Artifact>;
    fn api_key(&self) -> Result<ApiKey>;
}

impl<R: Get> RowGet for R {
    fn job(&self) -> Result<Job> {
        Job::from_row(self)
    }
    fn flight(&self) -> Result<Flight> {
        Flight::from_row(self)
    }
    fn sensor(&self) -> Result<Sensor> {
        Sensor::from_row(self)
    }
    fn calibration_set(&self) -> Result<CalibrationSet> {
        CalibrationSet::from_row(self)
    }
    fn artifact(&self) -> Result<Artifact> {
        Artifact::from_row(self)
    }
    fn api_key(&self) -> Result<ApiKey> {
        ApiKey::from_row(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn like_patterns_escape_their_wildcards() {
        assert_eq!(contains_pattern("Block_7%"), "%block\\_7\\%%");
        assert_eq!(contains_pattern("a\\b"), "%a\\\\b%");
    }

    #[test]
    fn the_keyset_condition_follows_the_direction() {
        let mut sql = Sql::new("SELECT * FROM jobs WHERE org_id = $1");
        sql.binds.push(Bind::Text("o".into()));
        let page = PageRequest {
            limit: 10,
            after: Some(Cursor {
                key: 5,
                id: "x".into(),
            }),
            descending: true,
        };
        sql.page("created_at", "id", &page);
        assert_eq!(
            sql.text,
            "SELECT * FROM jobs WHERE org_id = $1 AND (created_at < $2 OR (created_at = $2 AND id < $3)) \
             ORDER BY created_at DESC, id DESC LIMIT $4"
        );
        assert_eq!(sql.binds.len(), 4);
    }
}
