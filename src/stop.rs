//! Process-wide stop hooks and the panic and closed-pipe behaviour of the binary. A robot
//! link registers a hook that stops both arms through the executor's stop path; the panic
//! hook runs every registered hook first, then writes one line naming the run directory and
//! ends the process. A closed standard output (`agdo ... | head -1`) ends it quietly with
//! status 141, as a shell reports a process ended by SIGPIPE, after the same stop.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

type Hook = Box<dyn Fn() + Send + Sync>;

static HOOKS: Mutex<Vec<(u64, Hook)>> = Mutex::new(Vec::new());
static NEXT: AtomicU64 = AtomicU64::new(1);
static RUN_DIR: Mutex<Option<PathBuf>> = Mutex::new(None);
/// Set when the panic hook starts and will end the process with [`PANIC_STATUS`].
static PANICKING: AtomicBool = AtomicBool::new(false);

/// Exit status of a process whose output pipe closed (128 + SIGPIPE).
pub const CLOSED_PIPE_STATUS: i32 = 141;
/// Exit status after a panic (the Rust runtime's own).
pub const PANIC_STATUS: i32 = 101;
/// How long the stop hooks may take on the way out.
const STOP_WAIT: Duration = Duration::from_secs(4);

/// A registered hook; dropping it unregisters it.
pub struct Registration(u64);

impl Drop for Registration {
    fn drop(&mut self) {
        if let Ok(mut hooks) = HOOKS.lock() {
            hooks.retain(|(id, _)| *id != self.0);
        }
    }
}

/// Register `hook`, run when the process ends abnormally (panic, closed pipe).
pub fn register(hook: impl Fn() + Send + Sync + 'static) -> Registration {
    let id = NEXT.fetch_add(1, Ordering::Relaxed);
    if let Ok(mut hooks) = HOOKS.lock() {
        hooks.push((id, Box::new(hook)));
    }
    Registration(id)
}

/// The run directory of the run in progress, named by the panic line.
pub fn set_run_dir(dir: &Path) {
    if let Ok(mut slot) = RUN_DIR.lock() {
        *slot = Some(dir.to_owned());
    }
}

/// Run every registered hook on a thread of its own (the panicking thread may sit inside a
/// runtime), waiting at most a few seconds; returns how many ran.
pub fn run_hooks() -> usize {
    let (tx, rx) = std::sync::mpsc::channel();
    let worker = std::thread::Builder::new().name("stop hooks".into()).spawn(move || {
        let n = HOOKS.lock().map(|hooks| {
            hooks.iter().for_each(|(_, hook)| hook());
            hooks.len()
        });
        let _ = tx.send(n.unwrap_or(0));
    });
    if worker.is_err() {
        return 0;
    }
    rx.recv_timeout(STOP_WAIT).unwrap_or(0)
}

/// Whether an error comes from writing to a closed pipe.
pub fn is_closed_pipe(error: &anyhow::Error) -> bool {
    error
        .chain()
        .any(|cause| cause.downcast_ref::<std::io::Error>().is_some_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe))
}

fn message(info: &std::panic::PanicHookInfo<'_>) -> String {
    let payload = info.payload();
    payload
        .downcast_ref::<&str>()
        .map(|s| (*s).to_owned())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "(no message)".into())
}

/// Before `main` returns: if another thread panicked, let its hook finish stopping the arms
/// and end the process with [`PANIC_STATUS`], instead of racing it with an ordinary exit (the
/// run fails too, once the hook's stop cancels its motions).
pub fn yield_to_panic() {
    if !PANICKING.load(Ordering::SeqCst) {
        return;
    }
    std::thread::sleep(STOP_WAIT + Duration::from_secs(1));
    std::process::exit(PANIC_STATUS);
}

/// Install the panic hook: stop the arms, then one line on standard error, then exit.
/// `println!` to a closed pipe panics with "failed printing to stdout"; that is a quiet exit.
pub fn install_panic_hook() {
    std::panic::set_hook(Box::new(|info| {
        // The process ends here when arms are linked or a run is under way (see below): from
        // now on `main` must not end it first with an ordinary status.
        let linked = HOOKS.lock().map(|h| !h.is_empty()).unwrap_or(true);
        if linked || RUN_DIR.lock().map(|d| d.is_some()).unwrap_or(true) {
            PANICKING.store(true, Ordering::SeqCst);
        }
        let msg = message(info);
        let closed_pipe = msg.starts_with("failed printing to std") && msg.contains("Broken pipe");
        let stopped = run_hooks();
        if closed_pipe {
            std::process::exit(CLOSED_PIPE_STATUS);
        }
        let run = RUN_DIR.lock().ok().and_then(|d| d.clone());
        let at = info.location().map(|l| format!(" at {}:{}", l.file(), l.line())).unwrap_or_default();
        let arms = if stopped > 0 { "; both arms were sent a stop" } else { "" };
        let dir = run.as_ref().map(|d| format!("; run directory: {}", d.display())).unwrap_or_default();
        let line = format!("agdo: internal error: {}{at}{arms}{dir}", msg.replace('\n', " "));
        let _ = writeln!(std::io::stderr(), "{line}");
        // With arms linked or a run under way the process ends here, whatever thread panicked;
        // elsewhere the panic unwinds as usual (a server that catches a plugin's panic goes on).
        if stopped > 0 || run.is_some() {
            std::process::exit(PANIC_STATUS);
        }
    }));
}
