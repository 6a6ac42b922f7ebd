//! The operator's console (`--ui`) in a real headless Chromium driven over WebDriver
//! (chromedriver + fantoccini): a confirmed run on simulated arms shows its first step
//! awaiting confirmation with the overlay loaded, approving moves it on, the stop button
//! stops both arms during a motion (their state says so, the record has the stop), a second
//! page is a read-only viewer; the stop latency over 20 clicks, the page's size and its load
//! time are printed. Off loopback the console needs its token (401 without it). On a
//! terminal, terminal and console answer the same confirm gate.

use crate::common::{agdo, text};
use agdo_core::record;
use fantoccini::{Client, ClientBuilder, Locator};
use serde_json::{Value, json};
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

const CHROMIUM: &str = "/usr/bin/chromium";
const CHROMEDRIVER: &str = "/usr/bin/chromedriver";

/// An `agdo` process serving a console, its standard error collected as it comes.
struct Served {
    child: Child,
    stderr: Arc<Mutex<Vec<String>>>,
}

impl Served {
    fn spawn(args: &[String]) -> Served {
        let mut child = Command::new(env!("CARGO_BIN_EXE_agdo"))
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("run agdo");
        let stderr = Arc::new(Mutex::new(Vec::new()));
        let lines = stderr.clone();
        let pipe = child.stderr.take().unwrap();
        std::thread::spawn(move || {
            for line in BufReader::new(pipe).lines().map_while(Result::ok) {
                lines.lock().unwrap().push(line);
            }
        });
        Served { child, stderr }
    }

    /// The console URL it printed.
    fn url(&mut self) -> String {
        let until = Instant::now() + Duration::from_secs(60);
        loop {
            if let Some(l) = self.stderr.lock().unwrap().iter().find(|l| l.starts_with("console: http")) {
                return l.trim_start_matches("console: ").to_owned();
            }
            if let Ok(Some(status)) = self.child.try_wait() {
                panic!("agdo ended ({status}) before serving: {:?}", self.stderr.lock().unwrap());
            }
            assert!(Instant::now() < until, "no console URL: {:?}", self.stderr.lock().unwrap());
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// One HTTP/1.1 request on loopback: (status, body).
fn http(port: u16, method: &str, path: &str, headers: &[(&str, &str)], body: &str) -> (u16, String) {
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let mut req = format!("{method} {path} HTTP/1.1\r\nConnection: close\r\nContent-Length: {}\r\n", body.len());
    if !headers.iter().any(|(k, _)| k.eq_ignore_ascii_case("host")) {
        req.push_str(&format!("Host: 127.0.0.1:{port}\r\n"));
    }
    for (k, v) in headers {
        req.push_str(&format!("{k}: {v}\r\n"));
    }
    req.push_str("\r\n");
    req.push_str(body);
    s.write_all(req.as_bytes()).unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    let status = out.split_whitespace().nth(1).and_then(|c| c.parse().ok()).unwrap_or(0);
    let body = out.split_once("\r\n\r\n").map(|(_, b)| b.to_owned()).unwrap_or_default();
    (status, body)
}

/// A GET on loopback whose body may be binary: (status, body).
fn get_bytes(port: u16, path: &str) -> (u16, Vec<u8>) {
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(s, "GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\n\r\n").unwrap();
    let mut out = Vec::new();
    s.read_to_end(&mut out).unwrap();
    let end = out.windows(4).position(|w| w == b"\r\n\r\n").map(|i| i + 4).unwrap_or(out.len());
    let head = String::from_utf8_lossy(&out[..end]).into_owned();
    let status = head.split_whitespace().nth(1).and_then(|c| c.parse().ok()).unwrap_or(0);
    (status, out[end..].to_vec())
}

fn snapshot(port: u16) -> Value {
    let (status, body) = http(port, "GET", "/api/run", &[], "");
    assert_eq!(status, 200, "{body}");
    serde_json::from_str(&body).unwrap()
}

/// Headless Chromium behind chromedriver; both end with it.
struct Browser {
    client: Option<Client>,
    driver: Child,
    _profile: tempfile::TempDir,
}

impl Browser {
    async fn start() -> Browser {
        for bin in [CHROMIUM, CHROMEDRIVER] {
            assert!(Path::new(bin).exists(), "{bin} is missing: tools/setup.sh installs chromium and chromium-driver");
        }
        let port = agdo_robots::config::free_loopback_port().unwrap();
        let driver = Command::new(CHROMEDRIVER)
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("start chromedriver");
        let until = Instant::now() + Duration::from_secs(20);
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(Instant::now() < until, "chromedriver did not listen on {port}");
            std::thread::sleep(Duration::from_millis(50));
        }
        let profile = tempfile::tempdir().unwrap();
        let args = [
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--disable-dev-shm-usage",
            "--window-size=1400,1100",
            &format!("--user-data-dir={}", profile.path().display()),
        ];
        let caps = json!({"browserName": "chrome", "goog:chromeOptions": {"binary": CHROMIUM, "args": args}});
        let Value::Object(caps) = caps else { unreachable!() };
        let connector = hyper_util::client::legacy::connect::HttpConnector::new();
        let client = ClientBuilder::new(connector)
            .capabilities(caps)
            .connect(&format!("http://127.0.0.1:{port}"))
            .await
            .expect("a WebDriver session in headless Chromium");
        Browser { client: Some(client), driver, _profile: profile }
    }

    fn c(&self) -> &Client {
        self.client.as_ref().unwrap()
    }

    async fn js(&self, script: &str) -> Value {
        self.c().execute(script, vec![]).await.unwrap()
    }

    /// Wait until `script` returns true.
    async fn until(&self, what: &str, script: &str) {
        let until = Instant::now() + Duration::from_secs(60);
        loop {
            if self.js(script).await == Value::Bool(true) {
                return;
            }
            if Instant::now() > until {
                let state =
                    self.js("return JSON.stringify(window.agdo && window.agdo.run && window.agdo.run.steps)").await;
                panic!("timed out waiting for {what}; steps: {state}");
            }
            tokio::time::sleep(Duration::from_millis(25)).await;
        }
    }

    async fn close(mut self) {
        if let Some(c) = self.client.take() {
            let _ = c.close().await;
        }
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.driver.kill();
        let _ = self.driver.wait();
    }
}

fn synth_tissue(dir: &Path) -> (PathBuf, PathBuf) {
    let out = agdo(&["demo", "--categories", "tissue", "--out", dir.to_str().unwrap(), "--dry-run"]);
    assert!(out.status.success(), "{:?}", text(&out));
    (dir.join("tissue/frame"), dir.join("tissue/calibration.yaml"))
}

fn strings(args: &[&str]) -> Vec<String> {
    args.iter().map(|s| s.to_string()).collect()
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn console_confirms_and_stops_a_run_in_a_real_browser() {
    let scene = tempfile::tempdir().unwrap();
    let (frame, calibration) = synth_tissue(scene.path());
    // The run directory outlives the test so that a person can look at the screenshot.
    let run = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("console/run");
    let _ = std::fs::remove_dir_all(&run);
    let port = agdo_robots::config::free_loopback_port().unwrap();
    let mut served = Served::spawn(&strings(&[
        "organize",
        "--category",
        "tissue",
        "--frame",
        frame.to_str().unwrap(),
        "--calibration",
        calibration.to_str().unwrap(),
        "--robot",
        "sim",
        "--sim-speedup",
        "2",
        "--confirm",
        "--ui",
        &format!("127.0.0.1:{port}"),
        "--ui-hold",
        "120",
        "--out",
        run.to_str().unwrap(),
    ]));
    let url = served.url();
    assert_eq!(url, format!("http://127.0.0.1:{port}/"), "loopback needs no token");
    // A loopback console refuses a host name that is not loopback (DNS rebinding).
    assert_eq!(http(port, "GET", "/api/run", &[("Host", "evil.example:80")], "").0, 403);

    let mut page_bytes = 0;
    for path in ["/", "/app.js", "/style.css"] {
        let (status, body) = http(port, "GET", path, &[], "");
        assert_eq!(status, 200, "{path}");
        assert!(!body.contains("https://"), "{path} loads nothing from outside");
        page_bytes += body.len();
    }

    let browser = Browser::start().await;
    let t0 = Instant::now();
    browser.c().goto(&url).await.unwrap();
    browser.until("the first snapshot drawn", "return !!(window.agdo && window.agdo.firstRun !== null)").await;
    let load_wall_ms = t0.elapsed().as_secs_f64() * 1e3;
    let timing = browser
        .js("const n = performance.getEntriesByType('navigation')[0]; \
             return {load: n.loadEventEnd - n.startTime, first: window.agdo.firstRun, \
                     bytes: performance.getEntriesByType('resource').filter(r => r.initiatorType !== 'img') \
                       .reduce((s, r) => s + r.decodedBodySize, n.decodedBodySize)};")
        .await;
    browser.until("control of the run", "return document.getElementById('role').dataset.role === 'control'").await;

    // The first step awaits confirmation, its overlay loaded.
    browser
        .until(
            "pull_sheet awaiting confirmation",
            "const g = document.getElementById('gate'); \
             const n = document.querySelector('#graphs .node[data-step=\"pull_sheet\"]'); \
             return !g.hidden && g.dataset.step === 'pull_sheet' && !!n && n.dataset.state === 'awaiting_confirmation';",
        )
        .await;
    browser
        .until(
            "the overlay image loaded",
            "const i = document.getElementById('frame-img'); \
             return i.complete && i.naturalWidth > 0 && i.src.includes('/overlays/pull_sheet-0.png');",
        )
        .await;
    let snap = snapshot(port);
    assert_eq!(snap["category"], "tissue");
    assert_eq!(snap["state"], "awaiting_confirmation");
    assert_eq!(snap["gate"]["step"], "pull_sheet");
    let steps: Vec<(String, String)> = snap["steps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| (s["id"].as_str().unwrap().to_owned(), s["state"].as_str().unwrap().to_owned()))
        .collect();
    assert_eq!(steps[0], ("pull_sheet".into(), "awaiting_confirmation".into()));
    assert_eq!(steps[1], ("place_sheet".into(), "pending".into()));
    assert_eq!(snap["arms"]["left"]["alive"], true, "{}", snap["arms"]);
    assert_eq!(snap["arms"]["right"]["state"]["mode"], "idle");
    browser.c().set_window_size(1400, 1100).await.unwrap();
    std::fs::write(run.join("console.png"), browser.c().screenshot().await.unwrap()).unwrap();

    // A second page is a read-only viewer, told so, and the server refuses its requests.
    let first = browser.c().window().await.unwrap();
    let second = browser.c().new_window(true).await.unwrap();
    browser.c().switch_to_window(second.handle.clone()).await.unwrap();
    browser.c().goto(&url).await.unwrap();
    browser.until("the viewer role", "return document.getElementById('role').dataset.role === 'viewer'").await;
    let viewer = browser
        .js("return {role: document.getElementById('role').textContent, \
                     stop: document.getElementById('stop').disabled, \
                     approve: document.querySelector('#gate button[data-choice=approve]').disabled};")
        .await;
    assert!(viewer["role"].as_str().unwrap().contains("read-only"), "{viewer}");
    assert_eq!(viewer["stop"], true, "{viewer}");
    assert_eq!(viewer["approve"], true, "{viewer}");
    let refused = browser
        .c()
        .execute_async(
            "const done = arguments[0]; \
             fetch('/api/confirm', {method: 'POST', headers: {'content-type': 'application/json', \
               'x-agdo-client': window.agdo.client}, body: JSON.stringify({step: 'pull_sheet', choice: 'approve'})}) \
             .then(r => done(r.status));",
            vec![],
        )
        .await
        .unwrap();
    assert_eq!(refused, json!(403), "a viewer cannot answer the gate");
    browser.c().close_window().await.unwrap();
    browser.c().switch_to_window(first).await.unwrap();

    // Approve: the step moves on; once an arm moves, stop.
    browser.c().find(Locator::Css("#gate button[data-choice=approve]")).await.unwrap().click().await.unwrap();
    browser
        .until(
            "pull_sheet moving",
            "const n = document.querySelector('#graphs .node[data-step=\"pull_sheet\"]'); \
             return n.dataset.state === 'moving' && document.getElementById('gate').hidden;",
        )
        .await;
    browser
        .until(
            "an arm in motion",
            "return [...document.querySelectorAll('.arm')].some(a => a.dataset.moving === 'true' && a.dataset.mode === 'move');",
        )
        .await;
    let stop = browser.c().find(Locator::Css("#stop")).await.unwrap();
    let mut sent = Vec::new();
    let mut answered = Vec::new();
    for i in 0..20 {
        browser.js("window.agdo.lastStop = null; return true;").await;
        stop.click().await.unwrap();
        browser.until("the stop's answer", "return !!window.agdo.lastStop").await;
        let r = browser.js("return window.agdo.lastStop;").await;
        assert_eq!(r["arms"], "both", "click {i}: {r}");
        assert!(r["error"].is_null(), "click {i}: {r}");
        sent.push(r["timings_ms"]["sent_after_click"].as_f64().unwrap());
        answered.push(r["timings_ms"]["answered_after_click"].as_f64().unwrap());
        if i == 0 {
            // Both simulated arms say they stopped: no motion, no active command (the
            // console samples the state streams every 100 ms).
            let stopped = |arms: &Value| {
                ["left", "right"]
                    .iter()
                    .all(|a| arms[a]["state"]["mode"] != "move" && arms[a]["state"]["active_command"].is_null())
            };
            let until = Instant::now() + Duration::from_secs(3);
            let mut arms = snapshot(port)["arms"].clone();
            while !stopped(&arms) && Instant::now() < until {
                tokio::time::sleep(Duration::from_millis(20)).await;
                arms = snapshot(port)["arms"].clone();
            }
            for arm in ["left", "right"] {
                let s = &arms[arm]["state"];
                assert_ne!(s["mode"], "move", "{arm}: {s}");
                assert!(s["active_command"].is_null(), "{arm}: {s}");
                assert!(s["dq"].as_array().unwrap().iter().all(|v| v.as_f64().unwrap().abs() < 1e-9), "{arm}: {s}");
            }
            assert!(arms["halted"].as_str().unwrap().contains("operator stop"), "{arms}");
        }
    }
    browser
        .until(
            "the run failed after the stop",
            "return document.getElementById('run-state').dataset.state === 'failed';",
        )
        .await;
    browser
        .until(
            "pull_sheet failed",
            "return document.querySelector('#graphs .node[data-step=\"pull_sheet\"]').dataset.state === 'failed';",
        )
        .await;
    let dom_arms = browser
        .js("return [...document.querySelectorAll('.arm')].map(a => a.dataset.mode + ' ' + a.dataset.moving);")
        .await;
    assert!(dom_arms.as_array().unwrap().iter().all(|m| !m.as_str().unwrap().starts_with("move")), "{dom_arms}");
    std::fs::write(run.join("console-stopped.png"), browser.c().screenshot().await.unwrap()).unwrap();

    // The record has the stops (the first before the step's failure) and the failed step.
    let until = Instant::now() + Duration::from_secs(10);
    let events = loop {
        let events = record::read_jsonl(&run.join("record.jsonl")).unwrap();
        if events.iter().filter(|e| e["event"] == "arms_stopped").count() == 20 || Instant::now() > until {
            break events;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    let stops: Vec<usize> =
        events.iter().enumerate().filter(|(_, e)| e["event"] == "operator_stop").map(|(i, _)| i).collect();
    assert_eq!(stops.len(), 20, "every click is recorded");
    let answers: Vec<&Value> = events.iter().filter(|e| e["event"] == "arms_stopped").collect();
    assert_eq!(answers.len(), 20, "and every stop's answer");
    assert!(answers.iter().all(|e| e["arms"] == "both" && e["error"].is_null()), "{answers:?}");
    let failed = events
        .iter()
        .position(|e| e["event"] == "step_executed" && e["step"] == "pull_sheet" && e["outcome"] == "failed")
        .expect("the stopped step failed");
    assert!(stops[0] < failed, "the stop is recorded before the failure it caused");
    assert_eq!(events[stops[0]]["source"], "console");
    assert!(events[failed]["reason"].as_str().unwrap().contains("stopped by"), "{}", events[failed]);
    let finished = events.iter().find(|e| e["event"] == "run_finished").unwrap();
    assert_eq!(finished["outcome"], "failed");
    let approved = events.iter().filter(|e| e["event"] == "step_executed").count();
    assert_eq!(approved, 1, "only the approved step ran");
    browser.close().await;
    drop(served);

    let (first_sent, first_answered) = (sent[0], answered[0]);
    let (sent_median, answered_median) = (median(&mut sent), median(&mut answered));
    println!(
        "console: page {page_bytes} bytes (html, js, css; the browser decoded {} without images), loaded in {:.0} ms (load event {:.0} ms, \
         first snapshot drawn at {:.0} ms); stop over 20 clicks: click to stop sent median {sent_median:.1} ms, \
         max {:.1} ms; click to both arms' answer median {answered_median:.1} ms, max {:.1} ms; \
         first click (during the motion) {first_sent:.1} ms sent, {first_answered:.1} ms answered; screenshot {}",
        timing["bytes"],
        load_wall_ms,
        timing["load"].as_f64().unwrap_or(f64::NAN),
        timing["first"].as_f64().unwrap_or(f64::NAN),
        sent.last().unwrap(),
        answered.last().unwrap(),
        run.join("console.png").display()
    );
    assert!(sent_median >= 0.0 && *sent.last().unwrap() < 1000.0, "stop latencies {sent:?}");
}

#[test]
fn console_off_loopback_needs_its_token_and_follows_the_demo() {
    let dir = tempfile::tempdir().unwrap();
    let port = agdo_robots::config::free_loopback_port().unwrap();
    let mut served = Served::spawn(&strings(&[
        "demo",
        "--categories",
        "tissue",
        "--dry-run",
        "--out",
        dir.path().to_str().unwrap(),
        "--ui",
        &format!("0.0.0.0:{port}"),
        "--ui-hold",
        "60",
    ]));
    let url = served.url();
    let token = url.split_once("?token=").map(|(_, t)| t.to_owned()).expect("a token in the printed URL");
    assert!(token.len() >= 32, "{url}");
    assert!(served.stderr.lock().unwrap().iter().any(|l| l.contains("without the token get 401")));
    for path in ["/", "/api/run", "/events", "/app.js"] {
        assert_eq!(http(port, "GET", path, &[], "").0, 401, "{path} without a token");
        assert_eq!(http(port, "GET", &format!("{path}?token=wrong{token}"), &[], "").0, 401, "{path}, wrong token");
    }
    assert_eq!(http(port, "POST", "/api/stop", &[("x-agdo-token", "nope")], "{}").0, 401);
    let (status, page) = http(port, "GET", &format!("/?token={token}"), &[], "");
    assert_eq!(status, 200);
    assert!(page.contains("id=\"stop\""), "{page}");
    // The dry run finishes; the snapshot shows it, every step done.
    let until = Instant::now() + Duration::from_secs(60);
    let snap = loop {
        let (status, body) = http(port, "GET", "/api/run", &[("x-agdo-token", &token)], "");
        assert_eq!(status, 200, "{body}");
        let snap: Value = serde_json::from_str(&body).unwrap();
        if snap["state"] == "succeeded" || Instant::now() > until {
            break snap;
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(snap["category"], "tissue");
    assert_eq!(snap["state"], "succeeded", "{snap}");
    assert!(snap["steps"].as_array().unwrap().iter().all(|s| s["state"] == "done"), "{}", snap["steps"]);
    assert_eq!(snap["arms"]["link"], "none", "a dry run has no arms");
    // A stop with the token but from no page is refused: only the controlling page acts.
    let (status, body) = http(port, "POST", "/api/stop", &[("x-agdo-token", &token)], "{}");
    assert_eq!(status, 403, "{body}");
}

/// The page's id from the `hello` event of an event stream held open on `stream`.
fn hello_client(stream: &mut std::net::TcpStream, port: u16) -> String {
    let req = format!("GET /events HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nAccept: text/event-stream\r\n\r\n");
    stream.write_all(req.as_bytes()).unwrap();
    stream.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let mut seen = String::new();
    let mut buf = [0u8; 4096];
    loop {
        let n = stream.read(&mut buf).unwrap();
        assert!(n > 0, "event stream closed: {seen}");
        seen.push_str(&String::from_utf8_lossy(&buf[..n]));
        if let Some(at) = seen.find("\"client\":\"")
            && seen.len() >= at + 10 + 32
        {
            return seen[at + 10..at + 10 + 32].to_owned();
        }
    }
}

#[test]
fn terminal_and_console_answer_the_same_confirm_gate() {
    // Through `script` the run has a terminal: it re-grounds the first step from the
    // terminal, approves it from the console, and aborts the second from the terminal; the
    // record is the terminal flow's.
    let scene = tempfile::tempdir().unwrap();
    let (frame, calibration) = synth_tissue(scene.path());
    let run = scene.path().join("run");
    let port = agdo_robots::config::free_loopback_port().unwrap();
    let command = format!(
        "{} organize --category tissue --frame {} --calibration {} --confirm --dry-run --ui 127.0.0.1:{port} --out {}",
        env!("CARGO_BIN_EXE_agdo"),
        frame.display(),
        calibration.display(),
        run.display()
    );
    let mut child = Command::new("script")
        .args(["-qec", &command, "/dev/null"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .expect("script(1) from util-linux");
    let mut stdin = child.stdin.take().unwrap();
    let mut stdout = child.stdout.take().unwrap();
    let output = Arc::new(Mutex::new(String::new()));
    let out2 = output.clone();
    std::thread::spawn(move || {
        let mut buf = [0u8; 4096];
        while let Ok(n) = stdout.read(&mut buf) {
            if n == 0 {
                break;
            }
            out2.lock().unwrap().push_str(&String::from_utf8_lossy(&buf[..n]));
        }
    });
    let prompts = |n: usize| {
        let until = Instant::now() + Duration::from_secs(60);
        while output.lock().unwrap().matches("(or answer on the console)?").count() < n {
            assert!(Instant::now() < until, "no prompt {n}: {}", output.lock().unwrap());
            std::thread::sleep(Duration::from_millis(20));
        }
    };
    prompts(1);
    stdin.write_all(b"r\n").unwrap();
    prompts(2);
    let mut events = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    let client = hello_client(&mut events, port);
    let body = r#"{"step": "pull_sheet", "choice": "approve"}"#;
    let headers = [("content-type", "application/json"), ("x-agdo-client", client.as_str())];
    let (status, answer) = http(port, "POST", "/api/confirm", &headers, body);
    assert_eq!(status, 200, "{answer}");
    prompts(3);
    let (status, _) = http(port, "POST", "/api/confirm", &headers, r#"{"step": "pull_sheet", "choice": "skip"}"#);
    assert_eq!(status, 409, "pull_sheet was answered; place_sheet is asked now");
    stdin.write_all(b"b\n").unwrap();
    assert!(child.wait().unwrap().code().is_some());
    drop(events);
    let stdout = output.lock().unwrap().clone();
    assert!(stdout.contains("answered on the console: approve"), "{stdout}");
    let events = record::read_jsonl(&run.join("record.jsonl")).unwrap();
    let outcomes = crate::common::step_outcomes(&events);
    let expected: Vec<(String, String)> =
        [("pull_sheet", "reground"), ("pull_sheet", "done"), ("place_sheet", "failed")]
            .iter()
            .map(|(a, b)| (a.to_string(), b.to_string()))
            .collect();
    assert_eq!(outcomes, expected);
    let last = events.last().unwrap();
    assert!(last["reason"].as_str().unwrap().contains("operator aborted the run"), "{last}");
}

/// A run in the simulated cell: the console follows it, each executed step names the frames
/// the world rendered before and after it (both served, and different), and the score comes.
#[test]
fn console_shows_the_frames_before_and_after_each_step_and_the_score_of_a_world_run() {
    let dir = tempfile::tempdir().unwrap();
    let port = agdo_robots::config::free_loopback_port().unwrap();
    let run = dir.path().join("shorts");
    let mut served = Served::spawn(&strings(&[
        "organize",
        "--category",
        "shorts",
        "--world",
        "--state-timeout-ms",
        "2000",
        "--out",
        run.to_str().unwrap(),
        "--ui",
        &format!("127.0.0.1:{port}"),
        "--ui-hold",
        "30",
    ]));
    served.url();
    let until = Instant::now() + Duration::from_secs(240);
    let snap = loop {
        let snap = snapshot(port);
        if !snap["scored"].is_null() || Instant::now() > until {
            break snap;
        }
        std::thread::sleep(Duration::from_millis(250));
    };
    assert_eq!(snap["state"], "succeeded", "{snap}");
    assert_eq!(snap["scored"]["success"], true, "{}", snap["scored"]);
    assert!(snap["scored"]["measures"]["coverage"].as_f64().unwrap() < 0.7);
    let run_name = snap["run"].to_string();
    let steps: Vec<&Value> = snap["steps"].as_array().unwrap().iter().filter(|s| s["state"] == "done").collect();
    assert!(!steps.is_empty(), "{}", snap["steps"]);
    for s in steps {
        let (before, after) = (&s["frames"]["before"], &s["frames"]["after"]);
        assert!(before.is_u64() && after.is_u64() && before != after, "{s}");
        let mut images = Vec::new();
        for id in [before, after] {
            let (status, body) = get_bytes(port, &format!("/files/{run_name}/frames/{id}/rgb.png"));
            assert_eq!(status, 200, "frame {id} of {}", s["id"]);
            assert!(body.starts_with(b"\x89PNG"), "frame {id} is a PNG");
            images.push(body);
        }
        assert_ne!(images[0], images[1], "the cloth moved between the frames of {}", s["id"]);
    }
}
