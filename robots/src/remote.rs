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

use agdo_core::{
    Affordance, BatchRequest, Frame, Grounding, GroundingError, GroundingPlugin, PluginConfig, PluginRegistry,
};
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, mpsc};
use std::time::{Duration, Instant};
use wire::{ErrorKind, ServedBy, WireError};
use zenoh::query::{ConsolidationMode, Querier, Query, Queryable};
use zenoh::sample::SampleKind;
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

    /// The liveliness key expression of every replica of the pool: `KEY/replica/*`.
    pub fn replicas(&self) -> String {
        format!("{}/replica/*", self.base)
    }

    /// The keys of one replica: its liveliness token `KEY/replica/ID` and its own
    /// `KEY/replica/ID/ground` and `KEY/replica/ID/describe`. A replica name is one key chunk
    /// of letters, digits, `-`, `_` and `.`.
    pub fn replica(&self, id: &str) -> Result<ReplicaKeys, RemoteError> {
        let ok = !id.is_empty() && id.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
        if !ok {
            return Err(RemoteError::Key {
                key: self.base.clone(),
                reason: format!("replica name `{id}` must be letters, digits, `-`, `_` or `.`"),
            });
        }
        let token = format!("{}/replica/{id}", self.base);
        Ok(ReplicaKeys {
            id: id.to_owned(),
            ground: format!("{token}/ground"),
            describe: format!("{token}/describe"),
            token,
        })
    }

    /// The replica a liveliness key names (`KEY/replica/ID` -> `ID`).
    fn replica_of(&self, key: &str) -> Option<String> {
        let id = key.strip_prefix(self.base.as_str())?.strip_prefix("/replica/")?;
        (!id.is_empty() && !id.contains('/')).then(|| id.to_owned())
    }
}

/// The keys of one replica of a grounding pool.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReplicaKeys {
    pub id: String,
    pub token: String,
    pub ground: String,
    pub describe: String,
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

/// How a replica serves: its name in the pool, and how it batches.
#[derive(Debug, Clone, PartialEq)]
pub struct ServeOptions {
    /// The replica's name in the pool (default: its Zenoh session id, unique).
    pub replica: Option<String>,
    /// Most frames grounded in one forward pass (1: one query at a time).
    pub max_batch: usize,
    /// Longest the first query of a batch waits for others to join it.
    pub max_wait: Duration,
}

impl Default for ServeOptions {
    fn default() -> Self {
        Self { replica: None, max_batch: 1, max_wait: Duration::ZERO }
    }
}

/// What a replica has done: queries answered and the sizes of its forward passes.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ServeStats {
    /// Grounding queries answered (replies and error replies).
    pub served: u64,
    /// Forward passes by the number of frames they held.
    pub batches: std::collections::BTreeMap<usize, u64>,
    /// Wall time spent in the plugin, all batches together.
    pub busy: Duration,
}

/// Serves one plugin on a service key until stopped or dropped: one replica of a grounding
/// pool. Queries reach it on the pool's `KEY/ground` (Zenoh picks among the replicas) and on
/// its own `KEY/replica/ID/ground` (a pool-aware client picks); its liveliness token
/// `KEY/replica/ID` tells clients it is up, and goes when it stops or its process dies.
pub struct GroundingServer {
    keys: ServiceKeys,
    replica: ReplicaKeys,
    plugin: String,
    stats: Arc<std::sync::Mutex<ServeStats>>,
    stop: Arc<AtomicBool>,
    worker: Option<std::thread::JoinHandle<()>>,
    queryables: Vec<Queryable<()>>,
    token: Option<zenoh::liveliness::LivelinessToken>,
}

impl GroundingServer {
    /// Serve alone, one query at a time ([`Self::serve_with`] with the default options).
    pub fn serve(session: &Session, key: &str, plugin: Box<dyn GroundingPlugin>) -> Result<Self, RemoteError> {
        Self::serve_with(session, key, plugin, &ServeOptions::default())
    }

    /// Declare the replica's queryables and liveliness token on `session` and start the
    /// worker thread, which grounds the queries in batches of up to `max_batch` frames.
    #[tracing::instrument(skip(session, plugin), fields(plugin = plugin.name()))]
    pub fn serve_with(
        session: &Session,
        key: &str,
        plugin: Box<dyn GroundingPlugin>,
        options: &ServeOptions,
    ) -> Result<Self, RemoteError> {
        let keys = ServiceKeys::new(key)?;
        if options.max_batch == 0 {
            return Err(RemoteError::Worker("the largest batch must hold at least one frame".into()));
        }
        let id = options.replica.clone().unwrap_or_else(|| session.zid().to_string());
        let replica = keys.replica(&id)?;
        let name = plugin.name().to_owned();
        let describe = wire::encode_describe_replica(&name, plugin.vocabulary(), plugin.weights_hash(), Some(&id))?;
        // Requests are read (their PNGs decoded) on Zenoh's threads as they arrive, while the
        // worker grounds the batch before.
        let (queue, requests) = mpsc::channel::<(Query, Result<wire::GroundRequest, WireError>)>();
        let mut queryables = Vec::new();
        for ground_key in [&keys.ground, &replica.ground] {
            let queue = queue.clone();
            let queryable = session
                .declare_queryable(ground_key.clone())
                .callback(move |query| {
                    let request = read_request(&query);
                    if queue.send((query, request)).is_err() {
                        tracing::warn!("grounding worker gone; query dropped");
                    }
                })
                .wait()
                .map_err(zerr(format!("grounding queryable on `{ground_key}`")))?;
            queryables.push(queryable);
        }
        drop(queue);
        for describe_key in [&keys.describe, &replica.describe] {
            let describe = describe.clone();
            let queryable = session
                .declare_queryable(describe_key.clone())
                .callback(move |query| {
                    let reply =
                        query.reply(query.key_expr().clone(), describe.clone()).encoding(wire::describe_encoding());
                    if let Err(e) = reply.wait() {
                        tracing::warn!(error = %e, "describe reply failed");
                    }
                })
                .wait()
                .map_err(zerr(format!("describe queryable on `{describe_key}`")))?;
            queryables.push(queryable);
        }
        let stats = Arc::new(std::sync::Mutex::new(ServeStats::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let worker = {
            let (stats, stop) = (stats.clone(), stop.clone());
            let (max_batch, max_wait, id) = (options.max_batch, options.max_wait, id.clone());
            std::thread::Builder::new()
                .name(format!("grounding {}", keys.base))
                .spawn(move || {
                    while !stop.load(Ordering::Relaxed) {
                        let first = match requests.recv_timeout(Duration::from_millis(100)) {
                            Ok(query) => query,
                            Err(mpsc::RecvTimeoutError::Timeout) => continue,
                            Err(mpsc::RecvTimeoutError::Disconnected) => break,
                        };
                        let mut batch = vec![first];
                        let deadline = Instant::now() + max_wait;
                        while batch.len() < max_batch {
                            // Those already waiting join at once; then up to the wait.
                            match requests.try_recv() {
                                Ok(query) => batch.push(query),
                                Err(_) => {
                                    match requests.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                                        Ok(query) => batch.push(query),
                                        Err(_) => break,
                                    }
                                }
                            }
                        }
                        answer_batch(plugin.as_ref(), batch, &id, &stats);
                    }
                })
                .map_err(|e| RemoteError::Worker(e.to_string()))?
        };
        // The token last: a client that sees it finds the queryables there.
        let token = session
            .liveliness()
            .declare_token(replica.token.clone())
            .wait()
            .map_err(zerr(format!("liveliness token `{}`", replica.token)))?;
        tracing::info!(key = %keys.base, replica = %id, max_batch = options.max_batch,
            max_wait_ms = options.max_wait.as_secs_f64() * 1e3, "grounding service up");
        Ok(Self { keys, replica, plugin: name, stats, stop, worker: Some(worker), queryables, token: Some(token) })
    }

    pub fn keys(&self) -> &ServiceKeys {
        &self.keys
    }

    /// This replica's name and keys.
    pub fn replica(&self) -> &ReplicaKeys {
        &self.replica
    }

    /// Name of the served plugin.
    pub fn plugin(&self) -> &str {
        &self.plugin
    }

    /// Grounding queries answered so far (replies and error replies).
    pub fn served(&self) -> u64 {
        self.stats().served
    }

    /// Queries answered, forward passes by size, time in the plugin.
    pub fn stats(&self) -> ServeStats {
        self.stats.lock().map(|s| s.clone()).unwrap_or_default()
    }

    /// Whether the worker thread is still running.
    pub fn is_running(&self) -> bool {
        self.worker.as_ref().is_some_and(|w| !w.is_finished())
    }

    /// Withdraw the token, undeclare the queryables and wait for the batch in progress.
    pub fn stop(mut self) -> Result<(), RemoteError> {
        self.shutdown()
    }

    fn shutdown(&mut self) -> Result<(), RemoteError> {
        let mut first_error = None;
        if let Some(token) = self.token.take()
            && let Err(e) = token.undeclare().wait()
        {
            first_error.get_or_insert(RemoteError::Zenoh {
                what: "withdrawing the liveliness token".into(),
                reason: e.to_string(),
            });
        }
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

/// Ground a batch of queries in one plugin call and reply to each (or reply with its typed
/// error): unreadable requests are answered at once and leave the batch.
#[tracing::instrument(skip_all, fields(plugin = plugin.name(), queries = queries.len()))]
fn answer_batch(
    plugin: &dyn GroundingPlugin,
    queries: Vec<(Query, Result<wire::GroundRequest, WireError>)>,
    replica: &str,
    stats: &std::sync::Mutex<ServeStats>,
) {
    let started = Instant::now();
    let mut readable = Vec::with_capacity(queries.len());
    for (query, request) in queries {
        match request {
            Ok(request) => readable.push((query, request)),
            Err(e) => {
                tracing::warn!(error = %e, "unreadable grounding request");
                count(stats, 1, None);
                send(&query, None, Err(ErrorKind::BadRequest { reason: e.to_string() }));
            }
        }
    }
    if readable.is_empty() {
        return;
    }
    let requests: Vec<BatchRequest<'_>> =
        readable.iter().map(|(_, r)| BatchRequest { frame: &r.frame, prompts: &r.prompts }).collect();
    let forward = Instant::now();
    let results = ground_guarded(plugin, &requests);
    let forward = forward.elapsed();
    // Counted before the replies leave, so that whoever got an answer sees it counted.
    count(stats, readable.len(), Some(forward));
    let served =
        ServedBy { replica: replica.to_owned(), batch: readable.len(), forward_ms: forward.as_secs_f64() * 1e3 };
    for ((query, request), result) in readable.iter().zip(results) {
        let result = result.and_then(|groundings| {
            check_answer(&request.prompts, &groundings).map_err(|reason| backend_kind(plugin, reason))?;
            wire::encode_reply_served(request.request_id, request.frame.id, plugin.name(), &groundings, Some(&served))
                .map_err(|e| backend_kind(plugin, e.to_string()))
        });
        send(query, Some(request.request_id), result);
    }
    tracing::debug!(frames = readable.len(), ms = started.elapsed().as_secs_f64() * 1e3, "grounding batch answered");
}

fn count(stats: &std::sync::Mutex<ServeStats>, queries: usize, forward: Option<Duration>) {
    if let Ok(mut s) = stats.lock() {
        s.served += queries as u64;
        if let Some(forward) = forward {
            *s.batches.entry(queries).or_default() += 1;
            s.busy += forward;
        }
    }
}

/// Reply with a grounding or the typed error.
fn send(query: &Query, request_id: Option<u64>, result: Result<Vec<u8>, ErrorKind>) {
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
}

fn read_request(query: &Query) -> Result<wire::GroundRequest, WireError> {
    wire::check_encoding("grounding request", query.encoding(), &wire::request_encoding())?;
    let payload = query
        .payload()
        .ok_or_else(|| WireError::Malformed { what: "grounding request", reason: "query without payload".into() })?;
    wire::decode_request(&payload.to_bytes())
}

fn backend_kind(plugin: &dyn GroundingPlugin, reason: String) -> ErrorKind {
    ErrorKind::Backend { plugin: plugin.name().to_owned(), reason }
}

/// Run the plugin on the batch, turning a panic inside it into a backend error for every
/// request of the batch.
fn ground_guarded(
    plugin: &dyn GroundingPlugin,
    requests: &[BatchRequest<'_>],
) -> Vec<Result<Vec<Grounding>, ErrorKind>> {
    let call = std::panic::AssertUnwindSafe(|| plugin.ground_batch(requests));
    match std::panic::catch_unwind(call) {
        Ok(results) if results.len() == requests.len() => {
            results.into_iter().map(|r| r.map_err(|e| ErrorKind::from(&e))).collect()
        }
        Ok(results) => {
            let reason = format!("answered {} of a batch of {} requests", results.len(), requests.len());
            requests.iter().map(|_| Err(backend_kind(plugin, reason.clone()))).collect()
        }
        Err(panic) => {
            let msg = panic
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| panic.downcast_ref::<&str>().copied())
                .unwrap_or("(no message)");
            requests.iter().map(|_| Err(backend_kind(plugin, format!("the plugin panicked: {msg}")))).collect()
        }
    }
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

/// How long a replica that timed out or vanished mid-query is passed over while its token
/// stays up (a hung process keeps its session).
pub const FAILED_REPLICA_PAUSE: Duration = Duration::from_secs(30);

/// What a client knows of one replica of the pool.
#[derive(Debug, Clone, Default)]
struct ReplicaState {
    /// Whether its describe answer matched the pool's (`None`: not asked yet).
    matches: Option<bool>,
    /// When a query to it last timed out or found it gone.
    failed_at: Option<Instant>,
}

/// The live replicas, from their liveliness tokens.
#[derive(Debug, Default)]
struct Pool {
    replicas: std::collections::BTreeMap<String, ReplicaState>,
    /// Round-robin position.
    next: usize,
}

impl Pool {
    /// Replicas to try, in order: the usable ones from the round-robin position on, then
    /// those that failed lately (a last resort); never one that serves another model.
    fn order(&mut self) -> Vec<String> {
        let recent = |r: &ReplicaState| r.failed_at.is_some_and(|t| t.elapsed() < FAILED_REPLICA_PAUSE);
        let pick = |failed: bool| -> Vec<String> {
            self.replicas
                .iter()
                .filter(|(_, r)| r.matches != Some(false) && recent(r) == failed)
                .map(|(id, _)| id.clone())
                .collect()
        };
        let (usable, failed) = (pick(false), pick(true));
        let mut order = Vec::with_capacity(usable.len() + failed.len());
        if !usable.is_empty() {
            let start = self.next % usable.len();
            self.next = self.next.wrapping_add(1);
            order.extend(usable[start..].iter().chain(&usable[..start]).cloned());
        }
        order.extend(failed);
        order
    }
}

/// The planner's side: a `GroundingPlugin` whose answers come from a [`GroundingServer`], or
/// from a pool of them on one service key: the client follows the replicas' liveliness
/// tokens, spreads its queries over the live ones in turn, and when a replica times out or
/// vanishes mid-query asks the next one at once (once), so a replica lost costs at most one
/// query deadline. A replica serving another plugin or other weights than the pool's first
/// answer is left out.
pub struct RemotePlugin {
    keys: ServiceKeys,
    served: String,
    vocabulary: Vec<Affordance>,
    weights_hash: Option<String>,
    timeout: Duration,
    /// The pool's shared `KEY/ground`, for servers without a token.
    querier: Querier<'static>,
    pool: Arc<std::sync::Mutex<Pool>>,
    _replicas: zenoh::pubsub::Subscriber<()>,
    last_served: std::sync::Mutex<Option<ServedBy>>,
    next_request: AtomicU64,
    session: Session,
}

/// Why one try at one replica failed.
enum Failure {
    /// Timed out or vanished: worth asking another replica.
    Lost(GroundingError),
    /// An answer, even an error one: final.
    Final(GroundingError),
}

/// Zenoh's own timeout reply (in `zenoh/string` from the local session or the default
/// encoding from a router), never one of the service's error answers.
fn is_zenoh_timeout(error: &zenoh::query::ReplyError) -> bool {
    *error.encoding() != wire::error_encoding() && crate::plane::is_zenoh_timeout(error)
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
        let pool = Arc::new(std::sync::Mutex::new(Pool::default()));
        let replicas = {
            let (pool, service) = (pool.clone(), keys.clone());
            session
                .liveliness()
                .declare_subscriber(keys.replicas())
                .history(true)
                .callback(move |sample| {
                    let Some(id) = service.replica_of(sample.key_expr().as_str()) else { return };
                    let Ok(mut pool) = pool.lock() else { return };
                    if sample.kind() == SampleKind::Put {
                        tracing::info!(replica = %id, "grounding replica up");
                        pool.replicas.insert(id, ReplicaState::default());
                    } else {
                        tracing::info!(replica = %id, "grounding replica gone");
                        pool.replicas.remove(&id);
                    }
                })
                .wait()
                .map_err(zerr(format!("replica liveliness subscriber on `{}`", keys.replicas())))?
        };
        tracing::info!(plugin = %describe.plugin, prompts = describe.vocabulary.len(), "connected to grounding service");
        Ok(Self {
            keys,
            served: describe.plugin,
            vocabulary: describe.vocabulary,
            weights_hash: describe.weights_hash,
            timeout: options.timeout,
            querier,
            pool,
            _replicas: replicas,
            last_served: std::sync::Mutex::new(None),
            next_request: AtomicU64::new(1),
            session: session.clone(),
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

    /// The replicas the client sees up now (from their liveliness tokens).
    pub fn replicas(&self) -> Vec<String> {
        self.pool.lock().map(|p| p.replicas.keys().cloned().collect()).unwrap_or_default()
    }

    /// Which replica answered the last query, in what batch and how fast.
    pub fn last_served(&self) -> Option<ServedBy> {
        self.last_served.lock().ok().and_then(|s| s.clone())
    }

    fn ask(&self, frame: &Frame, prompts: &[Affordance]) -> Result<Vec<Grounding>, GroundingError> {
        if prompts.is_empty() {
            return Ok(Vec::new());
        }
        let request_id = self.next_request.fetch_add(1, Ordering::Relaxed);
        let payload = wire::encode_request(request_id, frame, prompts)
            .map_err(|e| GroundingError::BadFrame { plugin: NAME.into(), reason: e.to_string() })?;
        let (order, known) = self.pool.lock().map(|mut p| (p.order(), !p.replicas.is_empty())).unwrap_or_default();
        let (mut tried, mut lost) = (0, None);
        for id in order {
            if !self.replica_matches(&id) {
                continue;
            }
            let Ok(replica) = self.keys.replica(&id) else { continue };
            tried += 1;
            let started = Instant::now();
            let sent = self
                .session
                .get(replica.ground.clone())
                .payload(payload.clone())
                .encoding(wire::request_encoding())
                .timeout(self.timeout)
                .consolidation(ConsolidationMode::None)
                .wait();
            match self.ask_once(sent, started, request_id, frame, prompts) {
                Ok(groundings) => return Ok(groundings),
                Err(Failure::Final(e)) => return Err(e),
                Err(Failure::Lost(e)) => {
                    tracing::warn!(replica = %id, error = %e, "grounding replica lost; asking the next one");
                    if let Ok(mut pool) = self.pool.lock()
                        && let Some(r) = pool.replicas.get_mut(&id)
                    {
                        r.failed_at = Some(Instant::now());
                    }
                    // One retry: a second loss in a row is the planner's to handle.
                    if tried >= 2 {
                        return Err(e);
                    }
                    lost = Some(e);
                }
            }
        }
        if let Some(e) = lost {
            return Err(e);
        }
        if known {
            // Replicas are up, but none serves the pool's model.
            return Err(backend(RemoteError::NoServer { key: self.keys.base.clone(), timeout_ms: 0 }));
        }
        // No replica token seen: whoever serves the shared key answers.
        let matching = self.querier.matching_status().wait().map_err(|e| backend(zerr("matching status")(e)))?;
        if !matching.matching() {
            return Err(backend(RemoteError::NoServer { key: self.keys.base.clone(), timeout_ms: 0 }));
        }
        let started = Instant::now();
        let sent = self.querier.get().payload(payload).encoding(wire::request_encoding()).wait();
        match self.ask_once(sent, started, request_id, frame, prompts) {
            Ok(groundings) => Ok(groundings),
            Err(Failure::Final(e) | Failure::Lost(e)) => Err(e),
        }
    }

    /// Whether a replica serves what the pool serves (asked once per replica).
    fn replica_matches(&self, id: &str) -> bool {
        let known = self.pool.lock().ok().and_then(|p| p.replicas.get(id).and_then(|r| r.matches));
        if let Some(known) = known {
            return known;
        }
        let answer = self.keys.replica(id).ok().and_then(|keys| {
            let replies =
                self.session.get(keys.describe).timeout(self.timeout.min(Duration::from_secs(2))).wait().ok()?;
            let sample = replies.recv().ok()?.into_result().ok()?;
            wire::decode_describe(&sample.payload().to_bytes()).ok()
        });
        let Some(describe) = answer else {
            // No answer yet: try it, and ask again next time.
            return true;
        };
        let matches = describe.plugin == self.served
            && describe.weights_hash == self.weights_hash
            && describe.vocabulary == self.vocabulary;
        if !matches {
            tracing::warn!(replica = %id, plugin = %describe.plugin, weights = ?describe.weights_hash,
                "grounding replica serves another model than the pool; left out");
        }
        if let Ok(mut pool) = self.pool.lock()
            && let Some(r) = pool.replicas.get_mut(id)
        {
            r.matches = Some(matches);
        }
        matches
    }

    /// Send one query and read its one reply.
    fn ask_once(
        &self,
        sent: zenoh::Result<zenoh::handlers::FifoChannelHandler<zenoh::query::Reply>>,
        started: Instant,
        request_id: u64,
        frame: &Frame,
        prompts: &[Affordance],
    ) -> Result<Vec<Grounding>, Failure> {
        let key = self.keys.base.clone();
        let timeout_ms = self.timeout.as_millis() as u64;
        let replies = sent.map_err(|e| Failure::Final(backend(zerr("grounding query")(e))))?;
        // Zenoh ends the query at the timeout; the margin covers its timer.
        let reply = match replies.recv_deadline(started + self.timeout + Duration::from_millis(250)) {
            Ok(Some(reply)) => reply,
            Ok(None) => return Err(Failure::Lost(backend(RemoteError::Timeout { key, timeout_ms }))),
            Err(_) if started.elapsed() + Duration::from_millis(50) >= self.timeout => {
                return Err(Failure::Lost(backend(RemoteError::Timeout { key, timeout_ms })));
            }
            Err(_) => return Err(Failure::Lost(backend(RemoteError::NoServer { key, timeout_ms }))),
        };
        let bad = |source: WireError| Failure::Final(backend(RemoteError::BadReply { key: key.clone(), source }));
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
                if let Ok(mut last) = self.last_served.lock() {
                    *last = answer.served_by;
                }
                Ok(answer.groundings)
            }
            Err(error) if is_zenoh_timeout(&error) => {
                Err(Failure::Lost(backend(RemoteError::Timeout { key, timeout_ms })))
            }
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
                Err(Failure::Final(error.error.into_grounding_error(NAME, &self.keys.base)))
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
