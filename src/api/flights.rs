//! Flights: what was flown, when, with which sensor, and its files and jobs.

use super::error::Path;
use super::error::{ApiError, Json};
use super::lists::{CURSOR_DOC, LIMIT_DOC, List, QueryParams};
use super::own::{
    FileView, FlightView, JobView, check_display_name, file_view, flight_view, job_view,
    own_flight, own_sensor,
};
use super::time::parse_ms;
use super::{AppState, Auth, St};
use crate::geodesy::crs::{Crs, CrsSpec};
use crate::store::{FlightFilter, FlightOrder};
use axum::Router;
use axum::http::StatusCode;
use axum::routing::{get, post};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/v1/flights", post(create_flight).get(list_flights))
        .route("/v1/flights/{id}", get(get_flight).delete(delete_flight))
        .route("/v1/flights/{id}/track", get(get_track))
}

#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewFlight {
    /// 1 to 200 characters, not only spaces.
    #[schema(min_length = 1, max_length = 200, pattern = r"\S")]
    pub name: String,
    /// A sensor of the organisation (404 when there is none of this id).
    #[schema(min_length = 1, max_length = 200)]
    pub sensor_id: String,
    /// When it was flown (RFC 3339); chooses the calibration set valid then.
    #[schema(format = DateTime)]
    pub flown_at: String,
    /// `auto` (UTM of the flight's mean longitude) or `EPSG:N` of a projected CRS in metres
    /// in the embedded EPSG table (422 for any other); default `auto`.
    #[schema(pattern = r"^(auto|EPSG:[1-9][0-9]{0,5})$")]
    pub crs: Option<String>,
}

#[derive(Serialize, ToSchema)]
pub struct FlightDetail {
    #[serde(flatten)]
    pub flight: FlightView,
    pub files: Vec<FileView>,
    pub jobs: Vec<JobView>,
}

/// `auto` or a supported EPSG code, in its stored form.
pub fn check_crs(field: &str, text: &str) -> Result<String, ApiError> {
    let digits = text.strip_prefix("EPSG:").unwrap_or("");
    let well_formed = text == "auto"
        || (!digits.is_empty()
            && digits.len() <= 6
            && !digits.starts_with('0')
            && digits.bytes().all(|b| b.is_ascii_digit()));
    if !well_formed {
        return Err(ApiError::Unprocessable(format!(
            "{field}: {text:?} is neither `auto` nor `EPSG:N`"
        )));
    }
    let spec: CrsSpec = text
        .parse()
        .map_err(|e| ApiError::Unprocessable(format!("{field}: {e}")))?;
    if let CrsSpec::Epsg(code) = spec {
        Crs::from_epsg(code).map_err(|e| ApiError::Unprocessable(format!("{field}: {e}")))?;
    }
    Ok(spec.to_string())
}

#[utoipa::path(post, path = "/v1/flights", request_body = NewFlight, tag = "flights",
    responses((status = 201, body = FlightView), (status = 422, body = super::error::Problem)))]
pub async fn create_flight(
    state: St,
    Auth(org): Auth,
    Json(body): Json<NewFlight>,
) -> Result<super::own::Created<FlightView>, ApiError> {
    let name = check_display_name("name", &body.name, 200)?;
    let sensor = match own_sensor(&state, &org.id, &body.sensor_id).await {
        Ok(s) => s,
        Err(ApiError::NotFound(m)) => {
            return Err(ApiError::NotFound(format!("sensor_id: {m}")));
        }
        Err(e) => return Err(e),
    };
    let flown_at =
        parse_ms(&body.flown_at).map_err(|e| ApiError::Unprocessable(format!("flown_at: {e}")))?;
    let crs = check_crs("crs", body.crs.as_deref().unwrap_or("auto"))?;
    let flight = state
        .store
        .create_flight(&org.id, &sensor.id, name, flown_at, &crs)
        .await?;
    Ok(super::own::created(
        StatusCode::CREATED,
        format!("/v1/flights/{}", flight.id),
        flight_view(&flight),
    ))
}

/// The orders a list of flights can be in.
pub const FLIGHT_ORDERS: [&str; 4] = ["flown_at", "-flown_at", "created_at", "-created_at"];

#[utoipa::path(get, path = "/v1/flights", tag = "flights",
    params(("sensor_id" = Option<String>, Query, min_length = 1, max_length = 200, description = "flights of this sensor"),
           ("flown_from" = Option<String>, Query, format = DateTime, description = "flown at or after (RFC 3339)"),
           ("flown_to" = Option<String>, Query, format = DateTime, description = "flown before (RFC 3339)"),
           ("q" = Option<String>, Query, min_length = 1, max_length = 200, description = "the name contains this, case-insensitively"),
           ("order" = Option<FlightOrderParam>, Query, description = "`-` for descending; default `flown_at`"),
           ("limit" = Option<i64>, Query, minimum = 1, maximum = 1000, description = LIMIT_DOC),
           ("cursor" = Option<String>, Query, description = CURSOR_DOC)),
    responses((status = 200, body = List<FlightView>)))]
pub async fn list_flights(
    state: St,
    Auth(org): Auth,
    q: QueryParams,
) -> Result<Json<List<FlightView>>, ApiError> {
    q.only(&[
        "sensor_id",
        "flown_from",
        "flown_to",
        "q",
        "order",
        "limit",
        "cursor",
    ])?;
    let order = q.one("order")?.unwrap_or("flown_at");
    if !FLIGHT_ORDERS.contains(&order) {
        return Err(ApiError::BadRequest(format!(
            "query parameter order: {order:?} is not one of {}",
            FLIGHT_ORDERS.join(", ")
        )));
    }
    let descending = order.starts_with('-');
    let by = if order.ends_with("flown_at") {
        FlightOrder::FlownAt
    } else {
        FlightOrder::CreatedAt
    };
    let filter = FlightFilter {
        sensor_id: q.text("sensor_id", 200)?,
        flown_from: q.time("flown_from")?,
        flown_to: q.time("flown_to")?,
        name_contains: q.text("q", 200)?,
    };
    let page = q.page(order, descending)?;
    let flights = state
        .store
        .list_flights(&org.id, &filter, by, &page)
        .await?;
    Ok(Json(q.list(order, flights, flight_view)))
}

/// `order` of `GET /v1/flights`.
#[derive(Serialize, ToSchema)]
pub enum FlightOrderParam {
    #[serde(rename = "flown_at")]
    FlownAt,
    #[serde(rename = "-flown_at")]
    FlownAtDesc,
    #[serde(rename = "created_at")]
    CreatedAt,
    #[serde(rename = "-created_at")]
    CreatedAtDesc,
}

#[utoipa::path(get, path = "/v1/flights/{id}", tag = "flights", params(("id" = String, Path)),
    responses((status = 200, description = "the flight with its files and jobs", body = FlightDetail),
              (status = 404, body = super::error::Problem)))]
pub async fn get_flight(
    state: St,
    Auth(org): Auth,
    Path(id): Path<String>,
) -> Result<Json<FlightDetail>, ApiError> {
    let flight = own_flight(&state, &org.id, &id).await?;
    let files = state.store.files(&flight.id).await?;
    let jobs = state.store.jobs_of_flight(&flight.id).await?;
    Ok(Json(FlightDetail {
        flight: flight_view(&flight),
        files: files.iter().map(file_view).collect(),
        jobs: jobs.iter().map(job_view).collect(),
    }))
}

#[utoipa::path(delete, path = "/v1/flights/{id}", tag = "flights", params(("id" = String, Path)),
    responses((status = 204, description = "deleted with its files, jobs and artifacts"),
              (status = 404, body = super::error::Problem),
              (status = 409, description = "a job of the flight is queued or running", body = super::error::Problem)))]
pub async fn delete_flight(
    state: St,
    Auth(org): Auth,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    if state.store.delete_flight(&org.id, &id).await? {
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::not_found("flight", &id))
    }
}

/// Samples a track gives by default, and at most.
const TRACK_POINTS_DEFAULT: usize = 2000;
const TRACK_POINTS_MAX: usize = 10_000;

/// A flight's trajectory thinned to a few samples evenly spaced in time, in the flight's
/// projected CRS: what a map draws the flight path and the lines' footprints from.
#[derive(Serialize, ToSchema)]
pub struct TrackView {
    /// The trajectory file read.
    pub file: String,
    /// The CRS of `e_m` and `n_m` (`EPSG:n`): the flight's, `auto` resolved as the jobs
    /// resolve it (the UTM zone of the mean position, or the CRS of the flight's LAS lines).
    pub crs: String,
    /// Records in the file.
    pub records: u64,
    /// The samples' times, GPS seconds of week as in the trajectory.
    pub time_s: Vec<f64>,
    /// Easting and northing (m).
    pub e_m: Vec<f64>,
    pub n_m: Vec<f64>,
    /// Ellipsoidal height (m).
    pub h_m: Vec<f64>,
    /// True heading, clockwise from geodetic north (deg).
    pub heading_deg: Vec<f64>,
}

#[utoipa::path(get, path = "/v1/flights/{id}/track", tag = "flights",
    params(("id" = String, Path),
           ("points" = Option<i64>, Query, minimum = 2, maximum = 10000, description = "samples at most, evenly spaced in time (default 2000; the last record is added)")),
    responses((status = 200, description = "the flight's trajectory, thinned and projected", body = TrackView),
              (status = 404, description = "no such flight, or it has no trajectory yet", body = super::error::Problem),
              (status = 422, description = "the trajectory's positions cannot be projected in the flight's CRS", body = super::error::Problem)))]
pub async fn get_track(
    state: St,
    Auth(org): Auth,
    Path(id): Path<String>,
    q: QueryParams,
) -> Result<Json<TrackView>, ApiError> {
    q.only(&["points"])?;
    let points = match q.one("points")? {
        None => TRACK_POINTS_DEFAULT,
        Some(v) => match v.parse::<usize>() {
            Ok(n) if (2..=TRACK_POINTS_MAX).contains(&n) => n,
            _ => {
                return Err(ApiError::BadRequest(format!(
                    "query parameter points: must be an integer from 2 to {TRACK_POINTS_MAX}, not {v:?}"
                )));
            }
        },
    };
    let flight = own_flight(&state, &org.id, &id).await?;
    let files = state.store.files(&flight.id).await?;
    let Some(traj) = files.iter().find(|f| f.kind == "trajectory") else {
        return Err(ApiError::NotFound(format!(
            "flight {id} has no trajectory file yet"
        )));
    };
    let text_options = match traj.trajectory_columns.as_deref() {
        Some(c) => Some(
            c.parse::<crate::formats::trajtext::TrajTextOptions>()
                .map_err(|e| ApiError::Internal(format!("stored column map {c:?}: {e}")))?,
        ),
        None => None,
    };
    let span = |k: &str| traj.summary.get(k).and_then(|v| v.as_f64());
    let step_s = match (span("start_s"), span("end_s")) {
        (Some(a), Some(b)) if b > a => (b - a) / (points - 1) as f64,
        _ => 0.0,
    };
    // delivered LAS lines bring their CRS, which `auto` takes as the jobs do
    let las_epsg = files
        .iter()
        .filter(|f| f.kind == "scan")
        .find_map(|f| f.summary.get("crs_epsg").and_then(|v| v.as_u64()))
        .and_then(|c| u16::try_from(c).ok());
    let spec = flight
        .crs
        .parse::<CrsSpec>()
        .map_err(|e| ApiError::Internal(format!("the flight's crs: {e}")))?;
    let spec = match (spec, las_epsg) {
        (CrsSpec::Auto, Some(code)) => CrsSpec::Epsg(crate::geodesy::crs::EpsgCode(code)),
        (s, _) => s,
    };
    let path = state.store.path(&traj.path);
    let file = traj.name.clone();
    let track = tokio::task::spawn_blocking(move || {
        thin_track(&path, text_options.as_ref(), step_s, points, spec)
    })
    .await
    .map_err(|e| ApiError::Internal(format!("track reader: {e}")))?
    .map_err(|e| match e {
        TrackError::Read(e) => ApiError::Internal(format!("reading {file}: {e}")),
        TrackError::Project(e) => ApiError::Unprocessable(format!(
            "{file} cannot be drawn in the flight's crs {}: {e}",
            flight.crs
        )),
    })?;
    Ok(Json(TrackView {
        file: traj.name.clone(),
        ..track
    }))
}

/// Why a track could not be made: the file did not read (it validated when it was uploaded,
/// so this is the service's fault), or its positions have no place in the flight's CRS.
enum TrackError {
    Read(String),
    Project(String),
}

/// Reads the trajectory once, keeping a sample every `step_s` seconds (at most `points`) and
/// the last, then projects them.
fn thin_track(
    path: &std::path::Path,
    text_options: Option<&crate::formats::trajtext::TrajTextOptions>,
    step_s: f64,
    points: usize,
    spec: CrsSpec,
) -> Result<TrackView, TrackError> {
    use crate::formats::trajectory_file::TrajectoryReader;
    let read = |e: crate::formats::FormatError| TrackError::Read(e.to_string());
    let mut reader = TrajectoryReader::open(path, text_options).map_err(read)?;
    let mut chunk = Vec::new();
    let mut kept = Vec::with_capacity(points + 1);
    let mut last = None;
    let mut next_s = f64::NEG_INFINITY;
    let mut records = 0u64;
    while reader.read_chunk(&mut chunk, 100_000).map_err(read)? > 0 {
        records += chunk.len() as u64;
        for s in &chunk {
            if s.time_s >= next_s && kept.len() < points {
                kept.push(*s);
                next_s = s.time_s + step_s;
            }
        }
        last = chunk.last().copied();
    }
    if let Some(l) = last
        && kept.last().map(|k| k.time_s) != Some(l.time_s)
    {
        kept.push(l);
    }
    if kept.is_empty() {
        return Err(TrackError::Read("no trajectory records".into()));
    }
    let (lat_deg, lon_deg) = crate::trajectory::mean_lat_lon_deg(&kept);
    let crs =
        Crs::resolve(spec, lat_deg, lon_deg).map_err(|e| TrackError::Project(e.to_string()))?;
    let mut view = TrackView {
        file: String::new(),
        crs: crs.label(),
        records,
        time_s: Vec::with_capacity(kept.len()),
        e_m: Vec::with_capacity(kept.len()),
        n_m: Vec::with_capacity(kept.len()),
        h_m: Vec::with_capacity(kept.len()),
        heading_deg: Vec::with_capacity(kept.len()),
    };
    for s in &kept {
        let (e_m, n_m) = crs
            .project(s.lat_rad, s.lon_rad)
            .map_err(|e| TrackError::Project(e.to_string()))?;
        if !(e_m.is_finite() && n_m.is_finite()) {
            return Err(TrackError::Project(format!(
                "the position at {} s has no easting and northing there",
                s.time_s
            )));
        }
        view.time_s.push(s.time_s);
        view.e_m.push(e_m);
        view.n_m.push(n_m);
        view.h_m.push(s.h_m);
        view.heading_deg.push(s.heading_rad.to_degrees());
    }
    Ok(view)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::sbet::{SbetRecord, write_sbet_to};

    /// A straight line north at 10 m/s from 45 N 9 E, one record every 0.1 s for 100 s.
    fn line_north(path: &std::path::Path) {
        let records: Vec<SbetRecord> = (0..1001)
            .map(|i| SbetRecord {
                time_s: 300_000.0 + i as f64 * 0.1,
                lat_rad: (45.0f64).to_radians() + (i as f64 * 1.0) / 6_367_000.0,
                lon_rad: (9.0f64).to_radians(),
                alt_m: 1000.0,
                ..Default::default()
            })
            .collect();
        let file = std::fs::File::create(path).unwrap_or_else(|e| panic!("{e}"));
        write_sbet_to(std::io::BufWriter::new(file), &records).unwrap_or_else(|e| panic!("{e}"));
    }

    #[test]
    fn a_track_keeps_evenly_spaced_samples_and_the_last_in_the_utm_zone_of_auto() {
        let dir = std::env::temp_dir().join(format!("lidarmill-track-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{e}"));
        let path = dir.join("line.sbet");
        line_north(&path);
        let Ok(track) = thin_track(&path, None, 100.0 / 9.0, 10, CrsSpec::Auto) else {
            panic!("the track of a valid SBET")
        };
        std::fs::remove_dir_all(&dir).ok();
        assert_eq!(track.crs, "EPSG:32632");
        assert_eq!(track.records, 1001);
        assert_eq!(track.time_s.len(), 10);
        assert_eq!(track.time_s.first(), Some(&300_000.0));
        assert!(
            (track.time_s[9] - 300_100.0).abs() < 1e-6,
            "{:?}",
            track.time_s
        );
        // 9 E is the zone's central meridian: easting 500 km all along, northing growing 1 m a record
        for e in &track.e_m {
            assert!((e - 500_000.0).abs() < 0.01, "{e}");
        }
        let north_m = track.n_m[9] - track.n_m[0];
        assert!((north_m - 1000.0).abs() < 5.0, "{north_m}");
    }
}
