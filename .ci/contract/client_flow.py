"""The README's flow through a Python client generated from openapi/openapi.json.

Run by .ci/contract/run.sh after `openapi-python-client generate` (package `lidarmill_client`
on PYTHONPATH), against a live `lidarmill serve`:

    client_flow.py API KEY OTHER_KEY FLIGHT_DIR

A sensor whose sensor.json says boresight 0 while the simulated flight was flown at the
truth in truth.json; a flight; the strips PUT, the trajectory sent as a resumable upload in
two chunks (a HEAD between them says where to go on), the rest PUT; a `process` job (with an
Idempotency-Key, sent twice) followed over its event stream to its end; its artifacts listed
and fetched whole and by range, hashes checked; the calibration set the job made against the
truth; lists paged; error paths answered with the documented problem documents. The client
is made with `raise_on_unexpected_status=True`, so any status the document does not list
fails the run.
"""

import hashlib
import json
import os
import sys
import time

from lidarmill_client import AuthenticatedClient
from lidarmill_client.api.artifacts import get_artifact, list_artifacts
from lidarmill_client.api.files import create_upload, head_upload, patch_upload, put_file
from lidarmill_client.api.flights import create_flight, get_flight, list_flights
from lidarmill_client.api.jobs import create_job, get_job, job_events, list_jobs
from lidarmill_client.api.sensors import create_sensor, list_calibrations
from lidarmill_client.models import (
    FileKindParam,
    JobStateParam,
    NewFlight,
    NewSensor,
    NewUpload,
    Problem,
    ProcessJob,
)
from lidarmill_client.types import File


def check(cond, what):
    if not cond:
        raise SystemExit(f"client flow: {what}")


def ok(resp, status, what):
    check(
        resp.status_code == status,
        f"{what}: {resp.status_code} (expected {status}): {resp.content[:400]!r}",
    )
    return resp.parsed


def main():
    api, key, other_key, flight_dir = sys.argv[1:5]
    client = AuthenticatedClient(
        base_url=api, token=key, raise_on_unexpected_status=True, timeout=120.0
    )
    other = AuthenticatedClient(
        base_url=api, token=other_key, raise_on_unexpected_status=True, timeout=120.0
    )
    truth = json.load(open(os.path.join(flight_dir, "truth.json")))["calibration"]
    config = json.load(open(os.path.join(flight_dir, "sensor.json")))
    config["boresight_deg"] = {"roll": 0.0, "pitch": 0.0, "heading": 0.0}

    sensor = ok(
        create_sensor.sync_detailed(
            client=client, body=NewSensor.from_dict({"name": "client sensor", "config": config})
        ),
        201,
        "create sensor",
    )
    flight = ok(
        create_flight.sync_detailed(
            client=client,
            body=NewFlight.from_dict(
                {
                    "name": "client flight",
                    "sensor_id": sensor.id,
                    "flown_at": "2026-05-01T10:00:00Z",
                    "crs": "auto",
                }
            ),
        ),
        201,
        "create flight",
    )
    # another organisation sees nothing of it: a problem document, parsed
    problem = ok(get_flight.sync_detailed(flight.id, client=other), 404, "other org's flight")
    check(isinstance(problem, Problem) and problem.status == 404, f"problem: {problem}")

    def put(name, kind):
        with open(os.path.join(flight_dir, name), "rb") as f:
            body = File(payload=f, file_name=name, mime_type="application/octet-stream")
            stored = ok(
                put_file.sync_detailed(flight.id, name, client=client, body=body, kind=kind),
                201,
                f"PUT {name}",
            )
        data = open(os.path.join(flight_dir, name), "rb").read()
        check(stored.sha256 == hashlib.sha256(data).hexdigest(), f"{name}: hash")
        check(stored.bytes_ == len(data), f"{name}: size")

    for name in ("strip_1.lmr", "strip_2.lmr"):
        put(name, FileKindParam.SCAN)
    put("trajectory.smrmsg", FileKindParam.TRAJECTORY_ACCURACY)
    put("checkpoints.csv", FileKindParam.CHECKPOINTS)

    # the trajectory as a resumable upload: two chunks, asking HEAD where to go on
    sbet = open(os.path.join(flight_dir, "trajectory.sbet"), "rb").read()
    upload = ok(
        create_upload.sync_detailed(
            flight.id,
            client=client,
            body=NewUpload.from_dict(
                {
                    "name": "trajectory.sbet",
                    "kind": "trajectory",
                    "bytes": len(sbet),
                    "sha256": hashlib.sha256(sbet).hexdigest(),
                }
            ),
        ),
        201,
        "create upload",
    )
    half = len(sbet) // 2
    ok(
        patch_upload.sync_detailed(
            upload.id,
            client=client,
            body=File(payload=sbet[:half], mime_type="application/octet-stream"),
            upload_offset=0,
        ),
        204,
        "first chunk",
    )
    head = head_upload.sync_detailed(upload.id, client=client)
    check(head.status_code == 200, f"HEAD upload: {head.status_code}")
    offset = int(head.headers["upload-offset"])
    check(offset == half, f"HEAD says {offset}, {half} were sent")
    # a chunk at the wrong offset: 409 with a problem document
    ok(
        patch_upload.sync_detailed(
            upload.id,
            client=client,
            body=File(payload=sbet[:10], mime_type="application/octet-stream"),
            upload_offset=0,
        ),
        409,
        "chunk at a stale offset",
    )
    done = ok(
        patch_upload.sync_detailed(
            upload.id,
            client=client,
            body=File(payload=sbet[offset:], mime_type="application/octet-stream"),
            upload_offset=offset,
        ),
        200,
        "last chunk",
    )
    check(done.file is not None, f"the upload ends in a stored file: {done}")

    # the whole workflow in one job, created twice under one Idempotency-Key
    body = ProcessJob.from_dict({"type": "process", "params": {"method": "planes"}})
    job = ok(
        create_job.sync_detailed(
            flight.id, client=client, body=body, idempotency_key="client-flow-1"
        ),
        201,
        "create job",
    )
    again = create_job.sync_detailed(
        flight.id, client=client, body=body, idempotency_key="client-flow-1"
    )
    check(again.status_code == 200 and again.parsed.id == job.id, "same key, same job")

    events = job_events.sync_detailed(job.id, client=client)
    check(events.status_code == 200, f"events: {events.status_code}")
    states = [
        json.loads(line[5:])["state"]
        for line in events.content.decode().splitlines()
        if line.startswith("data:")
    ]
    check(states and states[-1] == "succeeded", f"the event stream ends in success: {states}")
    job = ok(get_job.sync_detailed(job.id, client=client), 200, "get job")
    check(job.state == "succeeded", f"job: {job.state} {job.error}")

    listed = ok(list_artifacts.sync_detailed(job.id, client=client), 200, "artifacts")
    names = [a.name for a in listed.items]
    check(any(n.endswith(".las") for n in names), f"LAS among the artifacts: {names}")
    for a in listed.items:
        whole = get_artifact.sync_detailed(job.id, a.name, client=client)
        check(whole.status_code == 200, f"{a.name}: {whole.status_code}")
        check(hashlib.sha256(whole.content).hexdigest() == a.sha256, f"{a.name}: hash")
        if a.name.endswith(".las"):
            check(whole.content[:4] == b"LASF", f"{a.name} is LAS")
            part = get_artifact.sync_detailed(job.id, a.name, client=client, range_="bytes=0-1023")
            check(part.status_code == 206 and part.content == whole.content[:1024], "range")

    # the job's calibration set, against the truth
    sets = ok(list_calibrations.sync_detailed(sensor.id, client=client), 200, "calibrations")
    check(len(sets.items) == 2, f"two calibration sets: {len(sets.items)}")
    est = sets.items[1].to_dict()["boresight_deg"]
    for axis in ("roll", "pitch", "heading"):
        err = abs(est[axis] - truth["boresight_deg"][axis])
        check(err < 0.01, f"{axis}: {est[axis]} against the true {truth['boresight_deg'][axis]}")

    # lists: filters and paging
    found = ok(
        list_flights.sync_detailed(client=client, q="client", limit=1), 200, "list flights"
    )
    check([f.id for f in found.items] == [flight.id], "the flight found by name")
    done_jobs = ok(
        list_jobs.sync_detailed(client=client, state=[JobStateParam.SUCCEEDED], limit=1),
        200,
        "list jobs",
    )
    check([j.id for j in done_jobs.items] == [job.id], "the job listed by state")
    bad = ok(list_jobs.sync_detailed(client=client, cursor="not-a-cursor"), 400, "bad cursor")
    check(isinstance(bad, Problem), "a bad cursor is a problem document")
    print(f"client flow: ok ({len(names)} artifacts, boresight {est})")


if __name__ == "__main__":
    start = time.time()
    main()
    print(f"client flow: {time.time() - start:.1f} s")
