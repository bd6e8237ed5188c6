//! Sensors and their calibration sets; reprocessing a sensor's flights.

use super::error::Path;
use super::error::{ApiError, Json};
use super::jobs::enqueue;
use super::lists::{CURSOR_DOC, LIMIT_DOC, List, QueryParams};
use super::own::{JobView, check_display_name, own_sensor};
use super::time::{format_ms, parse_ms};
use super::{AppState, Auth, St};
use crate::formats::calibration::CalibrationFile;
use crate::formats::sensor::{BoresightDeg, SensorConfig};
use crate::store::{CalibrationSet, NewCalibration, NewJob, Sensor};
use axum::Router;
use axum::http::StatusCode;
use axum::routing::{get, post};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use utoipa::ToSchema;

pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/v1/sensors", post(create_sensor).get(list_sensors))
        .route("/v1/sensors/{id}", get(get_sensor))
        .route(
            "/v1/sensors/{id}/calibrations",
            post(create_calibration).get(list_calibrations),
        )
        .route(
            "/v1/sensors/{id}/calibrations/{version}",
            get(get_calibration),
        )
        .route("/v1/sensors/{id}/reprocess", post(reprocess))
}

/// Roll, pitch, heading (degrees).
#[derive(Clone, Debug, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Angles {
    #[schema(minimum = -45, maximum = 45)]
    pub roll: f64,
    #[schema(minimum = -45, maximum = 45)]
    pub pitch: f64,
    #[schema(minimum = -45, maximum = 45)]
    pub heading: f64,
}

/// One sigma per angle (degrees).
#[derive(Clone, Debug, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Sigmas {
    #[schema(minimum = 0)]
    pub roll: f64,
    #[schema(minimum = 0)]
    pub pitch: f64,
    #[schema(minimum = 0)]
    pub heading: f64,
}

#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewSensor {
    /// Unique within the organisation; 1 to 200 characters, not only spaces.
    #[schema(min_length = 1, max_length = 200, pattern = r"\S")]
    pub name: String,
    /// A sensor.json object (docs/conventions.md); its calibration values become set 1.
    #[schema(value_type = SensorConfigSchema)]
    pub config: Value,
    /// From when set 1 applies (RFC 3339); default 1970-01-01T00:00:00Z.
    #[schema(format = DateTime)]
    pub valid_from: Option<String>,
}

/// The schema of a sensor.json object (written out in `api::contract`).
#[derive(ToSchema)]
pub struct SensorConfigSchema {}

#[derive(Serialize, ToSchema)]
pub struct SensorView {
    pub id: String,
    pub name: String,
    #[schema(value_type = Object)]
    pub config: Value,
    pub created_at: String,
    /// The newest calibration set.
    pub calibration: Option<CalibrationView>,
}

/// One immutable version of a sensor's calibration.
#[derive(Serialize, ToSchema)]
pub struct CalibrationView {
    pub version: i64,
    pub valid_from: String,
    pub boresight_deg: Angles,
    pub sigma_deg: Option<Sigmas>,
    pub lever_arm_m: Option<[f64; 3]>,
    pub range_offset_m: Option<f64>,
    pub scan_angle_scale: Option<f64>,
    pub scan_angle_offset_deg: Option<f64>,
    pub time_offset_s: Option<f64>,
    /// How the values came about: `sensor configuration`, `manual`, `planes`, `targets`.
    pub method: String,
    /// `sensor` (the sensor's configuration), `manual` or `job`.
    pub source: String,
    /// The job that estimated it.
    pub source_job_id: Option<String>,
    pub note: Option<String>,
    pub created_at: String,
    /// The whole calibration.json (sigmas, correlations, residuals).
    #[schema(value_type = Object)]
    pub calibration: Value,
}

#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewCalibrationSet {
    pub boresight_deg: Angles,
    /// Body frame x, y, z (m), each under 10 m and the length under 10 m. Values left out
    /// are the sensor configuration's.
    #[schema(min_items = 3, max_items = 3, value_type = Option<Vec<f64>>)]
    pub lever_arm_m: Option<[f64; 3]>,
    #[schema(exclusive_minimum = -100, exclusive_maximum = 100)]
    pub range_offset_m: Option<f64>,
    #[schema(exclusive_minimum = 0.5, exclusive_maximum = 1.5)]
    pub scan_angle_scale: Option<f64>,
    #[schema(minimum = -45, maximum = 45)]
    pub scan_angle_offset_deg: Option<f64>,
    pub time_offset_s: Option<f64>,
    pub sigma_deg: Option<Sigmas>,
    /// From when it applies (RFC 3339).
    #[schema(format = DateTime)]
    pub valid_from: String,
    #[schema(max_length = 2000)]
    pub note: Option<String>,
}

#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ReprocessRequest {
    /// Flights flown at or after this time (RFC 3339)...
    #[schema(format = DateTime)]
    pub from: String,
    /// ...and before this one.
    #[schema(format = DateTime)]
    pub to: String,
    /// The set to use; default: for each flight the set valid at its flight time.
    #[serde(default, deserialize_with = "super::de::opt_int")]
    #[schema(minimum = 1, maximum = 2147483647)]
    pub calibration_version: Option<i64>,
    #[schema(pattern = "^https?://", max_length = 2000)]
    pub callback_url: Option<String>,
}

#[derive(Serialize, ToSchema)]
pub struct ReprocessView {
    pub jobs: Vec<JobView>,
}

impl From<&BoresightDeg> for Angles {
    fn from(b: &BoresightDeg) -> Self {
        Angles {
            roll: b.roll,
            pitch: b.pitch,
            heading: b.heading,
        }
    }
}

/// The stored set as the API shows it; its values are read as the calibration.json they are.
pub fn calibration_view(c: &CalibrationSet) -> Result<CalibrationView, ApiError> {
    let cal: CalibrationFile = serde_json::from_value(c.calibration.clone()).map_err(|e| {
        ApiError::Internal(format!(
            "calibration set {} of sensor {} is not a calibration.json: {e}",
            c.version, c.sensor_id
        ))
    })?;
    Ok(CalibrationView {
        version: c.version,
        valid_from: format_ms(c.valid_from),
        boresight_deg: Angles::from(&cal.boresight_deg),
        sigma_deg: cal.sigma_deg.as_ref().map(|s| Sigmas {
            roll: s.roll,
            pitch: s.pitch,
            heading: s.heading,
        }),
        lever_arm_m: cal.lever_arm_m,
        range_offset_m: cal.range_offset_m,
        scan_angle_scale: cal.scan_angle_scale,
        scan_angle_offset_deg: cal.scan_angle_offset_deg,
        time_offset_s: cal.time_offset_s,
        method: cal.method,
        source: c.source.clone(),
        source_job_id: c.source_job_id.clone(),
        note: c.note.clone(),
        created_at: format_ms(c.created_at),
        calibration: c.calibration.clone(),
    })
}

async fn sensor_view(state: &AppState, s: &Sensor) -> Result<SensorView, ApiError> {
    let latest = state.store.calibrations(&s.id).await?.pop();
    Ok(SensorView {
        id: s.id.clone(),
        name: s.name.clone(),
        config: s.config.clone(),
        created_at: format_ms(s.created_at),
        calibration: latest.as_ref().map(calibration_view).transpose()?,
    })
}

/// The calibration set of a sensor's configuration.
pub fn calibration_of_config(config: &SensorConfig) -> Value {
    json!({
        "method": "sensor configuration",
        "boresight_deg": config.boresight_deg,
        "lever_arm_m": config.lever_arm_m,
        "range_offset_m": config.range_offset_m,
        "scan_angle_scale": config.scan_angle_scale,
        "scan_angle_offset_deg": config.scan_angle_offset_deg,
        "time_offset_s": config.time_offset_s,
    })
}

#[utoipa::path(post, path = "/v1/sensors", request_body = NewSensor, tag = "sensors",
    responses((status = 201, body = SensorView), (status = 409, body = super::error::Problem),
              (status = 422, description = "the configuration is invalid", body = super::error::Problem)))]
pub async fn create_sensor(
    state: St,
    Auth(org): Auth,
    Json(body): Json<NewSensor>,
) -> Result<super::own::Created<SensorView>, ApiError> {
    let name = check_display_name("name", &body.name, 200)?;
    if !body.config.is_object() {
        return Err(ApiError::Unprocessable(
            "config: must be a sensor.json object".into(),
        ));
    }
    let config = SensorConfig::from_json_str("config", &body.config.to_string())
        .map_err(|e| ApiError::Unprocessable(e.to_string()))?;
    let valid_from = match &body.valid_from {
        Some(t) => parse_ms(t).map_err(|e| ApiError::Unprocessable(format!("valid_from: {e}")))?,
        None => 0,
    };
    let first = NewCalibration {
        valid_from,
        calibration: calibration_of_config(&config),
        source: "sensor".into(),
        source_job_id: None,
        note: Some("the sensor configuration's values".into()),
    };
    let Some(sensor) = state
        .store
        .create_sensor(&org.id, name, &body.config, &first)
        .await?
    else {
        return Err(ApiError::Conflict(format!(
            "the organisation already has a sensor named {name:?}"
        )));
    };
    Ok(super::own::created(
        StatusCode::CREATED,
        format!("/v1/sensors/{}", sensor.id),
        sensor_view(&state, &sensor).await?,
    ))
}

#[utoipa::path(get, path = "/v1/sensors", tag = "sensors",
    params(("limit" = Option<i64>, Query, minimum = 1, maximum = 1000, description = LIMIT_DOC),
           ("cursor" = Option<String>, Query, description = CURSOR_DOC)),
    responses((status = 200, description = "the organisation's sensors, oldest first", body = List<SensorView>)))]
pub async fn list_sensors(
    state: St,
    Auth(org): Auth,
    q: QueryParams,
) -> Result<Json<List<SensorView>>, ApiError> {
    q.only(&["limit", "cursor"])?;
    let page = q.page("created_at", false)?;
    let sensors = state.store.list_sensors(&org.id, &page).await?;
    let mut views = Vec::with_capacity(sensors.items.len());
    for s in &sensors.items {
        views.push(sensor_view(&state, s).await?);
    }
    let mut list = q.list("created_at", sensors, |_| ());
    Ok(Json(List {
        items: views,
        next_cursor: list.next_cursor.take(),
        next: list.next.take(),
    }))
}

#[utoipa::path(get, path = "/v1/sensors/{id}", tag = "sensors",
    params(("id" = String, Path)),
    responses((status = 200, body = SensorView), (status = 404, body = super::error::Problem)))]
pub async fn get_sensor(
    state: St,
    Auth(org): Auth,
    Path(id): Path<String>,
) -> Result<Json<SensorView>, ApiError> {
    let s = own_sensor(&state, &org.id, &id).await?;
    Ok(Json(sensor_view(&state, &s).await?))
}

#[utoipa::path(post, path = "/v1/sensors/{id}/calibrations", tag = "sensors",
    params(("id" = String, Path)), request_body = NewCalibrationSet,
    responses((status = 201, body = CalibrationView), (status = 404, body = super::error::Problem),
              (status = 422, body = super::error::Problem)))]
pub async fn create_calibration(
    state: St,
    Auth(org): Auth,
    Path(id): Path<String>,
    Json(body): Json<NewCalibrationSet>,
) -> Result<super::own::Created<CalibrationView>, ApiError> {
    let sensor = own_sensor(&state, &org.id, &id).await?;
    if body.note.as_ref().is_some_and(|n| n.chars().count() > 2000) {
        return Err(ApiError::Unprocessable(
            "note: must be at most 2000 characters".into(),
        ));
    }
    let valid_from = parse_ms(&body.valid_from)
        .map_err(|e| ApiError::Unprocessable(format!("valid_from: {e}")))?;
    let deg = |a: &Angles| BoresightDeg {
        roll: a.roll,
        pitch: a.pitch,
        heading: a.heading,
    };
    let cal = CalibrationFile {
        method: "manual".into(),
        boresight_deg: deg(&body.boresight_deg),
        sigma_deg: body.sigma_deg.as_ref().map(|s| BoresightDeg {
            roll: s.roll,
            pitch: s.pitch,
            heading: s.heading,
        }),
        correlation: None,
        lever_arm_m: body.lever_arm_m,
        lever_arm_sigma_m: None,
        range_offset_m: body.range_offset_m,
        range_offset_sigma_m: None,
        scan_angle_scale: body.scan_angle_scale,
        scan_angle_offset_deg: body.scan_angle_offset_deg,
        time_offset_s: body.time_offset_s,
        observations: None,
        iterations: None,
        residual_rmse_m: None,
        extra: Default::default(),
    };
    cal.validate("body")
        .map_err(|e| ApiError::Unprocessable(e.to_string()))?;
    let cal = serde_json::to_value(&cal).map_err(|e| ApiError::Internal(e.to_string()))?;
    let set = state
        .store
        .add_calibration(
            &sensor.id,
            &NewCalibration {
                valid_from,
                calibration: cal,
                source: "manual".into(),
                source_job_id: None,
                note: body.note.clone(),
            },
        )
        .await?;
    Ok(super::own::created(
        StatusCode::CREATED,
        format!("/v1/sensors/{}/calibrations/{}", sensor.id, set.version),
        calibration_view(&set)?,
    ))
}

#[utoipa::path(get, path = "/v1/sensors/{id}/calibrations", tag = "sensors",
    params(("id" = String, Path),
           ("limit" = Option<i64>, Query, minimum = 1, maximum = 1000, description = LIMIT_DOC),
           ("cursor" = Option<String>, Query, description = CURSOR_DOC)),
    responses((status = 200, description = "the history, oldest first", body = List<CalibrationView>)))]
pub async fn list_calibrations(
    state: St,
    Auth(org): Auth,
    Path(id): Path<String>,
    q: QueryParams,
) -> Result<Json<List<CalibrationView>>, ApiError> {
    q.only(&["limit", "cursor"])?;
    let sensor = own_sensor(&state, &org.id, &id).await?;
    let page = q.page("version", false)?;
    let sets = state.store.list_calibrations(&sensor.id, &page).await?;
    let views = sets
        .items
        .iter()
        .map(calibration_view)
        .collect::<Result<Vec<_>, _>>()?;
    let mut list = q.list("version", sets, |_| ());
    Ok(Json(List {
        items: views,
        next_cursor: list.next_cursor.take(),
        next: list.next.take(),
    }))
}

#[utoipa::path(get, path = "/v1/sensors/{id}/calibrations/{version}", tag = "sensors",
    params(("id" = String, Path), ("version" = i64, Path)),
    responses((status = 200, body = CalibrationView), (status = 404, body = super::error::Problem)))]
pub async fn get_calibration(
    state: St,
    Auth(org): Auth,
    Path((id, version)): Path<(String, String)>,
) -> Result<Json<CalibrationView>, ApiError> {
    let sensor = own_sensor(&state, &org.id, &id).await?;
    let v: i64 = version
        .parse()
        .map_err(|_| ApiError::not_found("calibration set", &version))?;
    let set = state
        .store
        .calibration(&sensor.id, v)
        .await?
        .ok_or_else(|| ApiError::not_found("calibration set", &version))?;
    Ok(Json(calibration_view(&set)?))
}

#[utoipa::path(post, path = "/v1/sensors/{id}/reprocess", tag = "sensors",
    params(("id" = String, Path)), request_body = ReprocessRequest,
    responses((status = 202, description = "a georeference job queued per flight", body = ReprocessView),
              (status = 404, body = super::error::Problem), (status = 422, body = super::error::Problem)))]
pub async fn reprocess(
    state: St,
    Auth(org): Auth,
    Path(id): Path<String>,
    Json(body): Json<ReprocessRequest>,
) -> Result<(StatusCode, Json<ReprocessView>), ApiError> {
    let sensor = own_sensor(&state, &org.id, &id).await?;
    let from = parse_ms(&body.from).map_err(|e| ApiError::Unprocessable(format!("from: {e}")))?;
    let to = parse_ms(&body.to).map_err(|e| ApiError::Unprocessable(format!("to: {e}")))?;
    if to <= from {
        return Err(ApiError::Unprocessable("to: must be after from".into()));
    }
    if let Some(url) = &body.callback_url {
        super::jobs::check_callback_url(&state, url).await?;
    }
    if let Some(v) = body.calibration_version
        && state.store.calibration(&sensor.id, v).await?.is_none()
    {
        return Err(ApiError::Unprocessable(format!(
            "calibration_version: the sensor has no version {v}"
        )));
    }
    let mut jobs = Vec::new();
    for flight in state.store.flights_of_sensor(&sensor.id, from, to).await? {
        let mut params = json!({});
        if let Some(v) = body.calibration_version {
            params["calibration_version"] = json!(v);
        }
        let new = NewJob {
            flight_id: flight.id.clone(),
            job_type: "georeference".into(),
            params,
            callback_url: body.callback_url.clone(),
            idempotency_key: None,
            max_attempts: super::jobs::DEFAULT_MAX_ATTEMPTS,
        };
        let (job, _) = enqueue(&state, &org, &flight, new).await?;
        jobs.push(job);
    }
    Ok((StatusCode::ACCEPTED, Json(ReprocessView { jobs })))
}
