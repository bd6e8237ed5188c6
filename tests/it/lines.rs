//! A georeference job split by line, step by step through one worker's steps: a cancel that
//! reaches every line, a retry that runs only the lines that did not succeed, a line that
//! fails for good failing the job with its reason, and the progress its lines make.

use crate::service::{
    TestDb, ok, on_both_databases, queue, run_until_idle, sensor_and_flight, service, simulate_uav,
    test_workers,
};
use lidarmill::jobs::worker::{Outcome, run_next_job};
use lidarmill::store::{Store, TaskFinish};
use serde_json::{Value, json};
use tokio::sync::watch;

async fn step(store: &Store) -> Outcome {
    let (_stop_tx, stop_rx) = watch::channel(false);
    run_next_job(store, &test_workers(1), &stop_rx)
        .await
        .unwrap_or_else(|e| panic!("{e}"))
}

fn states(view: &Value) -> Vec<String> {
    view["items"]
        .as_array()
        .unwrap_or_else(|| panic!("no items in {view}"))
        .iter()
        .map(|l| l["state"].as_str().unwrap_or_default().to_string())
        .collect()
}

async fn cancel_and_retry(db: &TestDb) {
    // no worker loops: the test takes the steps
    let svc = service(db, 0).await;
    let c = &svc.client;
    let sim = simulate_uav(&db.data.join("sim"));
    let (_sensor, flight) = sensor_and_flight(c, &sim, "s").await;
    let job = queue(c, &flight, json!({ "type": "georeference" })).await;
    let id = job["id"].as_str().unwrap_or_default().to_string();
    let lines_of = || async {
        ok(
            c.get(&format!("/v1/jobs/{id}/lines")).await,
            200,
            "the job's lines",
        )
    };
    assert_eq!(
        states(&lines_of().await),
        Vec::<String>::new(),
        "not split yet"
    );

    // the first step splits it, the next runs its first line
    assert_eq!(
        step(&svc.store).await,
        Outcome::Ran {
            job_id: id.clone(),
            state: "running".into()
        }
    );
    assert_eq!(states(&lines_of().await), vec!["queued"; 6]);
    assert_eq!(
        step(&svc.store).await,
        Outcome::Line {
            job_id: id.clone(),
            line: 0,
            state: "succeeded".into()
        }
    );
    let j = ok(c.get(&format!("/v1/jobs/{id}")).await, 200, "job");
    assert_eq!(j["state"], "running");
    let p = j["progress"].as_f64().unwrap_or(-1.0);
    assert!((p - 1.0 / 6.0).abs() < 1e-9, "one line of six: {j}");

    // a cancel ends the queued lines at once; nothing is running, so the job ends at the next
    // step, and its first line's file stays for a retry
    let canceled = ok(
        c.post(&format!("/v1/jobs/{id}/cancel"), &json!({})).await,
        202,
        "cancel",
    );
    assert_eq!(canceled["cancel_requested"], true, "{canceled}");
    let mut expected = vec!["succeeded"];
    expected.extend(["canceled"; 5]);
    assert_eq!(states(&lines_of().await), expected);
    assert_eq!(
        step(&svc.store).await,
        Outcome::Ran {
            job_id: id.clone(),
            state: "canceled".into()
        }
    );
    assert_eq!(step(&svc.store).await, Outcome::Idle);
    let arts = ok(
        c.get(&format!("/v1/jobs/{id}/artifacts")).await,
        200,
        "artifacts",
    );
    assert_eq!(arts["items"], json!([]), "a canceled job shows no file");

    // a retry runs the five lines again, not the first
    ok(
        c.post(&format!("/v1/jobs/{id}/retry"), &json!({})).await,
        202,
        "retry",
    );
    let mut expected = vec!["succeeded"];
    expected.extend(["queued"; 5]);
    assert_eq!(states(&lines_of().await), expected);
    let outcomes = run_until_idle(&svc.store).await;
    assert_eq!(
        outcomes.last(),
        Some(&Outcome::Ran {
            job_id: id.clone(),
            state: "succeeded".into()
        }),
        "{outcomes:?}"
    );
    let ran: Vec<i64> = outcomes
        .iter()
        .filter_map(|o| match o {
            Outcome::Line { line, .. } => Some(*line),
            _ => None,
        })
        .collect();
    assert_eq!(ran, [1, 2, 3, 4, 5], "{outcomes:?}");
    let view = lines_of().await;
    assert_eq!(states(&view), vec!["succeeded"; 6]);
    // each line ran once: the first before the cancel, the others (canceled before they
    // started) after the retry
    for l in view["items"].as_array().cloned().unwrap_or_default() {
        assert_eq!(l["log"].as_array().map(Vec::len), Some(1), "{l}");
        assert_eq!(l["log"][0]["outcome"], "succeeded", "{l}");
    }
    let j = ok(c.get(&format!("/v1/jobs/{id}")).await, 200, "job");
    assert_eq!(j["progress"], 1.0, "{j}");
    let arts = ok(
        c.get(&format!("/v1/jobs/{id}/artifacts")).await,
        200,
        "artifacts",
    );
    let names: Vec<&str> = arts["items"]
        .as_array()
        .map(|a| a.iter().filter_map(|x| x["name"].as_str()).collect())
        .unwrap_or_default();
    assert_eq!(names.len(), 7, "six lines and georef.json: {arts}");
    assert!(names.contains(&"georef.json"), "{names:?}");
    // every line's file is the one the line recorded
    for l in view["items"].as_array().cloned().unwrap_or_default() {
        let a = &l["artifacts"][0];
        let listed = arts["items"]
            .as_array()
            .and_then(|items| items.iter().find(|x| x["name"] == a["name"]))
            .unwrap_or_else(|| panic!("{a} not among the job's files"));
        assert_eq!(listed["sha256"], a["sha256"], "{l}");
        assert_eq!(listed["bytes"], a["bytes"], "{l}");
    }

    // a line that fails for good fails the job, with the line's reason, once the others end
    let job = queue(c, &flight, json!({ "type": "georeference" })).await;
    let id = job["id"].as_str().unwrap_or_default().to_string();
    step(&svc.store).await;
    let claim = svc
        .store
        .claim_task("a test's worker", 5_000)
        .await
        .unwrap_or_else(|e| panic!("{e}"))
        .unwrap_or_else(|| panic!("a line to claim"));
    assert_eq!((claim.job.id.as_str(), claim.task.line), (id.as_str(), 0));
    let failed = TaskFinish::Failed {
        error: "strip_1.lmr: record 7: not a number".into(),
        retry_at: None,
    };
    let t = svc
        .store
        .finish_task(&claim, &failed)
        .await
        .unwrap_or_else(|e| panic!("{e}"))
        .unwrap_or_else(|| panic!("the line's end recorded"));
    assert_eq!(t.state, "failed");
    // a late write of the same attempt changes nothing
    let again = svc
        .store
        .finish_task(&claim, &TaskFinish::Canceled)
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert!(again.is_none(), "{again:?}");
    let outcomes = run_until_idle(&svc.store).await;
    assert_eq!(
        outcomes.last(),
        Some(&Outcome::Ran {
            job_id: id.clone(),
            state: "failed".into()
        }),
        "{outcomes:?}"
    );
    let j = ok(c.get(&format!("/v1/jobs/{id}")).await, 200, "job");
    let error = j["error"].as_str().unwrap_or_default();
    assert!(
        error.contains("1 of 6 lines did not succeed")
            && error.contains("line 1 (strip_1.lmr): strip_1.lmr: record 7: not a number"),
        "{j}"
    );
    svc.running.shutdown().await;
    svc.store.close().await;
}

on_both_databases!(
    a_split_job_s_cancel_reaches_every_line_and_its_retry_runs_only_the_rest_on_sqlite,
    a_split_job_s_cancel_reaches_every_line_and_its_retry_runs_only_the_rest_on_postgres,
    cancel_and_retry
);
