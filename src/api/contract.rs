//! The finishing of the OpenAPI document: what every operation can answer besides its own
//! results, written once here instead of on every handler.
//!
//! Each operation gets the error answers its position allows, every one
//! `application/problem+json` with the `Problem` schema: `400` (a query, path or header that
//! does not parse), `401`/`403`/`429` (an operation that needs a key: none or an unknown one,
//! a key whose scope does not allow it, over the key's rate), `404` (a path with ids), `413`,
//! `415` and `422` (an operation with a JSON body: too large, not JSON, JSON that does not fit
//! or is refused), `503` (every operation: the database away, the request over its time, the
//! service at its concurrency limit), `507` (every operation that writes: the disk is full).
//! Error answers the handlers declare themselves (`409`,
//! `416`, ...) keep their descriptions and get the same media type.

use serde_json::{Map, Value, json};

const PROBLEM_REF: &str = "#/components/schemas/Problem";
const METHODS: [&str; 8] = [
    "get", "put", "post", "delete", "patch", "head", "options", "trace",
];

fn problem_content() -> Value {
    json!({"application/problem+json": {"schema": {"$ref": PROBLEM_REF}}})
}

/// A response that names the `Problem` schema under any media type.
fn is_problem(resp: &Value) -> bool {
    resp.get("content")
        .and_then(Value::as_object)
        .is_some_and(|c| {
            c.values()
                .any(|m| m.pointer("/schema/$ref").and_then(Value::as_str) == Some(PROBLEM_REF))
        })
}

fn add(responses: &mut Map<String, Value>, status: &str, description: &str) {
    responses
        .entry(status.to_string())
        .or_insert_with(|| json!({"description": description}));
}

/// A number in `(low, high)`.
fn open_range(low: f64, high: f64) -> Value {
    json!({"type": "number", "exclusiveMinimum": low, "exclusiveMaximum": high})
}

/// A number in `[low, high]`.
fn closed_range(low: f64, high: f64) -> Value {
    json!({"type": "number", "minimum": low, "maximum": high})
}

fn sigma() -> Value {
    json!({"type": "number", "minimum": 0})
}

/// `sensor.json`, as `formats::sensor::SensorConfig` reads and validates it. The lever arm's
/// length must also be under 10 m, which JSON Schema cannot say.
fn sensor_config_schema() -> Value {
    let budget: Map<String, Value> = [
        "range_m",
        "scan_angle_deg",
        "gnss_horizontal_m",
        "gnss_vertical_m",
        "roll_pitch_deg",
        "heading_deg",
        "boresight_deg",
        "beam_divergence_mrad",
    ]
    .iter()
    .map(|k| (k.to_string(), sigma()))
    .collect();
    json!({
        "type": "object",
        "description": "A sensor.json object: the sensor's configuration and its calibration (docs/conventions.md).",
        "required": ["name", "lever_arm_m", "boresight_deg", "range_offset_m", "scanner"],
        "properties": {
            "name": {"type": "string"},
            "lever_arm_m": {
                "type": "array", "minItems": 3, "maxItems": 3, "items": open_range(-10.0, 10.0),
                "description": "body frame x forward, y right, z down (m), IMU centre to scanner origin; length under 10 m"
            },
            "boresight_deg": {
                "type": "object", "additionalProperties": false,
                "required": ["roll", "pitch", "heading"],
                "properties": {
                    "roll": closed_range(-45.0, 45.0),
                    "pitch": closed_range(-45.0, 45.0),
                    "heading": closed_range(-45.0, 45.0)
                }
            },
            "range_offset_m": open_range(-100.0, 100.0),
            "scan_angle_scale": open_range(0.5, 1.5),
            "scan_angle_offset_deg": closed_range(-45.0, 45.0),
            "time_offset_s": {"type": "number"},
            "scanner": {
                "type": "object", "additionalProperties": false,
                "required": ["pattern", "fov_deg", "pulse_rate_hz", "scan_rate_hz"],
                "properties": {
                    "pattern": {"type": "string", "enum": ["line"]},
                    "fov_deg": open_range(0.0, 180.0),
                    "pulse_rate_hz": {"type": "number", "exclusiveMinimum": 0},
                    "scan_rate_hz": {"type": "number", "exclusiveMinimum": 0}
                }
            },
            "error_budget": {"type": "object", "additionalProperties": false, "properties": budget}
        }
    })
}

const ESTIMATE_TERMS: [&str; 7] = [
    "boresight",
    "lever_arm",
    "lever_arm_xy",
    "range_offset",
    "scan_angle_scale",
    "scan_angle_offset",
    "time_offset",
];

/// The parameters of each job type, as `jobs::kinds::JobSpec` reads them.
fn job_params_schemas() -> Vec<(&'static str, Value)> {
    let version = json!({"type": ["integer", "null"], "minimum": 1, "maximum": 2147483647,
        "description": "the calibration set to start from; default the one valid at the flight's time"});
    let crs = json!({"type": "string", "pattern": "^(auto|EPSG:[1-9][0-9]{0,5})$",
        "description": "`auto` or `EPSG:N` of a projected CRS in metres in the embedded table; default the flight's"});
    let format = json!({"type": "string", "enum": ["las", "laz"], "default": "las"});
    let method = json!({"type": "string", "enum": ["planes", "targets"], "default": "planes"});
    let estimate = json!({"type": "array", "items": {"type": "string", "enum": ESTIMATE_TERMS},
        "maxItems": 16, "description": "the terms to estimate; the boresight always"});
    let tpu = json!({"type": "boolean", "default": false});
    // the strip adjustment (jobs::kinds::StripAdjustment)
    let model = json!({"type": "string",
        "pattern": "^(none|offset|linear|spline|spline:([1-9]|[1-9][0-9]|[1-5][0-9][0-9]|600))$",
        "default": "none",
        "description": "the lines' trajectory corrections: none, offset, linear, spline (nodes every 10 s) or spline:N (N s)"});
    let fix_lines = json!({"type": "array", "items": {"type": "integer", "minimum": 1},
        "maxItems": 1000, "description": "lines held as recorded (1 for the first scan)"});
    let control = json!({"type": "boolean", "default": false,
        "description": "the flight's check points as ground control"});
    let holdout = json!({"type": "array", "items": {"type": "string"}, "maxItems": 10000,
        "description": "check point ids kept out of the control: the report's check points"});
    // lines, control and held-out ids only with a model (of the planes method), held-out ids
    // only with control
    let with_model = json!({"required": ["trajectory_model"],
        "properties": {"trajectory_model": {"not": {"const": "none"}}}});
    let adjust_rules = json!({"allOf": [
        {"if": {"anyOf": [
            {"required": ["fix_lines"], "properties": {"fix_lines": {"minItems": 1}}},
            {"required": ["control_holdout"], "properties": {"control_holdout": {"minItems": 1}}},
            {"required": ["control"], "properties": {"control": {"const": true}}}]},
         "then": with_model},
        {"if": with_model, "then": {"properties": {"method": {"const": "planes"}}}},
        {"if": {"required": ["control_holdout"], "properties": {"control_holdout": {"minItems": 1}}},
         "then": {"required": ["control"], "properties": {"control": {"const": true}}}}
    ]});
    // the field method estimates the boresight only
    let targets_boresight_only = json!({
        "if": {"required": ["method"], "properties": {"method": {"const": "targets"}}},
        "then": {"properties": {"estimate": {"items": {"const": "boresight"}}}}
    });
    let object = |props: Value| json!({"type": "object", "additionalProperties": false, "properties": props});
    let mut calibrate = object(json!({"calibration_version": version, "method": method,
        "estimate": estimate, "trajectory_model": model, "fix_lines": fix_lines,
        "control": control, "control_holdout": holdout}));
    let mut process = object(json!({"calibration_version": version, "method": method,
        "estimate": estimate, "trajectory_model": model, "fix_lines": fix_lines,
        "control": control, "control_holdout": holdout, "format": format, "tpu": tpu}));
    for o in [&mut calibrate, &mut process] {
        if let Some(m) = o.as_object_mut() {
            let mut rules = vec![targets_boresight_only.clone()];
            rules.extend(
                adjust_rules["allOf"]
                    .as_array()
                    .cloned()
                    .unwrap_or_default(),
            );
            m.insert("allOf".into(), Value::Array(rules));
        }
    }
    vec![
        (
            "georeference",
            object(json!({"calibration_version": version, "crs": crs, "format": format})),
        ),
        ("calibrate", calibrate),
        (
            "report",
            object(json!({"calibration_version": version, "tpu": tpu})),
        ),
        ("process", process),
    ]
}

/// `NewJobRequest`: one branch per job type, each with its parameters.
fn new_job_schema(callback_url: Value) -> Value {
    let branches: Vec<Value> = job_params_schemas()
        .into_iter()
        .map(|(t, _)| {
            let name = params_schema_name(t);
            json!({
                "type": "object",
                "title": format!("{t} job"),
                "properties": {
                    "type": {"const": t},
                    "params": {"anyOf": [{"$ref": format!("#/components/schemas/{name}")}, {"type": "null"}]}
                }
            })
        })
        .collect();
    json!({
        "type": "object",
        "description": "A job: its type and the parameters of that type (all optional).",
        "required": ["type"],
        "additionalProperties": false,
        "properties": {
            "type": {"$ref": "#/components/schemas/JobTypeParam"},
            "params": {"type": ["object", "null"], "description": "the parameters of the job's type (the branch of `oneOf`)"},
            "callback_url": callback_url
        },
        "oneOf": branches
    })
}

fn params_schema_name(job_type: &str) -> String {
    let mut name: String = job_type[..1].to_uppercase();
    name.push_str(&job_type[1..]);
    format!("{name}Params")
}

/// The schemas written out by hand: those a derive cannot say.
fn finish_schemas(doc: &mut Value) {
    let Some(schemas) = doc
        .pointer_mut("/components/schemas")
        .and_then(Value::as_object_mut)
    else {
        return;
    };
    schemas.insert("SensorConfigSchema".into(), sensor_config_schema());
    for (t, schema) in job_params_schemas() {
        schemas.insert(params_schema_name(t), schema);
    }
    let callback = schemas
        .get("NewJobRequest")
        .and_then(|s| s.pointer("/properties/callback_url"))
        .cloned()
        .unwrap_or(json!({"type": ["string", "null"]}));
    schemas.insert("NewJobRequest".into(), new_job_schema(callback));
    // the lever arm's components, which a derive cannot bound
    if let Some(items) = schemas
        .get_mut("NewCalibrationSet")
        .and_then(|s| s.pointer_mut("/properties/lever_arm_m"))
        .and_then(Value::as_object_mut)
    {
        items.insert("items".into(), open_range(-10.0, 10.0));
    }
}

/// A parameter is in the path only if the template names it, and a header or query value is a
/// string or absent, never `null` (which no client can send): the schemas utoipa derives from
/// `Option<String>` say `["string", "null"]`.
fn plain_parameters(path: &str, op: &mut Map<String, Value>) {
    let Some(params) = op.get_mut("parameters").and_then(Value::as_array_mut) else {
        return;
    };
    for p in params.iter_mut() {
        let name = p
            .get("name")
            .and_then(Value::as_str)
            .unwrap_or("")
            .to_string();
        if p.get("in").and_then(Value::as_str) == Some("path")
            && !path.contains(&format!("{{{name}}}"))
        {
            p["in"] = json!("query");
            p["required"] = json!(false);
        }
        if p.get("in").and_then(Value::as_str) != Some("path")
            && let Some(types) = p.pointer_mut("/schema/type").and_then(Value::as_array_mut)
        {
            types.retain(|t| t != "null");
            if types.len() == 1 {
                let t = types[0].clone();
                p["schema"]["type"] = t;
            }
        }
    }
}

/// The document as served and committed.
pub fn finish(mut doc: Value) -> Value {
    finish_schemas(&mut doc);
    let Some(paths) = doc.get_mut("paths").and_then(Value::as_object_mut) else {
        return doc;
    };
    for (path, item) in paths.iter_mut() {
        let has_path_params = path.contains('{');
        let Some(item) = item.as_object_mut() else {
            continue;
        };
        for method in METHODS {
            let Some(op) = item.get_mut(method).and_then(Value::as_object_mut) else {
                continue;
            };
            plain_parameters(path, op);
            if method == "post"
                && let Some(made) = op.get_mut("responses").and_then(|r| r.get_mut("201"))
            {
                made["headers"] = json!({"Location": {
                    "description": "the path of what was made, to read it back",
                    "schema": {"type": "string"}
                }});
            }
            if let Some(body) = op
                .get_mut("requestBody")
                .and_then(|b| b.pointer_mut("/content/application~1octet-stream"))
            {
                // bytes as generators know them (a file), not an array of integers
                body["schema"] = json!({"type": "string", "format": "binary"});
            }
            let public = op
                .get("security")
                .and_then(Value::as_array)
                .is_some_and(|s| s.iter().any(|r| r.as_object().is_some_and(Map::is_empty)));
            let has_query = op
                .get("parameters")
                .and_then(Value::as_array)
                .is_some_and(|p| !p.is_empty());
            let json_body = op
                .get("requestBody")
                .and_then(|b| b.get("content"))
                .and_then(Value::as_object)
                .is_some_and(|c| c.contains_key("application/json"));
            let Some(responses) = op.get_mut("responses").and_then(Value::as_object_mut) else {
                continue;
            };
            if has_query || has_path_params || json_body {
                add(
                    responses,
                    "400",
                    "a query parameter, path segment or header that does not parse, or a body that is not JSON",
                );
            }
            if !public {
                add(
                    responses,
                    "401",
                    "no `Authorization: Bearer KEY`, or a key that is unknown, revoked or expired",
                );
                add(responses, "403", "the key's scope does not allow this");
                add(
                    responses,
                    "429",
                    "the key is over its rate limit; `Retry-After` says when to try again",
                );
            }
            if has_path_params {
                add(
                    responses,
                    "404",
                    "not found (also for another organisation's ids)",
                );
            }
            if json_body {
                add(
                    responses,
                    "413",
                    "the JSON body is over the service's limit",
                );
                add(
                    responses,
                    "415",
                    "the body is not sent as `Content-Type: application/json`",
                );
                add(
                    responses,
                    "404",
                    "not found: the resource of the path, or one the body names (the detail says which)",
                );
                add(
                    responses,
                    "422",
                    "the JSON does not fit the schema, or a value is refused (the detail names the field)",
                );
            }
            add(
                responses,
                "503",
                "the database does not answer, the request took longer than allowed, or the service is at its limit of concurrent requests; `Retry-After` says when to try again",
            );
            if matches!(method, "put" | "post" | "patch" | "delete") {
                add(
                    responses,
                    "507",
                    "the disk of the service's data folder or of its database is full: nothing of this request was kept, and what was stored before is unchanged; try again when space has been freed",
                );
            }
            for (status, resp) in responses.iter_mut() {
                // OpenAPI requires a description of every response
                let described = resp
                    .get("description")
                    .and_then(Value::as_str)
                    .is_some_and(|d| !d.is_empty());
                if !described {
                    let reason = status
                        .parse::<u16>()
                        .ok()
                        .and_then(|s| axum::http::StatusCode::from_u16(s).ok())
                        .and_then(|s| s.canonical_reason())
                        .unwrap_or("answer");
                    resp["description"] = json!(reason);
                }
                let error = status.starts_with('4') || status.starts_with('5');
                if error && (resp.get("content").is_none() || is_problem(resp)) {
                    resp["content"] = problem_content();
                }
            }
        }
    }
    doc
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_error_answer_is_a_problem_document() {
        let doc = finish(serde_json::from_str(&crate::api::openapi_json()).unwrap());
        let paths = doc["paths"].as_object().unwrap();
        assert!(paths.len() > 20);
        for (path, item) in paths {
            for (method, op) in item.as_object().unwrap() {
                let responses = op["responses"].as_object().unwrap();
                assert!(responses.contains_key("503"), "{method} {path}");
                if path.starts_with("/v1/") {
                    for s in ["401", "403", "429"] {
                        assert!(responses.contains_key(s), "{method} {path} {s}");
                    }
                }
                for (status, resp) in responses {
                    if status.starts_with('4') || status.starts_with('5') {
                        let content = resp["content"].as_object().unwrap();
                        assert_eq!(
                            content.keys().collect::<Vec<_>>(),
                            ["application/problem+json"],
                            "{method} {path} {status}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn parameters_are_where_the_handlers_read_them_and_never_null() {
        let doc = finish(serde_json::from_str(&crate::api::openapi_json()).unwrap());
        let mut kinds = 0;
        for (path, item) in doc["paths"].as_object().unwrap() {
            for (method, op) in item.as_object().unwrap() {
                for p in op["parameters"].as_array().into_iter().flatten() {
                    let name = p["name"].as_str().unwrap();
                    let is_path = p["in"] == "path";
                    assert_eq!(
                        is_path,
                        path.contains(&format!("{{{name}}}")),
                        "{method} {path} {name}"
                    );
                    let ty = &p["schema"]["type"];
                    let nullable = ty == "null"
                        || ty.as_array().is_some_and(|t| t.iter().any(|t| t == "null"));
                    assert!(!nullable, "{method} {path} {name}: {ty}");
                    if name == "kind" {
                        assert_eq!(p["in"], "query");
                        kinds += 1;
                    }
                }
            }
        }
        assert_eq!(
            kinds, 1,
            "PUT /v1/flights/{{id}}/files/{{name}} takes ?kind="
        );
        for (path, method) in [
            ("/v1/flights/{id}/files/{name}", "put"),
            ("/v1/uploads/{id}", "patch"),
        ] {
            assert_eq!(
                doc["paths"][path][method]["requestBody"]["content"]["application/octet-stream"]["schema"],
                json!({"type": "string", "format": "binary"}),
                "{method} {path}"
            );
        }
    }
}
