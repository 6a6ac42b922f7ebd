//! The grounding service over Zenoh: a [`GroundingServer`] answers grounding queries with any
//! `GroundingPlugin` (typically a learned model on a GPU machine), and the [`RemotePlugin`]
//! (registry name `remote`) implements the same plugin contract on the planner's side by
//! querying it, so the model runs where the GPU is and the planner runs next to the robot.
//!
//! Wire format (full description in `robots/remote.md`, codec in [`wire`]), under a service
//! key `KEY`:
//! - `KEY/describe`: query without payload; the answer (`application/json;agdo.grounding.describe/1`)
//!   holds the served plugin's name, its vocabulary and its weights hash.
//! - `KEY/ground`: query with a request (`application/octet-stream;agdo.grounding.request/1`):
//!   `GRDQ`, u32 LE header length, JSON header (request id, frame id, prompts, block lengths,
//!   optional intrinsics), the colour image as PNG, optionally the depth image as 16-bit PNG in
//!   millimetres. The reply (`application/octet-stream;agdo.grounding.reply/1`): `GRDR`, u32 LE
//!   header length, JSON header (request id, frame id, plugin, per prompt its width and
//!   height), then per prompt the confidence and the heatmap rows, all f32 LE. A failure is an
//!   error reply (`application/json;agdo.grounding.error/1`) holding one kind per
//!   `GroundingError` variant (or `bad_request`), which the remote plugin turns back into the
//!   same variant.
//!
//! Everything here is synchronous (`zenoh::Wait`), so the plugin works from a plain planner
//! thread; the server grounds on its own worker thread, one request at a time.

pub mod wire;

use agdo_core::{Affordance, Frame, Grounding, GroundingError, GroundingPlugin, PluginConfig, PluginRegistry};
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, mpsc};
use std::time::{Duration, Instant};
use wire::{ErrorKind, WireError};
use zenoh::query::{ConsolidationMode, Querier, Query, Queryable};
use zenoh::{Session, Wait};

/// Registry name of the remote plugin.
pub const NAME: &str = "remote";
/// Default time one grounding query may take (a learned model on CPU needs seconds).
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(10);
/// Default time to find the server when the plugin is built.
pub const DEFAULT_CONNECT_TIMEOUT: Duration = Duration::from_secs(5);
/// The options the remote plugin reads from `PluginConfig::options`.
pub const OPTIONS: [&str; 6] = ["key", "timeout_ms", "connect_timeout_ms", "zenoh_config", "connect", "settings"];

/// Why the service or the remote plugin could not do its work.
#[derive(Debug, thiserror::Error)]
pub enum RemoteError {
    #[error("grounding service key `{key}`: {reason}")]
    Key { key: String, reason: String },
    #[error("zenoh configuration {origin}: {reason}")]
    Config { origin: String, reason: String },
    #[error("zenoh {what}: {reason}")]
    Zenoh { what: String, reason: String },
    #[error("no grounding server answered on `{key}` within {timeout_ms} ms")]
    NoServer { key: String, timeout_ms: u64 },
    #[error("grounding server on `{key}` did not reply within {timeout_ms} ms")]
    Timeout { key: String, timeout_ms: u64 },
    #[error("grounding server on `{key}` sent a bad answer: {source}")]
    BadReply { key: String, source: WireError },
    #[error(transparent)]
    Wire(#[from] WireError),
    #[error("grounding service worker: {0}")]
    Worker(String),
}

fn zerr(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> RemoteError {
    let what = what.into();
    move |e| RemoteError::Zenoh { what, reason: e.to_string() }
}

fn backend(reason: impl std::fmt::Display) -> GroundingError {
    GroundingError::Backend { plugin: NAME.into(), reason: reason.to_string() }
}

/// The two key expressions of a service key.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceKeys {
    pub base: String,
    pub ground: String,
    pub describe: String,
}

impl ServiceKeys {
    /// Validate a service key: a non-empty Zenoh key without wildcards or empty chunks.
    pub fn new(key: &str) -> Result<Self, RemoteError> {
        let bad = |reason: &str| RemoteError::Key { key: key.to_owned(), reason: reason.to_owned() };
        if key.is_empty() {
            return Err(bad("is empty"));
        }
        if key.split('/').any(str::is_empty) {
            return Err(bad("has an empty chunk (leading, trailing or doubled `/`)"));
        }
        if let Some(c) = key.chars().find(|c| matches!(c, '*' | '$' | '?' | '#') || c.is_whitespace()) {
            return Err(bad(&format!("may not contain `{c}`")));
        }
        let ground = format!("{key}/ground");
        zenoh::key_expr::KeyExpr::try_from(ground.as_str()).map_err(|e| bad(&e.to_string()))?;
        Ok(Self { base: key.to_owned(), ground, describe: format!("{key}/describe") })
    }
}

/// A Zenoh configuration: from a Zenoh JSON5 file when given, else the defaults; explicit
/// `listen` / `connect` endpoints replace the file's and turn multicast scouting and gossip
/// off, so only the named peers are reached.
pub fn session_config(
    file: Option<&Path>,
    listen: &[String],
    connect: &[String],
) -> Result<zenoh::Config, RemoteError> {
    let origin = file.map(|p| p.display().to_string()).unwrap_or_else(|| "(defaults)".into());
    let err = |e: zenoh::Error| RemoteError::Config { origin: origin.clone(), reason: e.to_string() };
    let mut config = match file {
        Some(p) => zenoh::Config::from_file(p).map_err(err)?,
        None => zenoh::Config::default(),
    };
    for endpoint in listen.iter().chain(connect) {
        if !endpoint.contains('/') {
            return Err(RemoteError::Config {
                origin: origin.clone(),
                reason: format!("endpoint `{endpoint}` must look like tcp/HOST:PORT"),
            });
        }
    }
    if !listen.is_empty() || !connect.is_empty() {
        let json = |v: &[String]| serde_json::Value::from(v.to_vec()).to_string();
        config.insert_json5("scouting/multicast/enabled", "false").map_err(err)?;
        config.insert_json5("scouting/gossip/enabled", "false").map_err(err)?;
        if !listen.is_empty() {
            config.insert_json5("listen/endpoints", &json(listen)).map_err(err)?;
        }
        if !connect.is_empty() {
            config.insert_json5("connect/endpoints", &json(connect)).map_err(err)?;
        }
    }
    Ok(config)
}

/// Open a session, blocking (callable from any non-async thread).
pub fn open_session(config: zenoh::Config) -> Result<Session, RemoteError> {
    zenoh::open(config).wait().map_err(zerr("opening the session"))
}

/// Serves one plugin on a service key until stopped or dropped.
pub struct GroundingServer {
    keys: ServiceKeys,
    plugin: String,
    served: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
    worker: Option<std::thread::JoinHandle<()>>,
    queryables: Vec<Queryable<()>>,
}

impl GroundingServer {
    /// Declare `KEY/ground` and `KEY/describe` on `session` and start the worker thread.
    #[tracing::instrument(skip(session, plugin), fields(plugin = plugin.name()))]
    pub fn serve(session: &Session, key: &str, plugin: Box<dyn GroundingPlugin>) -> Result<Self, RemoteError> {
        let keys = ServiceKeys::new(key)?;
        let name = plugin.name().to_owned();
        let describe = wire::encode_describe(&name, plugin.vocabulary(), plugin.weights_hash())?;
        let (queue, requests) = mpsc::channel::<Query>();
        let ground = session
            .declare_queryable(keys.ground.clone())
            .callback(move |query| {
                if queue.send(query).is_err() {
                    tracing::warn!("grounding worker gone; query dropped");
                }
            })
            .wait()
            .map_err(zerr(format!("grounding queryable on `{}`", keys.ground)))?;
        let describe_queryable = session
            .declare_queryable(keys.describe.clone())
            .callback(move |query| {
                let reply = query.reply(query.key_expr().clone(), describe.clone()).encoding(wire::describe_encoding());
                if let Err(e) = reply.wait() {
                    tracing::warn!(error = %e, "describe reply failed");
                }
            })
            .wait()
            .map_err(zerr(format!("describe queryable on `{}`", keys.describe)))?;
        let served = Arc::new(AtomicU64::new(0));
        let stop = Arc::new(AtomicBool::new(false));
        let worker = {
            let (served, stop) = (served.clone(), stop.clone());
            std::thread::Builder::new()
                .name(format!("grounding {}", keys.base))
                .spawn(move || {
                    while !stop.load(Ordering::Relaxed) {
                        match requests.recv_timeout(Duration::from_millis(100)) {
                            Ok(query) => {
                                // Counted before the reply leaves, so that whoever got an
                                // answer sees it counted.
                                served.fetch_add(1, Ordering::Relaxed);
                                answer(plugin.as_ref(), &query);
                            }
                            Err(mpsc::RecvTimeoutError::Timeout) => continue,
                            Err(mpsc::RecvTimeoutError::Disconnected) => break,
                        }
                    }
                })
                .map_err(|e| RemoteError::Worker(e.to_string()))?
        };
        tracing::info!(key = %keys.base, "grounding service up");
        Ok(Self {
            keys,
            plugin: name,
            served,
            stop,
            worker: Some(worker),
            queryables: vec![ground, describe_queryable],
        })
    }

    pub fn keys(&self) -> &ServiceKeys {
        &self.keys
    }

    /// Name of the served plugin.
    pub fn plugin(&self) -> &str {
        &self.plugin
    }

    /// Grounding queries answered so far (replies and error replies).
    pub fn served(&self) -> u64 {
        self.served.load(Ordering::Relaxed)
    }

    /// Whether the worker thread is still running.
    pub fn is_running(&self) -> bool {
        self.worker.as_ref().is_some_and(|w| !w.is_finished())
    }

    /// Undeclare the queryables and wait for the request in progress to finish.
    pub fn stop(mut self) -> Result<(), RemoteError> {
        self.shutdown()
    }

    fn shutdown(&mut self) -> Result<(), RemoteError> {
        let mut first_error = None;
        for q in self.queryables.drain(..) {
            if let Err(e) = q.undeclare().wait() {
                first_error.get_or_insert(RemoteError::Zenoh {
                    what: "undeclaring a queryable".into(),
                    reason: e.to_string(),
                });
            }
        }
        self.stop.store(true, Ordering::Relaxed);
        if let Some(worker) = self.worker.take()
            && worker.join().is_err()
        {
            first_error.get_or_insert(RemoteError::Worker("the grounding worker panicked".into()));
        }
        first_error.map_or(Ok(()), Err)
    }
}

impl Drop for GroundingServer {
    fn drop(&mut self) {
        if let Err(e) = self.shutdown() {
            tracing::warn!(error = %e, "stopping the grounding service");
        }
    }
}

/// Ground one query and reply (or reply with the typed error).
#[tracing::instrument(skip_all, fields(plugin = plugin.name()))]
fn answer(plugin: &dyn GroundingPlugin, query: &Query) {
    let started = Instant::now();
    let (request_id, result) = match read_request(query) {
        Ok(request) => (Some(request.request_id), ground_guarded(plugin, &request)),
        Err(e) => {
            tracing::warn!(error = %e, "unreadable grounding request");
            (None, Err(ErrorKind::BadRequest { reason: e.to_string() }))
        }
    };
    let sent = match result {
        Ok(bytes) => query.reply(query.key_expr().clone(), bytes).encoding(wire::reply_encoding()).wait(),
        Err(kind) => {
            tracing::info!(?request_id, error = ?kind, "grounding failed");
            match wire::encode_error(request_id, kind) {
                Ok(bytes) => query.reply_err(bytes).encoding(wire::error_encoding()).wait(),
                Err(e) => query.reply_err(e.to_string()).wait(),
            }
        }
    };
    if let Err(e) = sent {
        tracing::warn!(error = %e, "grounding reply failed");
    }
    tracing::debug!(?request_id, ms = started.elapsed().as_secs_f64() * 1e3, "grounding query answered");
}

fn read_request(query: &Query) -> Result<wire::GroundRequest, WireError> {
    wire::check_encoding("grounding request", query.encoding(), &wire::request_encoding())?;
    let payload = query
        .payload()
        .ok_or_else(|| WireError::Malformed { what: "grounding request", reason: "query without payload".into() })?;
    wire::decode_request(&payload.to_bytes())
}

/// Run the plugin, turning a panic inside it into a backend error, and check its answer.
fn ground_guarded(plugin: &dyn GroundingPlugin, request: &wire::GroundRequest) -> Result<Vec<u8>, ErrorKind> {
    let call = std::panic::AssertUnwindSafe(|| plugin.ground(&request.frame, &request.prompts));
    let backend = |reason: String| ErrorKind::Backend { plugin: plugin.name().to_owned(), reason };
    let groundings = match std::panic::catch_unwind(call) {
        Ok(Ok(g)) => g,
        Ok(Err(e)) => return Err(ErrorKind::from(&e)),
        Err(panic) => {
            let msg = panic
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| panic.downcast_ref::<&str>().copied())
                .unwrap_or("(no message)");
            return Err(backend(format!("the plugin panicked: {msg}")));
        }
    };
    check_answer(&request.prompts, &groundings).map_err(backend)?;
    wire::encode_reply(request.request_id, request.frame.id, plugin.name(), &groundings)
        .map_err(|e| backend(e.to_string()))
}

/// One grounding per prompt, in order.
fn check_answer(prompts: &[Affordance], groundings: &[Grounding]) -> Result<(), String> {
    if groundings.len() != prompts.len() {
        return Err(format!("answered {} groundings for {} prompts", groundings.len(), prompts.len()));
    }
    if let Some((p, g)) = prompts.iter().zip(groundings).find(|(p, g)| **p != g.prompt) {
        return Err(format!("answered `{}` where `{p}` was asked", g.prompt));
    }
    Ok(())
}

/// Where and how patiently the remote plugin asks.
#[derive(Debug, Clone, PartialEq)]
pub struct RemoteOptions {
    pub key: String,
    /// Longest wait for one grounding reply.
    pub timeout: Duration,
    /// Longest wait to find the server and read its description.
    pub connect_timeout: Duration,
}

impl RemoteOptions {
    pub fn new(key: &str) -> Self {
        Self { key: key.to_owned(), timeout: DEFAULT_TIMEOUT, connect_timeout: DEFAULT_CONNECT_TIMEOUT }
    }
}

/// The planner's side: a `GroundingPlugin` whose answers come from a [`GroundingServer`].
pub struct RemotePlugin {
    keys: ServiceKeys,
    served: String,
    vocabulary: Vec<Affordance>,
    weights_hash: Option<String>,
    timeout: Duration,
    querier: Querier<'static>,
    next_request: AtomicU64,
    _session: Session,
}

/// Zenoh ends a query that ran out of time with an error reply of its own: `Timeout`, in
/// `zenoh/string` from the local session or the default encoding from a router.
fn is_zenoh_timeout(error: &zenoh::query::ReplyError) -> bool {
    *error.encoding() != wire::error_encoding() && error.payload().to_bytes().as_ref() == b"Timeout"
}

/// Wait until `querier` matches a queryable, or `deadline`.
fn wait_matching(querier: &Querier<'static>, deadline: Instant) -> Result<bool, RemoteError> {
    let listener = querier.matching_listener().wait().map_err(zerr("matching listener"))?;
    if querier.matching_status().wait().map_err(zerr("matching status"))?.matching() {
        return Ok(true);
    }
    loop {
        match listener.recv_deadline(deadline) {
            Ok(Some(status)) if status.matching() => return Ok(true),
            Ok(Some(_)) => continue,
            Ok(None) | Err(_) => return Ok(false),
        }
    }
}

impl RemotePlugin {
    /// Find the server on `options.key`, read its description and prepare the querier.
    #[tracing::instrument(skip(session), fields(key = %options.key))]
    pub fn connect(session: &Session, options: &RemoteOptions) -> Result<Self, RemoteError> {
        let keys = ServiceKeys::new(&options.key)?;
        let deadline = Instant::now() + options.connect_timeout;
        let no_server =
            || RemoteError::NoServer { key: keys.base.clone(), timeout_ms: options.connect_timeout.as_millis() as u64 };
        let describer = session
            .declare_querier(keys.describe.clone())
            .timeout(options.connect_timeout)
            .wait()
            .map_err(zerr(format!("describe querier on `{}`", keys.describe)))?;
        if !wait_matching(&describer, deadline)? {
            return Err(no_server());
        }
        let replies = describer.get().wait().map_err(zerr("describe query"))?;
        let reply = replies.recv_deadline(deadline).ok().flatten().ok_or_else(no_server)?;
        let bad = |source: WireError| RemoteError::BadReply { key: keys.base.clone(), source };
        let describe = match reply.result() {
            Ok(sample) => {
                wire::check_encoding("describe answer", Some(sample.encoding()), &wire::describe_encoding())
                    .map_err(bad)?;
                wire::decode_describe(&sample.payload().to_bytes()).map_err(bad)?
            }
            Err(e) if is_zenoh_timeout(e) => return Err(no_server()),
            Err(e) => {
                let reason = format!("error reply: {}", String::from_utf8_lossy(&e.payload().to_bytes()));
                return Err(bad(WireError::Malformed { what: "describe answer", reason }));
            }
        };
        let querier = session
            .declare_querier(keys.ground.clone())
            .timeout(options.timeout)
            .consolidation(ConsolidationMode::None)
            .wait()
            .map_err(zerr(format!("grounding querier on `{}`", keys.ground)))?;
        if !wait_matching(&querier, deadline)? {
            return Err(no_server());
        }
        tracing::info!(plugin = %describe.plugin, prompts = describe.vocabulary.len(), "connected to grounding service");
        Ok(Self {
            keys,
            served: describe.plugin,
            vocabulary: describe.vocabulary,
            weights_hash: describe.weights_hash,
            timeout: options.timeout,
            querier,
            next_request: AtomicU64::new(1),
            _session: session.clone(),
        })
    }

    /// Build from a plugin configuration: options `key` (required), `timeout_ms`,
    /// `connect_timeout_ms`, and where to reach the server: `settings` (the command plane's
    /// settings file, so the session enforces its access control: only the grounding role
    /// may answer), or `zenoh_config` (a Zenoh JSON5 file) and `connect` (endpoints,
    /// comma-separated; multicast scouting off). Opens its own session.
    pub fn from_config(cfg: &PluginConfig) -> Result<Self, GroundingError> {
        let needs = |what: String| GroundingError::MissingConfig { plugin: NAME.into(), what };
        if let Some(unknown) = cfg.options.keys().find(|k| !OPTIONS.contains(&k.as_str())) {
            return Err(needs(format!("only the options {} (got `{unknown}`)", OPTIONS.join(", "))));
        }
        let key = cfg.options.get("key").ok_or_else(|| needs("option `key` (the service key of the server)".into()))?;
        let millis = |name: &str, default: Duration| -> Result<Duration, GroundingError> {
            match cfg.options.get(name) {
                None => Ok(default),
                Some(text) => match text.parse::<u64>() {
                    Ok(ms) if ms > 0 => Ok(Duration::from_millis(ms)),
                    _ => Err(needs(format!("option `{name}` as a positive number of milliseconds (got `{text}`)"))),
                },
            }
        };
        let options = RemoteOptions {
            key: key.clone(),
            timeout: millis("timeout_ms", DEFAULT_TIMEOUT)?,
            connect_timeout: millis("connect_timeout_ms", DEFAULT_CONNECT_TIMEOUT)?,
        };
        let connect: Vec<String> = cfg
            .options
            .get("connect")
            .map(|list| list.split(',').map(str::trim).filter(|s| !s.is_empty()).map(str::to_owned).collect())
            .unwrap_or_default();
        let file = cfg.options.get("zenoh_config").map(Path::new);
        let config = match cfg.options.get("settings") {
            Some(_) if file.is_some() || !connect.is_empty() => {
                return Err(needs("either option `settings` or `zenoh_config` / `connect`, not both".into()));
            }
            Some(path) => crate::config::Settings::load(Path::new(path))
                .and_then(|s| s.to_zenoh(crate::config::Role::Planner))
                .map_err(backend)?,
            None => session_config(file, &[], &connect).map_err(backend)?,
        };
        let session = open_session(config).map_err(backend)?;
        Self::connect(&session, &options).map_err(backend)
    }

    /// Name of the plugin the server runs.
    pub fn served_plugin(&self) -> &str {
        &self.served
    }

    pub fn keys(&self) -> &ServiceKeys {
        &self.keys
    }

    fn ask(&self, frame: &Frame, prompts: &[Affordance]) -> Result<Vec<Grounding>, GroundingError> {
        if prompts.is_empty() {
            return Ok(Vec::new());
        }
        let request_id = self.next_request.fetch_add(1, Ordering::Relaxed);
        let payload = wire::encode_request(request_id, frame, prompts)
            .map_err(|e| GroundingError::BadFrame { plugin: NAME.into(), reason: e.to_string() })?;
        let key = self.keys.base.clone();
        let timeout_ms = self.timeout.as_millis() as u64;
        let matching = self.querier.matching_status().wait().map_err(|e| backend(zerr("matching status")(e)))?;
        if !matching.matching() {
            return Err(backend(RemoteError::NoServer { key, timeout_ms: 0 }));
        }
        let started = Instant::now();
        let replies = self
            .querier
            .get()
            .payload(payload)
            .encoding(wire::request_encoding())
            .wait()
            .map_err(|e| backend(zerr("grounding query")(e)))?;
        // Zenoh ends the query at the timeout; the margin covers its timer.
        let reply = match replies.recv_deadline(started + self.timeout + Duration::from_millis(250)) {
            Ok(Some(reply)) => reply,
            Ok(None) => return Err(backend(RemoteError::Timeout { key, timeout_ms })),
            Err(_) if started.elapsed() + Duration::from_millis(50) >= self.timeout => {
                return Err(backend(RemoteError::Timeout { key, timeout_ms }));
            }
            Err(_) => return Err(backend(RemoteError::NoServer { key, timeout_ms })),
        };
        let bad = |source: WireError| backend(RemoteError::BadReply { key: key.clone(), source });
        let mismatch = |what: String| bad(WireError::Malformed { what: "grounding reply", reason: what });
        match reply.into_result() {
            Ok(sample) => {
                wire::check_encoding("grounding reply", Some(sample.encoding()), &wire::reply_encoding())
                    .map_err(bad)?;
                let answer = wire::decode_reply(&sample.payload().to_bytes()).map_err(bad)?;
                if answer.request_id != request_id || answer.frame_id != frame.id {
                    return Err(mismatch(format!(
                        "answers request {} of frame {}, asked request {request_id} of frame {}",
                        answer.request_id, answer.frame_id, frame.id
                    )));
                }
                check_answer(prompts, &answer.groundings).map_err(mismatch)?;
                Ok(answer.groundings)
            }
            Err(error) if is_zenoh_timeout(&error) => Err(backend(RemoteError::Timeout { key, timeout_ms })),
            Err(error) => {
                wire::check_encoding("grounding error reply", Some(error.encoding()), &wire::error_encoding())
                    .map_err(bad)?;
                let error = wire::decode_error(&error.payload().to_bytes()).map_err(bad)?;
                if error.request_id.is_some_and(|id| id != request_id) {
                    return Err(mismatch(format!(
                        "error reply for request {:?}, asked {request_id}",
                        error.request_id
                    )));
                }
                Err(error.error.into_grounding_error(NAME, &self.keys.base))
            }
        }
    }
}

impl GroundingPlugin for RemotePlugin {
    fn name(&self) -> &str {
        NAME
    }

    fn vocabulary(&self) -> &[Affordance] {
        &self.vocabulary
    }

    fn weights_hash(&self) -> Option<String> {
        self.weights_hash.clone()
    }

    /// Ask the server; prompts are checked there, so its errors come back as they are.
    #[tracing::instrument(skip_all, fields(key = %self.keys.base, frame = frame.id, prompts = prompts.len()))]
    fn ground(&self, frame: &Frame, prompts: &[Affordance]) -> Result<Vec<Grounding>, GroundingError> {
        self.ask(frame, prompts)
    }
}

/// Register the `remote` plugin.
pub fn register(registry: &mut PluginRegistry) {
    registry.register(NAME, |cfg| Ok(Box::new(RemotePlugin::from_config(cfg)?) as Box<dyn GroundingPlugin>));
}
