//! The jobs' `tracing` events: a capturing subscriber (installed once for the test binary,
//! for lidarmill's own targets) records every event with its fields and those of the spans it
//! is in; a job run to success must have left its state changes under its id.

use crate::service::{TestDb, on_both_databases, queue, sensor_and_flight, service, simulate_uav};
use lidarmill::jobs::worker::Outcome;
use serde_json::json;
use std::cell::RefCell;
use std::collections::HashMap;
use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, OnceLock};
use tracing::field::{Field, Visit};
use tracing::span::{Attributes, Id, Record};
use tracing::subscriber::Interest;
use tracing::{Event, Metadata, Subscriber};

/// One captured event: its message and its fields, the enclosing spans' fields included.
#[derive(Clone, Debug)]
struct Line {
    message: String,
    fields: HashMap<String, String>,
}

impl Line {
    fn get(&self, name: &str) -> Option<&str> {
        self.fields.get(name).map(String::as_str)
    }
}

#[derive(Default)]
struct Fields(HashMap<String, String>);

impl Visit for Fields {
    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        let mut s = String::new();
        let _ = write!(s, "{value:?}");
        self.0.insert(field.name().to_string(), s);
    }
    fn record_str(&mut self, field: &Field, value: &str) {
        self.0.insert(field.name().to_string(), value.to_string());
    }
}

/// Records lidarmill's events; knows nothing of other crates' (sqlx's are never enabled).
struct Capture {
    next_id: AtomicU64,
    spans: Mutex<HashMap<u64, HashMap<String, String>>>,
    lines: Mutex<Vec<Line>>,
}

thread_local! {
    /// The spans entered on this thread, innermost last.
    static ENTERED: RefCell<Vec<u64>> = const { RefCell::new(Vec::new()) };
}

fn ours(meta: &Metadata<'_>) -> bool {
    meta.target().starts_with("lidarmill")
}

impl Subscriber for Capture {
    fn register_callsite(&self, meta: &'static Metadata<'static>) -> Interest {
        if ours(meta) {
            Interest::always()
        } else {
            Interest::never()
        }
    }
    fn enabled(&self, meta: &Metadata<'_>) -> bool {
        ours(meta)
    }
    fn new_span(&self, attrs: &Attributes<'_>) -> Id {
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let mut f = Fields::default();
        attrs.record(&mut f);
        if let Ok(mut spans) = self.spans.lock() {
            spans.insert(id, f.0);
        }
        Id::from_u64(id)
    }
    fn record(&self, span: &Id, values: &Record<'_>) {
        let mut f = Fields::default();
        values.record(&mut f);
        if let Ok(mut spans) = self.spans.lock()
            && let Some(s) = spans.get_mut(&span.into_u64())
        {
            s.extend(f.0);
        }
    }
    fn record_follows_from(&self, _span: &Id, _follows: &Id) {}
    fn event(&self, event: &Event<'_>) {
        let mut fields = HashMap::new();
        if let Ok(spans) = self.spans.lock() {
            ENTERED.with(|e| {
                for id in e.borrow().iter() {
                    if let Some(s) = spans.get(id) {
                        fields.extend(s.clone());
                    }
                }
            });
        }
        let mut f = Fields::default();
        event.record(&mut f);
        fields.extend(f.0);
        let message = fields.remove("message").unwrap_or_default();
        if let Ok(mut lines) = self.lines.lock() {
            lines.push(Line { message, fields });
        }
    }
    fn enter(&self, span: &Id) {
        ENTERED.with(|e| e.borrow_mut().push(span.into_u64()));
    }
    fn exit(&self, span: &Id) {
        ENTERED.with(|e| {
            let mut e = e.borrow_mut();
            if let Some(at) = e.iter().rposition(|id| *id == span.into_u64()) {
                e.remove(at);
            }
        });
    }
}

/// The subscriber of this test binary, installed on first use.
fn capture() -> &'static Capture {
    static CAPTURE: OnceLock<&'static Capture> = OnceLock::new();
    CAPTURE.get_or_init(|| {
        let c: &'static Capture = Box::leak(Box::new(Capture {
            next_id: AtomicU64::new(1),
            spans: Mutex::new(HashMap::new()),
            lines: Mutex::new(Vec::new()),
        }));
        tracing::subscriber::set_global_default(Forward(c))
            .unwrap_or_else(|e| panic!("a subscriber was already installed: {e}"));
        c
    })
}

/// The global subscriber: [`Capture`] behind a `'static` reference.
struct Forward(&'static Capture);

impl Subscriber for Forward {
    fn register_callsite(&self, meta: &'static Metadata<'static>) -> Interest {
        self.0.register_callsite(meta)
    }
    fn enabled(&self, meta: &Metadata<'_>) -> bool {
        self.0.enabled(meta)
    }
    fn new_span(&self, attrs: &Attributes<'_>) -> Id {
        self.0.new_span(attrs)
    }
    fn record(&self, span: &Id, values: &Record<'_>) {
        self.0.record(span, values)
    }
    fn record_follows_from(&self, span: &Id, follows: &Id) {
        self.0.record_follows_from(span, follows)
    }
    fn event(&self, event: &Event<'_>) {
        self.0.event(event)
    }
    fn enter(&self, span: &Id) {
        self.0.enter(span)
    }
    fn exit(&self, span: &Id) {
        self.0.exit(span)
    }
}

/// The captured lines whose `job` field is `job_id`, in order: the job's own (`callbacks`
/// false) or its callback's deliveries (which carry a `delivery` id).
fn lines_of(job_id: &str, callbacks: bool) -> Vec<Line> {
    capture()
        .lines
        .lock()
        .map(|l| {
            l.iter()
                .filter(|x| x.get("job") == Some(job_id))
                .filter(|x| x.get("delivery").is_some() == callbacks)
                .cloned()
                .collect()
        })
        .unwrap_or_default()
}

async fn job_run_to_success_is_logged(db: &TestDb) {
    let cap = capture();
    // no worker loops: the test runs the one worker step
    let svc = service(db, 0).await;
    let c = &svc.client;
    let org = svc
        .store
        .org_by_name("survey-co")
        .await
        .unwrap_or_else(|e| panic!("{e}"))
        .unwrap_or_else(|| panic!("the service's organisation"));
    let sim = simulate_uav(&db.data.join("sim"));
    let (_sensor, flight_id) = sensor_and_flight(c, &sim, "logged").await;
    let job = queue(
        c,
        &flight_id,
        json!({ "type": "georeference", "callback_url": "http://127.0.0.1:9/hook" }),
    )
    .await;
    let job_id = job["id"].as_str().unwrap_or_default().to_string();
    let outcomes = crate::service::run_until_idle(&svc.store).await;
    assert_eq!(
        outcomes.last(),
        Some(&Outcome::Ran {
            job_id: job_id.clone(),
            state: "succeeded".into()
        }),
        "{outcomes:?}"
    );

    let lines = lines_of(&job_id, false);
    let messages: Vec<&str> = lines.iter().map(|l| l.message.as_str()).collect();
    let at = |m: &str| {
        messages
            .iter()
            .position(|x| *x == m)
            .unwrap_or_else(|| panic!("no {m:?} among {messages:?}"))
    };
    // the state changes, in order: claimed and split, each line claimed, run and ended, the
    // job claimed again and joined
    let claimed = at("job claimed");
    let split = at("job split into line tasks");
    let line = at("line claimed");
    let stage = at("job stage changed");
    let line_done = at("line succeeded");
    let georeferenced = at("strips georeferenced");
    let succeeded = at("job succeeded");
    assert!(
        claimed < split
            && split < line
            && line < stage
            && stage < line_done
            && line_done < georeferenced
            && georeferenced < succeeded,
        "{messages:?}"
    );
    let lines_run = messages.iter().filter(|m| **m == "line succeeded").count();
    assert_eq!(
        lines[split].get("lines"),
        Some(lines_run.to_string().as_str())
    );
    assert_eq!(
        messages.iter().filter(|m| **m == "job claimed").count(),
        2,
        "{messages:?}"
    );
    assert_eq!(lines[line].get("line"), Some("1"));
    assert_eq!(lines[stage].get("stage"), Some("georeferencing"));
    assert_eq!(lines[succeeded].get("stage"), Some("joining"));
    let stored = svc
        .store
        .artifacts(&job_id)
        .await
        .unwrap_or_else(|e| panic!("{e}"));
    assert!(!stored.is_empty());
    assert_eq!(
        lines[succeeded].get("artifacts"),
        Some(stored.len().to_string().as_str())
    );
    // every line says which job, flight, organisation, attempt and kind
    for l in &lines {
        assert_eq!(l.get("flight"), Some(flight_id.as_str()), "{l:?}");
        assert_eq!(l.get("org"), Some(org.id.as_str()), "{l:?}");
        assert_eq!(l.get("attempt"), Some("1"), "{l:?}");
        assert_eq!(l.get("kind"), Some("georeference"), "{l:?}");
        assert!(l.get("stage").is_some(), "{l:?}");
    }
    // the callback's delivery to a closed port: a line with its delivery id and attempt
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
    let delivery = loop {
        if let Some(l) = lines_of(&job_id, true).into_iter().next() {
            break l;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "no callback line for {job_id}"
        );
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    };
    assert_eq!(
        delivery.message, "callback not delivered; retried later",
        "{delivery:?}"
    );
    assert_eq!(delivery.get("attempt"), Some("1"), "{delivery:?}");
    assert_eq!(delivery.get("org"), Some(org.id.as_str()), "{delivery:?}");
    assert!(
        delivery.get("error").is_some_and(|e| !e.is_empty()),
        "{delivery:?}"
    );
    // no secret, wherever it is
    let all = cap.lines.lock().map(|l| l.clone()).unwrap_or_default();
    for l in &all {
        for v in l.fields.values().chain([&l.message]) {
            assert!(!v.contains(&org.callback_secret), "{l:?}");
            assert!(!v.contains("127.0.0.1:9/hook"), "{l:?}");
        }
    }
    svc.store.close().await;
    svc.running.shutdown().await;
}

on_both_databases!(
    a_job_run_to_success_logs_its_state_changes_under_its_id_on_sqlite,
    a_job_run_to_success_logs_its_state_changes_under_its_id_on_postgres,
    job_run_to_success_is_logged
);
