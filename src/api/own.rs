//! What the resources' handlers share: the look-up of a resource of the caller's
//! organisation (404 for any other's) and the views of flights, files and jobs that several
//! resources answer with.

use super::time::{format_ms, format_opt};
use super::{ApiError, AppState};
use crate::store::{FileRecord, Flight, Job, Sensor};
use serde::Serialize;
use serde_json::Value;
use utoipa::ToSchema;

#[derive(Serialize, ToSchema)]
pub struct FileView {
    pub name: String,
    /// scan, trajectory, trajectory_accuracy, gnss_base, checkpoints, targets
    pub kind: String,
    pub bytes: i64,
    pub sha256: String,
    /// What validation found in it (records, time span, ...).
    #[schema(value_type = Object)]
    pub summary: Value,
    /// The column map a trajectory text export was read with, as stored.
    pub columns: Option<String>,
    pub uploaded_at: String,
}

#[derive(Serialize, ToSchema)]
pub struct FlightView {
    pub id: String,
    pub name: String,
    pub sensor_id: String,
    pub flown_at: String,
    pub crs: String,
    pub created_at: String,
}

pub fn flight_view(f: &Flight) -> FlightView {
    FlightView {
        id: f.id.clone(),
        name: f.name.clone(),
        sensor_id: f.sensor_id.clone(),
        flown_at: format_ms(f.flown_at),
        crs: f.crs.clone(),
        created_at: format_ms(f.created_at),
    }
}

pub fn file_view(f: &FileRecord) -> FileView {
    FileView {
        name: f.name.clone(),
        kind: f.kind.clone(),
        bytes: f.bytes,
        sha256: f.sha256.clone(),
        summary: f.summary.clone(),
        columns: f.trajectory_columns.clone(),
        uploaded_at: format_ms(f.created_at),
    }
}

/// The flight of the caller's organisation, or 404.
pub async fn own_flight(state: &AppState, org_id: &str, id: &str) -> Result<Flight, ApiError> {
    state
        .store
        .flight(org_id, id)
        .await?
        .ok_or_else(|| ApiError::not_found("flight", id))
}

#[derive(Serialize, ToSchema)]
pub struct JobView {
    pub id: String,
    pub flight_id: String,
    #[serde(rename = "type")]
    pub job_type: String,
    #[schema(value_type = Object)]
    pub params: Value,
    /// queued, running, succeeded, failed, canceled
    pub state: String,
    pub stage: Option<String>,
    /// 0 to 1.
    pub progress: f64,
    pub attempts: i64,
    pub max_attempts: i64,
    pub cancel_requested: bool,
    pub error: Option<String>,
    #[schema(value_type = Option<Object>)]
    pub result: Option<Value>,
    pub callback_url: Option<String>,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
    pub updated_at: String,
    /// When a queued job may run next (after a back-off).
    pub run_after: String,
}

pub fn job_view(j: &Job) -> JobView {
    JobView {
        id: j.id.clone(),
        flight_id: j.flight_id.clone(),
        job_type: j.job_type.clone(),
        params: j.params.clone(),
        state: j.state.clone(),
        stage: j.stage.clone(),
        progress: j.progress,
        attempts: j.attempts,
        max_attempts: j.max_attempts,
        cancel_requested: j.cancel_requested,
        error: j.error.clone(),
        result: j.result.clone(),
        callback_url: j.callback_url.clone(),
        created_at: format_ms(j.created_at),
        started_at: format_opt(j.started_at),
        finished_at: format_opt(j.finished_at),
        updated_at: format_ms(j.updated_at),
        run_after: format_ms(j.run_after),
    }
}

/// The job of the caller's organisation, or 404.
pub async fn own_job(state: &AppState, org_id: &str, id: &str) -> Result<Job, ApiError> {
    state
        .store
        .job(org_id, id)
        .await?
        .ok_or_else(|| ApiError::not_found("job", id))
}

/// The sensor of the caller's organisation, or 404.
pub async fn own_sensor(state: &AppState, org_id: &str, id: &str) -> Result<Sensor, ApiError> {
    state
        .store
        .sensor(org_id, id)
        .await?
        .ok_or_else(|| ApiError::not_found("sensor", id))
}

/// Whitespace as the document's patterns count it (ECMAScript's `\s`).
fn is_schema_space(c: char) -> bool {
    matches!(
        c,
        '\u{9}'..='\u{d}'
            | ' '
            | '\u{a0}'
            | '\u{1680}'
            | '\u{2000}'..='\u{200a}'
            | '\u{2028}'
            | '\u{2029}'
            | '\u{202f}'
            | '\u{205f}'
            | '\u{3000}'
            | '\u{feff}'
    )
}

/// A name as the document's schema takes it: 1 to `max` characters (code points), not only
/// whitespace; kept without the whitespace around it.
pub fn check_display_name<'a>(field: &str, text: &'a str, max: usize) -> Result<&'a str, ApiError> {
    if text.chars().count() > max || text.chars().all(is_schema_space) {
        return Err(ApiError::Unprocessable(format!(
            "{field}: must be 1 to {max} characters, not only spaces"
        )));
    }
    Ok(text.trim_matches(is_schema_space))
}

/// A made resource's answer: its status, `Location` (the path to read it back) and view.
pub type Created<T> = (
    axum::http::StatusCode,
    [(axum::http::HeaderName, String); 1],
    axum::Json<T>,
);

/// `201 Created` (or `status`) with `Location: location`.
pub fn created<T>(status: axum::http::StatusCode, location: String, view: T) -> Created<T> {
    (
        status,
        [(axum::http::header::LOCATION, location)],
        axum::Json(view),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_count_characters_and_spaces_as_the_schema_does() {
        assert_eq!(
            check_display_name("name", "  block 7 ", 200).unwrap(),
            "block 7"
        );
        assert!(check_display_name("name", " \u{3000}\u{feff}", 200).is_err());
        // NEL is not a space for the schema's \S: a name of it alone is valid there
        assert_eq!(check_display_name("name", "\u{85}", 200).unwrap(), "\u{85}");
        assert!(check_display_name("name", &"é".repeat(200), 200).is_ok());
        assert!(check_display_name("name", &"é".repeat(201), 200).is_err());
    }
}
