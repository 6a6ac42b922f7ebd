//! The console's HTTP side (axum on tokio): the embedded page, `GET /api/run` (a JSON
//! snapshot), `GET /events` (server-sent events: the run after every recorded event, the arms
//! ten times a second, who controls), `POST /api/stop`, `POST /api/confirm`, and the run's
//! overlay and frame images. One page controls at a time (the first connected; the next in
//! line when it leaves); the others are read-only viewers. Bound to loopback, requests must
//! name a loopback host (no DNS rebinding); bound elsewhere, every request needs the token.

use super::Shared;
use crate::organize::executor::Confirmation;
use axum::extract::{Path as UrlPath, Request, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::middleware::Next;
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Deserialize;
use serde_json::{Value, json};
use std::convert::Infallible;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, SystemTime, UNIX_EPOCH};
use tokio::sync::broadcast;

const INDEX: &str = include_str!("assets/index.html");
const APP_JS: &str = include_str!("assets/app.js");
const STYLE: &str = include_str!("assets/style.css");

/// Header naming the page that sends a control request.
pub const CLIENT_HEADER: &str = "x-agdo-client";
/// Header carrying the console token (the `token` query parameter works too).
pub const TOKEN_HEADER: &str = "x-agdo-token";

/// One message for every open page.
#[derive(Clone, Debug)]
pub struct Push {
    pub kind: &'static str,
    pub data: Arc<str>,
}

/// The pages connected to `/events`, in order of arrival; the first controls.
#[derive(Debug, Default)]
pub struct Clients {
    order: Vec<String>,
}

impl Clients {
    pub fn controller(&self) -> Option<&str> {
        self.order.first().map(String::as_str)
    }

    /// Pages connected now.
    pub fn pages(&self) -> usize {
        self.order.len()
    }
}

pub fn router(shared: Arc<Shared>) -> Router {
    Router::new()
        .route("/", get(|| async { ([(header::CONTENT_TYPE, "text/html; charset=utf-8")], INDEX) }))
        .route("/app.js", get(|| async { ([(header::CONTENT_TYPE, "text/javascript; charset=utf-8")], APP_JS) }))
        .route("/style.css", get(|| async { ([(header::CONTENT_TYPE, "text/css; charset=utf-8")], STYLE) }))
        .route("/api/run", get(run_snapshot))
        .route("/events", get(events))
        .route("/api/stop", post(stop))
        .route("/api/confirm", post(confirm))
        .route("/files/{run}/{*path}", get(file))
        .layer(axum::middleware::from_fn_with_state(shared.clone(), guard))
        .with_state(shared)
}

fn error(status: StatusCode, message: impl Into<String>) -> Response {
    (status, Json(json!({"error": message.into()}))).into_response()
}

/// Equal strings, compared in time independent of where they differ.
fn same(a: &str, b: &str) -> bool {
    a.len() == b.len() && a.bytes().zip(b.bytes()).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

fn query_param(query: Option<&str>, name: &str) -> Option<String> {
    query?.split('&').filter_map(|kv| kv.split_once('=')).find(|(k, _)| *k == name).map(|(_, v)| v.to_owned())
}

/// Token and host checks in front of every route.
async fn guard(State(shared): State<Arc<Shared>>, request: Request, next: Next) -> Response {
    if let Some(token) = &shared.token {
        let given = request
            .headers()
            .get(TOKEN_HEADER)
            .and_then(|v| v.to_str().ok())
            .map(str::to_owned)
            .or_else(|| query_param(request.uri().query(), "token"));
        if !given.as_deref().is_some_and(|g| same(g, token)) {
            return error(StatusCode::UNAUTHORIZED, "missing or wrong console token (printed when the run started)");
        }
    } else {
        // Loopback only: a page of another site that resolves its name to 127.0.0.1 is refused.
        let host = request.headers().get(header::HOST).and_then(|v| v.to_str().ok()).unwrap_or("");
        let name = host.rsplit_once(':').map(|(h, _)| h).unwrap_or(host);
        if !matches!(name, "127.0.0.1" | "localhost" | "[::1]") && !name.starts_with("127.") {
            return error(StatusCode::FORBIDDEN, format!("host `{host}` is not a loopback name"));
        }
    }
    next.run(request).await
}

async fn run_snapshot(State(shared): State<Arc<Shared>>) -> Json<Value> {
    Json(shared.full_snapshot())
}

/// The page's id, if it is the controlling one; else the refusal.
fn controller(shared: &Shared, headers: &HeaderMap) -> Result<String, Response> {
    let id = headers.get(CLIENT_HEADER).and_then(|v| v.to_str().ok()).unwrap_or("");
    let clients = shared.clients.lock().map_err(|_| error(StatusCode::INTERNAL_SERVER_ERROR, "console state"))?;
    match clients.controller() {
        Some(c) if !id.is_empty() && same(c, id) => Ok(id.to_owned()),
        _ => Err(error(StatusCode::FORBIDDEN, "this page is a read-only viewer: another page controls the run")),
    }
}

/// Leaves the list of pages when its event stream is dropped (the tab closed).
struct Presence {
    shared: Arc<Shared>,
    id: String,
}

impl Drop for Presence {
    fn drop(&mut self) {
        if let Ok(mut c) = self.shared.clients.lock() {
            c.order.retain(|i| *i != self.id);
        }
        self.shared.push_clients();
    }
}

struct Stream {
    first: Vec<Event>,
    rx: broadcast::Receiver<Push>,
    shared: Arc<Shared>,
    _presence: Presence,
}

async fn events(State(shared): State<Arc<Shared>>) -> impl IntoResponse {
    let id = format!("{:032x}", rand::random::<u128>());
    let rx = shared.tx.subscribe();
    if let Ok(mut c) = shared.clients.lock() {
        c.order.push(id.clone());
    }
    let hello = json!({"client": id});
    let first = vec![
        Event::default().event("hello").data(hello.to_string()),
        Event::default().event("run").data(shared.run_json()),
        Event::default().event("arms").data(shared.arms_json()),
    ];
    shared.push_clients();
    let state = Stream { first, rx, shared: shared.clone(), _presence: Presence { shared, id } };
    let stream = futures::stream::unfold(state, |mut st| async move {
        if !st.first.is_empty() {
            let e = st.first.remove(0);
            return Some((Ok::<_, Infallible>(e), st));
        }
        match st.rx.recv().await {
            Ok(p) => Some((Ok(Event::default().event(p.kind).data(&*p.data)), st)),
            // A slow page missed messages: the whole run again brings it up to date.
            Err(broadcast::error::RecvError::Lagged(_)) => {
                let e = Event::default().event("run").data(st.shared.run_json());
                Some((Ok(e), st))
            }
            Err(broadcast::error::RecvError::Closed) => None,
        }
    });
    // A short keep-alive notices a closed tab within a second or two.
    Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(1)))
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct StopBody {
    /// When the button was clicked, in the page's clock (ms since the Unix epoch).
    clicked_at_ms: Option<f64>,
}

fn epoch_ms(t: SystemTime) -> f64 {
    t.duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64() * 1e3).unwrap_or(0.0)
}

fn round3(x: f64) -> f64 {
    (x * 1e3).round() / 1e3
}

async fn stop(State(shared): State<Arc<Shared>>, headers: HeaderMap, body: Option<Json<StopBody>>) -> Response {
    let received = SystemTime::now();
    let client = match controller(&shared, &headers) {
        Ok(c) => c,
        Err(r) => return r,
    };
    shared.stop_requested.store(true, Ordering::SeqCst);
    let clicked = body.and_then(|b| b.clicked_at_ms).filter(|c| c.is_finite());
    let after = |t: SystemTime| clicked.map(|c| round3(epoch_ms(t) - c));
    let record = |kind: &str, event: &Value| {
        if let Ok(inbox) = shared.inbox.lock()
            && let Some(inbox) = inbox.as_ref()
        {
            inbox.send(kind, event.clone());
        }
    };
    // The request is recorded before the stop goes out, so it precedes what the stop causes.
    let asked = json!({"source": "console", "client": &client[..8], "stamp": epoch_ms(received),
                       "timings_ms": {"clicked_at": clicked, "received_after_click": after(received)}});
    record("operator_stop", &asked);
    let link = shared.link.lock().ok().and_then(|l| l.clone());
    let report = match &link {
        Some(l) => Some(l.stop("operator stop from the console").await),
        None => None,
    };
    shared.answer_gate(Confirmation::Abort, "stop");
    if let Ok(mut v) = shared.view.lock() {
        v.stopping();
    }
    shared.push_run();
    let (arms, sent, answered, err) = match &report {
        Some(Ok(r)) => ("both", after(r.sent_at), after(r.answered_at), r.error.clone()),
        Some(Err(e)) => ("none", None, None, Some(format!("{e:#}"))),
        None => ("none", None, None, Some("no arms: a dry run sends nothing".to_owned())),
    };
    let event = json!({
        "source": "console", "client": &client[..8], "arms": arms, "error": err,
        "timings_ms": {"clicked_at": clicked, "received_after_click": after(received),
                       "sent_after_click": sent, "answered_after_click": answered},
    });
    record("arms_stopped", &event);
    let status = if report.as_ref().is_some_and(|r| r.as_ref().is_ok_and(|r| r.error.is_none())) {
        StatusCode::OK
    } else {
        StatusCode::CONFLICT
    };
    (status, Json(event)).into_response()
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ConfirmBody {
    step: String,
    choice: String,
}

async fn confirm(State(shared): State<Arc<Shared>>, headers: HeaderMap, Json(body): Json<ConfirmBody>) -> Response {
    if let Err(r) = controller(&shared, &headers) {
        return r;
    }
    let choice = match body.choice.as_str() {
        "approve" => Confirmation::Approve,
        "reground" | "re-ground" => Confirmation::Reground,
        "skip" => Confirmation::Skip,
        "abort" => Confirmation::Abort,
        other => {
            return error(
                StatusCode::BAD_REQUEST,
                format!("unknown choice `{other}`: approve, reground, skip or abort"),
            );
        }
    };
    let waiting = shared.view.lock().ok().and_then(|v| v.gate_step());
    match waiting {
        Some(step) if step == body.step => {
            if shared.answer_gate(choice, "console") {
                Json(json!({"step": step, "choice": body.choice})).into_response()
            } else {
                error(StatusCode::CONFLICT, format!("step `{step}` was answered already"))
            }
        }
        Some(step) => error(StatusCode::CONFLICT, format!("step `{step}` awaits confirmation, not `{}`", body.step)),
        None => error(StatusCode::CONFLICT, "no step awaits confirmation"),
    }
}

/// `overlays/<name>.png` or `frames/<id>/rgb.png` of the current run; a frame id stands for
/// the newest stored frame not after it (a still scene is stored once).
async fn file(State(shared): State<Arc<Shared>>, UrlPath((run, path)): UrlPath<(u64, String)>) -> Response {
    let (current, dir) = match (shared.view.lock(), shared.run_dir.lock()) {
        (Ok(v), Ok(d)) => (v.run, d.clone()),
        _ => return error(StatusCode::INTERNAL_SERVER_ERROR, "console state"),
    };
    if run != current {
        return error(StatusCode::GONE, format!("run {run} is over; the console shows run {current}"));
    }
    let parts: Vec<&str> = path.split('/').collect();
    let plain = |s: &str| !s.is_empty() && s.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c));
    let target = match parts[..] {
        ["overlays", name] if plain(name) && name.ends_with(".png") && !name.starts_with('.') => {
            dir.join("overlays").join(name)
        }
        ["frames", id, "rgb.png"] => match id.parse::<u64>() {
            Ok(id) => match stored_frame(&dir, id) {
                Some(p) => p,
                None => return error(StatusCode::NOT_FOUND, format!("no stored frame up to {id}")),
            },
            Err(_) => return error(StatusCode::BAD_REQUEST, format!("frame id `{id}` is not a number")),
        },
        _ => {
            return error(
                StatusCode::NOT_FOUND,
                format!("no such file `{path}`: overlays/*.png or frames/<id>/rgb.png"),
            );
        }
    };
    match tokio::fs::read(&target).await {
        Ok(bytes) => {
            ([(header::CONTENT_TYPE, "image/png"), (header::CACHE_CONTROL, "no-cache")], bytes).into_response()
        }
        Err(e) => error(StatusCode::NOT_FOUND, format!("{}: {e}", target.display())),
    }
}

fn stored_frame(run_dir: &std::path::Path, id: u64) -> Option<std::path::PathBuf> {
    let best = std::fs::read_dir(run_dir.join("frames"))
        .ok()?
        .filter_map(|e| e.ok())
        .filter_map(|e| e.file_name().to_str().and_then(|n| n.parse::<u64>().ok()))
        .filter(|n| *n <= id)
        .max()?;
    Some(run_dir.join("frames").join(best.to_string()).join("rgb.png"))
}
