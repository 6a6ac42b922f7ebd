//! The operator's console: a live page of an organize run served from the process itself
//! (`--ui [ADDR]`). It follows the run record as it is written (the strategy graph with each
//! step's state, the frame with its heatmap overlay and grasp points, confidence, the
//! solver's verdict), shows the arms from the command plane, asks the `--confirm` questions
//! with buttons (the terminal still answers too), and has a stop button that stops both arms
//! through the link's stop, the executor's path. The run never waits on the page: the record
//! observer only updates memory and broadcasts, and a closed tab changes nothing.

mod server;
pub mod state;

use crate::organize::executor::{ConfirmFn, Confirmation};
use crate::organize::link::LinkHandle;
use agdo_core::record::{RecordInbox, RunRecorder};
use anyhow::{Context, Result};
use clap::Args;
use serde_json::{Map, Value, json};
use server::{Clients, Push};
use state::{RunInfo, RunView};
use std::io::{BufRead, Write};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::time::{Duration, Instant};
use tokio::sync::broadcast;

/// `--ui` and its companions, shared by `agdo organize` and `agdo demo`.
#[derive(Args, Clone, Debug, Default)]
pub struct UiArgs {
    /// Serve the operator's console on ADDR (default 127.0.0.1:8470). An address other than
    /// loopback needs the token printed at start (`?token=...` in the URL).
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = "127.0.0.1:8470")]
    pub ui: Option<SocketAddr>,
    /// Keep the console (and its stop button) up this many seconds after the run ends.
    #[arg(long, value_name = "SECONDS", default_value_t = 0.0, requires = "ui")]
    pub ui_hold: f64,
}

impl UiArgs {
    /// Start the console when `--ui` was given.
    pub fn start(&self) -> Result<Option<Console>> {
        self.ui.map(Console::start).transpose()
    }
}

/// Where a gate's answer goes: the choice and who made it.
type Answers = mpsc::Sender<(Confirmation, &'static str)>;

/// An open `--confirm` question: the step and where its answer goes.
type Gate = (String, Answers);

/// The gate the terminal answers, when one is open.
type TerminalTarget = Arc<Mutex<Option<Answers>>>;

/// State shared by the server, the record observer and the confirm gate.
pub struct Shared {
    view: Mutex<RunView>,
    run_dir: Mutex<PathBuf>,
    tx: broadcast::Sender<Push>,
    link: Mutex<Option<LinkHandle>>,
    inbox: Mutex<Option<RecordInbox>>,
    gate: Mutex<Option<Gate>>,
    clients: Mutex<Clients>,
    arms: Mutex<Arc<str>>,
    token: Option<String>,
    stop_requested: AtomicBool,
}

fn choice_name(c: Confirmation) -> &'static str {
    match c {
        Confirmation::Approve => "approve",
        Confirmation::Reground => "reground",
        Confirmation::Skip => "skip",
        Confirmation::Abort => "abort",
    }
}

impl Shared {
    fn push(&self, kind: &'static str, data: Arc<str>) {
        // No page open is fine: nobody waits for these.
        let _ = self.tx.send(Push { kind, data });
    }

    fn run_json(&self) -> String {
        self.view.lock().map(|v| v.snapshot().to_string()).unwrap_or_default()
    }

    fn arms_json(&self) -> Arc<str> {
        self.arms.lock().map(|a| a.clone()).unwrap_or_else(|_| Arc::from("{}"))
    }

    fn push_run(&self) {
        self.push("run", Arc::from(self.run_json()));
    }

    fn push_clients(&self) {
        let (controller, pages) =
            self.clients.lock().map(|c| (c.controller().map(str::to_owned), c.pages())).unwrap_or((None, 0));
        self.push("clients", Arc::from(json!({"controller": controller, "pages": pages}).to_string()));
    }

    /// The snapshot of `GET /api/run`: the run, the arms and who controls.
    fn full_snapshot(&self) -> Value {
        let mut snap = self.view.lock().map(|v| v.snapshot()).unwrap_or(Value::Null);
        let arms: Value = serde_json::from_str(&self.arms_json()).unwrap_or(Value::Null);
        let pages = self.clients.lock().map(|c| c.pages()).unwrap_or(0);
        if let Value::Object(m) = &mut snap {
            m.insert("arms".into(), arms);
            m.insert("pages".into(), json!(pages));
        }
        snap
    }

    /// Answer the open gate, if any; false when none was open.
    fn answer_gate(&self, choice: Confirmation, by: &'static str) -> bool {
        let gate = self.gate.lock().ok().and_then(|mut g| g.take());
        match gate {
            Some((_, tx)) => tx.send((choice, by)).is_ok(),
            None => false,
        }
    }
}

/// The arms as the page shows them.
fn arms_value(link: Option<&LinkHandle>) -> Value {
    let Some(link) = link else { return json!({"link": "none"}) };
    let Some(arms) = link.arms() else { return json!({"link": "closed"}) };
    let mut m = Map::new();
    for a in arms {
        let age_ms = a.state_age.map(|d| d.as_millis() as u64);
        m.insert(
            a.arm.to_string(),
            json!({
                "alive": a.driver_alive,
                "state_age_ms": age_ms,
                "fresh": age_ms.is_some_and(|ms| ms < 300),
                "state": a.state,
            }),
        );
    }
    m.insert("link".into(), json!("open"));
    m.insert("halted".into(), json!(link.halted()));
    Value::Object(m)
}

/// A running console.
pub struct Console {
    shared: Arc<Shared>,
    url: String,
    terminal: TerminalTarget,
    reader: std::sync::OnceLock<()>,
    /// Serves the page and polls the arms; dropped with the console.
    _rt: tokio::runtime::Runtime,
}

impl Console {
    /// Bind `addr` and serve; prints the URL (with the token for a non-loopback address).
    pub fn start(addr: SocketAddr) -> Result<Console> {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("agdo-console")
            .enable_all()
            .build()
            .context("starting the console's runtime")?;
        let token = (!addr.ip().is_loopback()).then(|| format!("{:032x}", rand::random::<u128>()));
        let (tx, _) = broadcast::channel(256);
        let shared = Arc::new(Shared {
            view: Mutex::default(),
            run_dir: Mutex::default(),
            tx,
            link: Mutex::default(),
            inbox: Mutex::default(),
            gate: Mutex::default(),
            clients: Mutex::default(),
            arms: Mutex::new(Arc::from(arms_value(None).to_string())),
            token: token.clone(),
            stop_requested: AtomicBool::new(false),
        });
        let listener = rt
            .block_on(tokio::net::TcpListener::bind(addr))
            .with_context(|| format!("binding the console to {addr}"))?;
        let bound = listener.local_addr().context("console address")?;
        let app = server::router(shared.clone());
        rt.spawn(async move {
            if let Err(e) = axum::serve(listener, app).await {
                tracing::error!(error = %e, "console server stopped");
            }
        });
        let poll = shared.clone();
        rt.spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_millis(100));
            loop {
                tick.tick().await;
                let link = poll.link.lock().ok().and_then(|l| l.clone());
                let arms: Arc<str> = Arc::from(arms_value(link.as_ref()).to_string());
                if let Ok(mut a) = poll.arms.lock() {
                    *a = arms.clone();
                }
                poll.push("arms", arms);
            }
        });
        let url = match &token {
            Some(t) => format!("http://{bound}/?token={t}"),
            None => format!("http://{bound}/"),
        };
        eprintln!("console: {url}");
        if token.is_some() {
            eprintln!("console: bound to {}, not loopback: requests without the token get 401", bound.ip());
        }
        Ok(Console { shared, url, terminal: Arc::default(), reader: std::sync::OnceLock::new(), _rt: rt })
    }

    /// Show a new run: its plans, its record (watched from now on, and given the console's
    /// stops) and, unless dry, the link to the arms.
    pub fn attach(
        &self,
        info: RunInfo,
        plans: &[agdo_core::strategy::Plan],
        run_dir: &Path,
        record: &mut RunRecorder,
        link: Option<LinkHandle>,
    ) {
        let plans = serde_json::to_value(plans).unwrap_or(Value::Null);
        if let Ok(mut v) = self.shared.view.lock() {
            v.begin(info, plans);
        }
        if let Ok(mut d) = self.shared.run_dir.lock() {
            *d = run_dir.to_owned();
        }
        if let Ok(mut l) = self.shared.link.lock() {
            *l = link;
        }
        if let Ok(mut i) = self.shared.inbox.lock() {
            *i = Some(record.inbox());
        }
        self.shared.stop_requested.store(false, Ordering::SeqCst);
        let shared = self.shared.clone();
        record.set_observer(Box::new(move |event| {
            if let Ok(mut v) = shared.view.lock() {
                v.apply(event);
            }
            shared.push_run();
        }));
        self.shared.push_run();
    }

    /// The run is over: its report, and the link is about to close.
    pub fn finish(&self, report: &Path) {
        if let Ok(mut v) = self.shared.view.lock() {
            v.finish(&report.display().to_string());
        }
        self.shared.push_run();
    }

    /// Keep serving for `seconds` (stops still reach the arms and the record), then let the
    /// link go.
    pub fn hold(&self, seconds: f64, record: &mut RunRecorder) {
        if seconds > 0.0 {
            eprintln!("console: run over; the console stays up {seconds:.0} s ({})", self.url);
        }
        let until = Instant::now() + Duration::from_secs_f64(seconds.clamp(0.0, 86_400.0));
        loop {
            if let Err(e) = record.drain_inbox() {
                tracing::error!(error = %e, "recording a stop");
            }
            if Instant::now() >= until {
                break;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        if let Ok(mut l) = self.shared.link.lock() {
            *l = None;
        }
    }

    /// The `--confirm` gate: the page's buttons and, on a terminal, the terminal's answer;
    /// the first answer counts. A stop from the console aborts it.
    pub fn confirm_gate(&self, terminal: bool) -> ConfirmFn {
        let shared = self.shared.clone();
        let target = self.terminal.clone();
        if terminal {
            self.reader.get_or_init(|| spawn_terminal_reader(target.clone()));
        }
        let run_dir = self.shared.run_dir.lock().map(|d| d.clone()).unwrap_or_default();
        Box::new(move |step: &str, overlay: &Path, summary: &str| {
            if shared.stop_requested.load(Ordering::SeqCst) {
                return Confirmation::Abort;
            }
            let (tx, rx) = mpsc::channel();
            if let Ok(mut g) = shared.gate.lock() {
                *g = Some((step.to_owned(), tx.clone()));
            }
            let rel = overlay.strip_prefix(&run_dir).ok().map(|p| p.display().to_string());
            if let Ok(mut v) = shared.view.lock() {
                v.open_gate(step, rel, summary);
            }
            shared.push_run();
            if terminal {
                println!("\n{summary}\n  overlay: {}", overlay.display());
                print!("step {step}: [a]pprove, [r]e-ground, [s]kip, a[b]ort (or answer on the console)? ");
                let _ = std::io::stdout().flush();
                if let Ok(mut t) = target.lock() {
                    *t = Some(tx);
                }
            } else {
                drop(tx);
            }
            // Without a terminal only the page answers; the gate holds its sender meanwhile.
            let (choice, by) = rx.recv().unwrap_or((Confirmation::Abort, "nobody"));
            if let Ok(mut g) = shared.gate.lock() {
                *g = None;
            }
            if let Ok(mut t) = target.lock() {
                *t = None;
            }
            if terminal && by != "terminal" {
                println!("\nanswered on the {by}: {}", choice_name(choice));
            }
            if let Ok(mut v) = shared.view.lock() {
                v.close_gate(step, choice_name(choice), by);
            }
            shared.push_run();
            choice
        })
    }
}

/// Reads answers from the terminal for whichever gate is open; a line typed while none is
/// open is ignored, so that no step is approved before it was shown.
fn spawn_terminal_reader(target: TerminalTarget) {
    std::thread::spawn(move || {
        let stdin = std::io::stdin();
        let mut line = String::new();
        loop {
            line.clear();
            let eof = stdin.lock().read_line(&mut line).map(|n| n == 0).unwrap_or(true);
            let answer = if eof {
                Some(Confirmation::Abort)
            } else {
                match line.trim() {
                    "a" | "approve" => Some(Confirmation::Approve),
                    "r" | "re-ground" | "reground" => Some(Confirmation::Reground),
                    "s" | "skip" => Some(Confirmation::Skip),
                    "b" | "abort" => Some(Confirmation::Abort),
                    _ => None,
                }
            };
            let open = target.lock().ok().and_then(|mut t| t.take());
            match (answer, open) {
                (Some(a), Some(tx)) => {
                    let _ = tx.send((a, "terminal"));
                }
                (None, Some(tx)) => {
                    print!("please answer a, r, s or b: ");
                    let _ = std::io::stdout().flush();
                    if let Ok(mut t) = target.lock() {
                        *t = Some(tx);
                    }
                }
                // Typed ahead, before a question: no step is approved unseen.
                (Some(_), None) if !eof => println!("no step awaits confirmation; `{}` ignored", line.trim()),
                _ => {}
            }
            if eof {
                return;
            }
        }
    });
}
