"""Schemathesis hooks for lidarmill's contract run.

JSON Schema says what a request looks like; a few refusals depend on more than that, and
these hooks keep the *positive* cases (those the fuzzer calls valid and expects to be
accepted) inside them, field by field, so that the positive-data check still holds for
everything else. Negative cases are never touched. Each rule names the refusal it avoids:

- `crs` (flights, job params): must be in the embedded EPSG table (422 otherwise);
- `lever_arm_m` (sensor configs, calibration sets): its length must be under 10 m;
- `from`/`to` (reprocess): `to` must be after `from`;
- `expires_at` (keys): must be in the future;
- `callback_url`: a fixed receiver (the run allows private addresses; any URL is accepted);
- `calibration_version` (job params, reprocess): must be a version of the flight's sensor;
- `Idempotency-Key`: made unique, since a key reused with another body is a 422;
- `cursor`: only the service's own cursors decode (400 otherwise);
- `columns`: a trajectory text's column map has a grammar of its own;
- uploads: a resumable upload is declared larger than any generated chunk, so that random
  bytes never complete it (they would not validate); `PUT` files carry a real file of their
  kind, from the simulated flight in LIDARMILL_CONTRACT_FILES.
"""

import datetime
import math
import os
import uuid

import schemathesis

FILES = os.environ.get("LIDARMILL_CONTRACT_FILES", "")
FILE_OF_KIND = {
    "scan": "strip_1.lmr",
    "trajectory": "trajectory.sbet",
    "trajectory_accuracy": "trajectory.smrmsg",
    "gnss_base": "base.obs",
    "checkpoints": "checkpoints.csv",
    "targets": "targets.geojson",
}


def _positive(case):
    meta = getattr(case, "meta", None)
    return meta is not None and meta.generation.mode.is_positive


def _time(text):
    try:
        return datetime.datetime.fromisoformat(text.replace("z", "Z").replace("Z", "+00:00"))
    except (ValueError, AttributeError):
        return None


def _short_lever_arm(obj):
    arm = obj.get("lever_arm_m") if isinstance(obj, dict) else None
    if isinstance(arm, list) and len(arm) == 3 and all(isinstance(c, (int, float)) for c in arm):
        norm = math.sqrt(sum(c * c for c in arm))
        if norm >= 9.9:
            obj["lever_arm_m"] = [c * 9.0 / norm for c in arm]


def _crs(obj):
    if isinstance(obj, dict) and isinstance(obj.get("crs"), str) and obj["crs"] != "auto":
        obj["crs"] = "EPSG:32633"


def _callback(obj):
    if isinstance(obj, dict) and obj.get("callback_url") is not None:
        obj["callback_url"] = "http://127.0.0.1:9/lidarmill-callback"


@schemathesis.hook
def before_call(context, case, kwargs):
    if not _positive(case):
        return
    method = case.operation.method.upper()
    path = case.operation.path
    body = case.body if isinstance(case.body, dict) else None
    if isinstance(case.query, dict):
        case.query.pop("cursor", None)
        if path.startswith("/v1/flights/{id}/files/"):
            case.query.pop("columns", None)
    if method == "POST" and path == "/v1/flights" and body is not None:
        _crs(body)
    if method == "POST" and path == "/v1/flights/{id}/jobs":
        if body is not None:
            _crs(body.get("params"))
            if isinstance(body.get("params"), dict):
                body["params"].pop("calibration_version", None)
            _callback(body)
        if isinstance(case.headers, dict):
            for name in list(case.headers):
                if name.lower() == "idempotency-key":
                    case.headers[name] = f"{case.headers[name]}-{uuid.uuid4()}"[-255:]
    if method == "POST" and path == "/v1/sensors" and body is not None:
        _short_lever_arm(body.get("config"))
    if method == "POST" and path == "/v1/sensors/{id}/calibrations" and body is not None:
        _short_lever_arm(body)
    if method == "POST" and path == "/v1/sensors/{id}/reprocess" and body is not None:
        _callback(body)
        body.pop("calibration_version", None)
        start, end = _time(body.get("from")), _time(body.get("to"))
        if start is not None and end is not None and end <= start:
            body["to"] = (start + datetime.timedelta(days=1)).isoformat()
    if method == "POST" and path == "/v1/keys" and body is not None:
        if body.get("expires_at") is not None:
            when = _time(body["expires_at"])
            now = datetime.datetime.now(datetime.timezone.utc)
            if when is None or when <= now + datetime.timedelta(minutes=5):
                body["expires_at"] = (now + datetime.timedelta(days=1)).isoformat()
    if method == "POST" and path == "/v1/flights/{id}/uploads" and body is not None:
        body["columns"] = None
        body["bytes"] = 1 << 30
        if body.get("kind") in ("checkpoints", "targets"):
            body["kind"] = "scan"
    if method == "PUT" and path.startswith("/v1/flights/{id}/files/") and FILES:
        kind = (case.query or {}).get("kind")
        if kind in FILE_OF_KIND:
            with open(os.path.join(FILES, FILE_OF_KIND[kind]), "rb") as f:
                case.body = f.read()
