//! The fault table's rows that need whole processes: the planner (`agdo organize --robot
//! zenoh`) killed mid-motion, against the in-process simulated arms and the Python driver on
//! franky-sim; the grounding service (`agdo serve`) dying, alone and mid-run; the disk filling
//! while the run is recorded; a panic inside `agdo`; and a closed output pipe for every
//! subcommand. Each must end in a safe stop or a recovery. Timed faults repeat
//! `AGDO_FAULT_TRIALS` times (default 3; the README's figures come from 20) and print
//! `fault <name>: <n> trials, median <ms>, max <ms> (<what was timed>)`.

use crate::common::{agdo, repo, text};
use agdo_core::{Affordance, Arm, Frame, PluginConfig, PluginRegistry};
use agdo_robots::config::{self, Role};
use agdo_robots::plane::{self, CommandId, Lifecycle, StatusEvent};
use agdo_robots::{RigKeys, SimOptions, SimRig};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn trials() -> usize {
    std::env::var("AGDO_FAULT_TRIALS").ok().and_then(|v| v.parse().ok()).unwrap_or(3).max(1)
}

fn report(name: &str, what: &str, mut times: Vec<Duration>) -> (Duration, Duration) {
    times.sort();
    let (median, max) = (times[times.len() / 2], *times.last().unwrap());
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    println!("fault {name}: {} trials, median {:.1} ms, max {:.1} ms ({what})", times.len(), ms(median), ms(max));
    (median, max)
}

struct Killed(Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A synthetic scene (frame directory and calibration) of `category` under `dir`.
fn scene(dir: &Path, category: &str) -> (PathBuf, PathBuf) {
    let out = agdo(&["demo", "--categories", category, "--out", dir.to_str().unwrap(), "--dry-run"]);
    assert!(out.status.success(), "{:?}", text(&out));
    (dir.join(category).join("frame"), dir.join(category).join("calibration.yaml"))
}

fn settings_file(dir: &Path, rig: &str, port: u16) -> PathBuf {
    let path = dir.join(format!("{rig}.json5"));
    std::fs::write(&path, format!("{{ rig: \"{rig}\", mode: \"peer\", connect: [\"tcp/127.0.0.1:{port}\"] }}"))
        .unwrap();
    path
}

/// `agdo organize --robot zenoh` on a scene, as a child process.
fn organize(scene: &(PathBuf, PathBuf), settings: &Path, out: &Path, category: &str, extra: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_agdo"));
    c.args(["organize", "--category", category, "--robot", "zenoh"])
        .arg("--frame")
        .arg(&scene.0)
        .arg("--calibration")
        .arg(&scene.1)
        .arg("--zenoh")
        .arg(settings)
        .arg("--out")
        .arg(out)
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    c
}

/// Simulated arms whose fingers close on cloth (a still scene has none to catch), so that the
/// planner's grasp check passes as on a real rig.
fn rig_options(speedup: f64) -> SimOptions {
    SimOptions { speedup, default_object_width: Some(0.002), ..Default::default() }
}

/// Rings, never full: a subscriber that blocked would hold up the drivers' session.
type Sub = zenoh::pubsub::Subscriber<zenoh::handlers::RingChannelHandler<zenoh::sample::Sample>>;

/// The status and state streams of both arms of a rig, as the drivers publish them.
struct Watch {
    status: Sub,
    state: Sub,
    /// Commands seen executing: a command that succeeds without it is a stop.
    executing: std::collections::HashSet<CommandId>,
}

impl Watch {
    async fn new(session: &zenoh::Session, rig: &str) -> Self {
        let ring = |n| zenoh::handlers::RingChannel::new(n);
        let status = session.declare_subscriber(format!("agdo/{rig}/arm/*/status")).with(ring(1 << 14)).await.unwrap();
        let state = session.declare_subscriber(format!("agdo/{rig}/arm/*/state")).with(ring(64)).await.unwrap();
        Self { status, state, executing: Default::default() }
    }

    /// The next lifecycle event, waiting until `until`.
    async fn next(&mut self, until: Instant) -> Option<StatusEvent> {
        let left = until.saturating_duration_since(Instant::now());
        let sample = tokio::time::timeout(left, self.status.recv_async()).await.ok()?.ok()?;
        let event: StatusEvent = plane::decode(sample.payload(), Some(sample.encoding())).ok()?;
        if event.status == Lifecycle::Executing {
            self.executing.insert(event.command_id.clone());
        }
        Some(event)
    }

    /// Whether an event ends a stop (a command that succeeded without executing).
    fn is_stop(&self, e: &StatusEvent) -> bool {
        e.status == Lifecycle::Succeeded && !self.executing.contains(&e.command_id)
    }

    /// Forget the state samples queued so far.
    fn drain_state(&self) {
        while let Ok(Some(_)) = self.state.try_recv() {}
    }

    /// The first arm motion under way (a state sample in mode `move` naming its command).
    async fn motion(&self, until: Instant) -> Option<(Arm, CommandId)> {
        loop {
            let left = until.saturating_duration_since(Instant::now());
            let sample = tokio::time::timeout(left, self.state.recv_async()).await.ok()?.ok()?;
            let Ok(state) = plane::decode::<plane::ArmState>(sample.payload(), Some(sample.encoding())) else {
                continue;
            };
            if state.mode == plane::RobotMode::Move
                && let Some(id) = state.active_command
            {
                return Some((state.arm, id));
            }
        }
    }
}

/// Run `agdo organize` as the planner, wait for its first arm motion, kill it with SIGKILL
/// and time how long the drivers take to abort that motion.
async fn kill_planner_mid_motion(watch: &mut Watch, mut planner: Command) -> Duration {
    watch.drain_state();
    planner.stderr(Stdio::null());
    let mut child = Killed(planner.spawn().unwrap());
    let (_, moving) =
        watch.motion(Instant::now() + Duration::from_secs(60)).await.expect("the planner starts a motion");
    tokio::time::sleep(Duration::from_millis(100)).await;
    child.0.kill().unwrap();
    let killed = Instant::now();
    let _ = child.0.wait();
    loop {
        let event = watch.next(killed + Duration::from_secs(5)).await.expect("the drivers stop the motion");
        if event.command_id == moving && event.status.is_terminal() {
            assert_eq!(event.status, Lifecycle::Aborted, "{event:?}");
            assert!(event.reason.as_deref().unwrap_or("").contains("planner"), "{event:?}");
            return killed.elapsed();
        }
    }
}

#[test]
fn planner_killed_mid_motion_stops_the_simulated_arms_within_500_ms() {
    crate::robots::run(Duration::from_secs(240), async {
        let dir = tempfile::tempdir().unwrap();
        let scene = scene(dir.path(), "towel");
        let port = config::free_loopback_port().unwrap();
        let driver = config::loopback_settings("kill-cell", Some(port), None);
        let session = config::open(driver.to_zenoh(Role::Driver).unwrap()).await.unwrap();
        let keys = RigKeys::new("agdo", "kill-cell").unwrap();
        let sim = SimRig::spawn(&session, keys, rig_options(1.0)).await.unwrap();
        let mut watch = Watch::new(&session, "kill-cell").await;
        let settings = settings_file(dir.path(), "kill-cell", port);
        let mut times = Vec::new();
        for trial in 0..trials() {
            let out = dir.path().join(format!("run-{trial}"));
            times.push(kill_planner_mid_motion(&mut watch, organize(&scene, &settings, &out, "towel", &[])).await);
        }
        let (_, max) = report("planner_killed_sim", "SIGKILL of the planner to the drivers' abort", times);
        assert!(max < Duration::from_millis(500), "the drivers stop the arms within 500 ms");
        sim.shutdown().await;
    });
}

#[test]
fn planner_killed_mid_motion_stops_the_franky_sim_arms_within_500_ms() {
    crate::robots::run(Duration::from_secs(240), async {
        let dir = tempfile::tempdir().unwrap();
        let scene = scene(dir.path(), "towel");
        let port = config::free_loopback_port().unwrap();
        let _rig = crate::robots::franky_sim::spawn_rig("fkill", port);
        let observer =
            config::open(config::loopback_settings("fkill", None, Some(port)).to_zenoh(Role::Planner).unwrap())
                .await
                .unwrap();
        let mut watch = Watch::new(&observer, "fkill").await;
        let settings = settings_file(dir.path(), "fkill", port);
        let mut times = Vec::new();
        for trial in 0..trials() {
            let out = dir.path().join(format!("run-{trial}"));
            times.push(kill_planner_mid_motion(&mut watch, organize(&scene, &settings, &out, "towel", &[])).await);
        }
        let (_, max) = report("planner_killed_franky", "SIGKILL of the planner to the Python driver's abort", times);
        assert!(max < Duration::from_millis(500), "the driver stops the arms within 500 ms");
    });
}

/// `agdo serve` with the scripted plugin on a free port; waits for its announcement.
fn serve(key: &str) -> (Killed, String) {
    let port = config::free_loopback_port().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut child = Killed(
        Command::new(env!("CARGO_BIN_EXE_agdo"))
            .args(["serve", "--plugin", "scripted", "--key", key, "--listen", &endpoint])
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let stdout = child.0.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let line = rx.recv_timeout(Duration::from_secs(20)).expect("agdo serve announces itself");
    assert!(line.starts_with("serving"), "{line}");
    (child, endpoint)
}

#[test]
fn grounding_service_dying_fails_the_next_grounding_at_once() {
    let mut registry = PluginRegistry::with_core_plugins();
    agdo_robots::remote::register(&mut registry);
    let prompt = [Affordance::new("pick").unwrap()];
    let frame = Frame::rgb_only(1, image::RgbImage::new(32, 24));
    let mut times = Vec::new();
    for trial in 0..trials() {
        let key = format!("agdo/fault/ground-{trial}");
        let (mut server, endpoint) = serve(&key);
        let options = [("key", key.as_str()), ("connect", endpoint.as_str()), ("timeout_ms", "3000")];
        let cfg = PluginConfig {
            options: options.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect(),
            ..Default::default()
        };
        let remote = registry.create("remote", &cfg).unwrap();
        remote.ground(&frame, &prompt).unwrap();
        server.0.kill().unwrap();
        let killed = Instant::now();
        let _ = server.0.wait();
        let err = remote.ground(&frame, &prompt).unwrap_err();
        times.push(killed.elapsed());
        assert!(err.to_string().contains(&key), "the error names the service: {err}");
    }
    let (_, max) = report("grounding_died", "kill of `agdo serve` to the planner's grounding error", times);
    assert!(max < Duration::from_secs(4), "within the grounding timeout");
}

#[test]
fn grounding_service_dying_mid_run_fails_the_run_and_stops_the_arms() {
    crate::robots::run(Duration::from_secs(240), async {
        let dir = tempfile::tempdir().unwrap();
        let scene = scene(dir.path(), "towel");
        let port = config::free_loopback_port().unwrap();
        let session = config::open(config::loopback_settings("gdie", Some(port), None).to_zenoh(Role::Driver).unwrap())
            .await
            .unwrap();
        let sim = SimRig::spawn(&session, RigKeys::new("agdo", "gdie").unwrap(), rig_options(8.0)).await.unwrap();
        let mut watch = Watch::new(&session, "gdie").await;
        let settings = settings_file(dir.path(), "gdie", port);
        // The heuristic plugin, served: the same answers as in process.
        let gport = config::free_loopback_port().unwrap();
        let gendpoint = format!("tcp/127.0.0.1:{gport}");
        let mut server = Killed(
            Command::new(env!("CARGO_BIN_EXE_agdo"))
                .args(["serve", "--plugin", "heuristic", "--category", "towel", "--key", "agdo/gdie/grounding"])
                .args(["--listen", &gendpoint])
                .stdout(Stdio::piped())
                .stderr(Stdio::null())
                .spawn()
                .unwrap(),
        );
        let mut line = String::new();
        BufReader::new(server.0.stdout.take().unwrap()).read_line(&mut line).unwrap();
        assert!(line.starts_with("serving"), "{line}");
        let out = dir.path().join("run");
        let options = ["key=agdo/gdie/grounding".to_owned(), format!("connect={gendpoint}"), "timeout_ms=3000".into()];
        let mut extra = vec!["--plugin", "remote"];
        for o in &options {
            extra.extend(["--plugin-option", o.as_str()]);
        }
        let planner = organize(&scene, &settings, &out, "towel", &extra).spawn().unwrap();
        // The first step done (its ten commands, five phases on two arms), the service dies.
        let until = Instant::now() + Duration::from_secs(60);
        let mut done = 0;
        while done < 10 {
            let e = watch.next(until).await.expect("the first step runs");
            if e.status == Lifecycle::Succeeded && watch.executing.contains(&e.command_id) {
                done += 1;
            }
        }
        server.0.kill().unwrap();
        let killed = Instant::now();
        let mut stops: Vec<(Arm, Duration)> = Vec::new();
        while !(stops.iter().any(|(a, _)| *a == Arm::Left) && stops.iter().any(|(a, _)| *a == Arm::Right)) {
            let e = watch.next(killed + Duration::from_secs(20)).await.expect("both arms get a stop");
            if watch.is_stop(&e) {
                stops.push((e.arm, killed.elapsed()));
            }
        }
        let (exit, stderr) = tokio::task::spawn_blocking(move || {
            let out = planner.wait_with_output().unwrap();
            (out.status, String::from_utf8_lossy(&out.stderr).into_owned())
        })
        .await
        .unwrap();
        assert!(!exit.success(), "the run fails");
        assert!(!stderr.contains("panicked"), "{stderr}");
        let events = agdo_core::record::read_jsonl(&out.join("record.jsonl")).unwrap();
        let last = run_finished(&events);
        assert_eq!(last["outcome"], "failed");
        assert!(last["reason"].as_str().unwrap().contains("agdo/gdie/grounding"), "{last}");
        assert!(stops.iter().any(|(a, _)| *a == Arm::Left) && stops.iter().any(|(a, _)| *a == Arm::Right));
        let last = stops.last().map(|(_, t)| t.as_secs_f64() * 1e3).unwrap_or_default();
        println!(
            "fault grounding_died_mid_run: run failed naming the service, both arms stopped {last:.0} ms after the kill"
        );
        sim.shutdown().await;
    });
}

/// Run `script` in a new user and mount namespace with a small tmpfs at `mount`, when the
/// machine allows unprivileged namespaces.
fn in_small_tmpfs(mount: &Path, size_kb: u64, inner: &Command) -> Option<Command> {
    let probe = Command::new("unshare").args(["-rm", "true"]).status().ok()?;
    if !probe.success() {
        return None;
    }
    let quote = |s: &std::ffi::OsStr| format!("'{}'", s.to_string_lossy().replace('\'', "'\\''"));
    let line: Vec<String> = std::iter::once(inner.get_program()).chain(inner.get_args()).map(quote).collect();
    let mut c = Command::new("unshare");
    c.args(["-rm", "sh", "-c"])
        .arg(format!("mount -t tmpfs -o size={size_kb}k tmpfs {} && exec {}", quote(mount.as_os_str()), line.join(" ")))
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    Some(c)
}

#[test]
fn full_disk_while_recording_stops_the_arms_and_says_why() {
    crate::robots::run(Duration::from_secs(240), async {
        let dir = tempfile::tempdir().unwrap();
        let scene = scene(dir.path(), "towel");
        let port = config::free_loopback_port().unwrap();
        let session = config::open(config::loopback_settings("full", Some(port), None).to_zenoh(Role::Driver).unwrap())
            .await
            .unwrap();
        let sim = SimRig::spawn(&session, RigKeys::new("agdo", "full").unwrap(), rig_options(8.0)).await.unwrap();
        let mut watch = Watch::new(&session, "full").await;
        let settings = settings_file(dir.path(), "full", port);
        let mount = dir.path().join("disk");
        std::fs::create_dir_all(&mount).unwrap();
        // Room for the first steps' heatmaps, overlays and frame, not for the whole run.
        let inner = organize(&scene, &settings, &mount.join("run"), "towel", &[]);
        let (mut child, variant) = match in_small_tmpfs(&mount, 3072, &inner) {
            Some(mut c) => (c.spawn().unwrap(), "a 3 MiB tmpfs"),
            None => {
                // No namespaces here: the record itself goes to /dev/full from the first line.
                let run = mount.join("run");
                std::fs::create_dir_all(&run).unwrap();
                std::os::unix::fs::symlink("/dev/full", run.join("record.jsonl")).unwrap();
                (organize(&scene, &settings, &run, "towel", &[]).spawn().unwrap(), "record.jsonl on /dev/full")
            }
        };
        let exit = tokio::task::spawn_blocking(move || {
            let exit = child.wait().unwrap();
            let mut stderr = String::new();
            std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut stderr).unwrap();
            (exit, stderr)
        });
        let (exit, stderr) = exit.await.unwrap();
        assert!(!exit.success(), "the run fails: {stderr}");
        assert!(!stderr.contains("panicked"), "{stderr}");
        assert!(stderr.contains("No space left on device"), "the error says why: {stderr}");
        // Motions that ran were followed by a stop of both arms before the exit.
        let mut stopped = std::collections::BTreeSet::new();
        while let Some(e) = watch.next(Instant::now() + Duration::from_millis(300)).await {
            if watch.is_stop(&e) {
                stopped.insert((e.arm, e.command_id.clone()));
            }
        }
        let moved = !watch.executing.is_empty();
        let stopped: Vec<Arm> = stopped.into_iter().map(|(a, _)| a).collect();
        if moved {
            assert!(stopped.contains(&Arm::Left) && stopped.contains(&Arm::Right), "both arms stopped: {stopped:?}");
        }
        let line = stderr.lines().find(|l| l.starts_with("error:")).unwrap_or_default().to_owned();
        println!("fault disk_full ({variant}): {}, arms moved: {moved}, stops: {}; {line}", exit, stopped.len());
        sim.shutdown().await;
    });
}

#[test]
fn a_panic_mid_motion_stops_both_arms_and_names_the_run() {
    crate::robots::run(Duration::from_secs(240), async {
        let dir = tempfile::tempdir().unwrap();
        let scene = scene(dir.path(), "towel");
        let port = config::free_loopback_port().unwrap();
        let session =
            config::open(config::loopback_settings("panic", Some(port), None).to_zenoh(Role::Driver).unwrap())
                .await
                .unwrap();
        let sim = SimRig::spawn(&session, RigKeys::new("agdo", "panic").unwrap(), rig_options(1.0)).await.unwrap();
        let mut watch = Watch::new(&session, "panic").await;
        let settings = settings_file(dir.path(), "panic", port);
        let out = dir.path().join("run");
        let mut planner = organize(&scene, &settings, &out, "towel", &[]);
        planner.env("AGDO_FAULT_PANIC_AFTER_MS", "1500");
        let child = planner.spawn().unwrap();
        let waited = tokio::task::spawn_blocking(move || child.wait_with_output().unwrap());
        let mut canceled = 0;
        let mut stopped = Vec::new();
        while let Some(e) = watch.next(Instant::now() + Duration::from_secs(8)).await {
            if e.status == Lifecycle::Canceled {
                canceled += 1;
            }
            if watch.is_stop(&e) && !stopped.contains(&e.arm) {
                stopped.push(e.arm);
            }
            if stopped.len() == 2 {
                break;
            }
        }
        let output = waited.await.unwrap();
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(output.status.code(), Some(101), "{stderr}");
        assert!(stopped.contains(&Arm::Left) && stopped.contains(&Arm::Right), "both arms stopped first: {stopped:?}");
        let lines: Vec<&str> = stderr.lines().filter(|l| l.starts_with("agdo: internal error")).collect();
        assert_eq!(lines.len(), 1, "one line: {stderr}");
        assert!(!stderr.contains("panicked at"), "only that line: {stderr}");
        assert!(lines[0].starts_with("agdo: internal error: injected fault"), "{stderr}");
        assert!(lines[0].contains(&format!("run directory: {}", out.display())), "{stderr}");
        println!("fault panic: exit 101, {canceled} motion(s) canceled, both arms stopped; {}", lines[0]);
        sim.shutdown().await;
    });
}

/// Spawn `agdo args`, its standard output a pipe whose reader is already gone.
fn into_closed_pipe(args: &[&str], dir: &Path) -> std::process::Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_agdo"))
        .args(args)
        .current_dir(dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    child.wait_with_output().unwrap()
}

#[test]
fn every_subcommand_ends_quietly_into_a_closed_pipe() {
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| dir.path().join(p).to_string_lossy().into_owned();
    let r = |p: &str| repo(p).to_string_lossy().into_owned();
    let synth = agdo(&["synth", "--out", &d("data"), "--per-category", "1", "--category", "towel,shorts"]);
    assert!(synth.status.success(), "{:?}", text(&synth));
    let (frame, calibration) = scene(&dir.path().join("scene"), "towel");
    let (frame, calibration) = (frame.to_string_lossy().into_owned(), calibration.to_string_lossy().into_owned());
    let heat = agdo_core::Heatmap::from_fn(8, 8, |x, _| x as f32 / 8.0);
    heat.write_npy(&dir.path().join("pred.npy")).unwrap();
    image::GrayImage::from_fn(8, 8, |x, _| image::Luma([(x * 30) as u8])).save(dir.path().join("gt.png")).unwrap();
    let rgb = format!("{frame}/rgb.png");
    let cases: Vec<Vec<String>> = [
        vec!["--help"],
        vec!["--version"],
        vec!["strategies", "list"],
        vec!["strategies", "show", "towel"],
        vec!["strategies", "check", &r("strategies")],
        vec!["strategies", "graph", "towel", "--format", "mermaid"],
        vec!["strategies", "schema"],
        vec![
            "organize",
            "--category",
            "towel",
            "--frame",
            &frame,
            "--calibration",
            &calibration,
            "--dry-run",
            "--out",
            &d("org"),
        ],
        vec!["demo", "--categories", "towel", "--dry-run", "--out", &d("demo")],
        vec!["replay", &r("tests/golden/runs/shorts"), "--out", &d("replay")],
        vec![
            "plan",
            "--category",
            "shorts",
            "--plugin",
            "scripted",
            "--script",
            &r("tests/scripts/shorts_fallback.yaml"),
            "--out",
            &d("plan"),
        ],
        vec!["synth", "--out", &d("synth2"), "--per-category", "1", "--category", "towel"],
        vec!["metrics", "--pred", &d("pred.npy"), "--gt", &d("gt.png")],
        vec!["ground", "--plugin", "heuristic", "--image", &rgb, "--prompt", "pick"],
        vec!["assign", "--schema"],
        vec!["assign", "--problem", &r("examples/assign-both.json")],
        vec!["sim-arms", "--rig", "pipe", "--listen", "tcp/127.0.0.1:0", "--run-for", "0.5"],
        vec!["serve", "--plugin", "scripted", "--key", "agdo/pipe/ground", "--listen", "tcp/127.0.0.1:0"],
        vec![
            "train",
            "--plugin",
            "ooal",
            "--init",
            "random:tiny",
            "--data",
            &d("data"),
            "--out",
            &d("train"),
            "--iters",
            "1",
            "--no-initial-eval",
        ],
        vec!["eval", "--plugin", "heuristic", "--data", &d("data")],
        vec!["compare", "--a", "heuristic:", "--b", "heuristic:", "--data", &d("data"), "--out", &d("cmp")],
        vec!["bench", "--help"],
    ]
    .iter()
    .map(|c| c.iter().map(|s| s.to_string()).collect())
    .collect();
    for case in &cases {
        let args: Vec<&str> = case.iter().map(String::as_str).collect();
        let out = into_closed_pipe(&args, &repo("."));
        let stderr = String::from_utf8_lossy(&out.stderr);
        let code = out.status.code();
        assert!(matches!(code, Some(0) | Some(141)), "agdo {}: exit {:?}\n{stderr}", case.join(" "), out.status);
        assert!(!stderr.contains("panicked") && !stderr.contains("Broken pipe"), "agdo {}:\n{stderr}", case.join(" "));
    }
    println!("closed pipe: {} subcommand invocations, each exit 0 or 141 without a message", cases.len());
}

/// What the test camera does once the first motion is under way.
#[derive(Clone, Copy, PartialEq, Debug)]
enum CameraFault {
    /// Publishes nothing more.
    Stops,
    /// Repeats its last message, old stamp and all (a driver stuck on one buffer).
    Stale,
}

/// `agdo organize --camera` on a live camera of the test's that fails (`fault`) once the first
/// motion runs: the planner must refuse to ground on anything older than that motion, end the
/// run naming the camera and stop both arms. Returns the time from the fault to both stops.
async fn camera_fault_run(dir: &Path, trial: usize, fault: CameraFault) -> Duration {
    let rig = format!("cam{trial}");
    let scene = scene(&dir.join(&rig), "shorts");
    let port = config::free_loopback_port().unwrap();
    let session =
        config::open(config::loopback_settings(&rig, Some(port), None).to_zenoh(Role::Driver).unwrap()).await.unwrap();
    let sim = SimRig::spawn(&session, RigKeys::new("agdo", &rig).unwrap(), rig_options(8.0)).await.unwrap();
    let mut watch = Watch::new(&session, &rig).await;
    let settings = settings_file(dir, &rig, port);
    let key = format!("agdo/{rig}/camera/rgbd");
    let frame = agdo_core::Frame::load_dir(&scene.0, 0, true).unwrap();
    // 0: live, 1: the fault.
    let state = std::sync::Arc::new(std::sync::atomic::AtomicU8::new(0));
    let publisher = session.declare_publisher(key.clone()).encoding(agdo_robots::camera::encoding()).await.unwrap();
    let camera = {
        let state = state.clone();
        tokio::spawn(async move {
            let mut last: Option<Vec<u8>> = None;
            for seq in 1.. {
                tokio::time::sleep(Duration::from_millis(100)).await;
                let bytes = match (state.load(std::sync::atomic::Ordering::SeqCst), fault) {
                    (0, _) => agdo_robots::camera::encode_frame(&frame, seq, plane::now_ms()).unwrap(),
                    (_, CameraFault::Stale) => match &last {
                        Some(b) => b.clone(),
                        None => continue,
                    },
                    (_, CameraFault::Stops) => continue,
                };
                // The session closes at the end of the trial; the camera goes with it.
                if publisher.put(bytes.clone()).await.is_err() {
                    break;
                }
                last = Some(bytes);
            }
        })
    };
    let out = dir.join(format!("{rig}-run"));
    let mut planner = Command::new(env!("CARGO_BIN_EXE_agdo"));
    planner
        .args(["organize", "--category", "shorts", "--robot", "zenoh", "--camera", &key, "--settle-timeout", "1"])
        .arg("--calibration")
        .arg(&scene.1)
        .arg("--zenoh")
        .arg(&settings)
        .arg("--out")
        .arg(&out)
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    watch.drain_state();
    let child = planner.spawn().unwrap();
    watch.motion(Instant::now() + Duration::from_secs(60)).await.expect("the first step moves the arms");
    state.store(1, std::sync::atomic::Ordering::SeqCst);
    let faulted = Instant::now();
    let mut stops: Vec<Arm> = Vec::new();
    let mut after_stop = 0;
    while !(stops.contains(&Arm::Left) && stops.contains(&Arm::Right)) {
        let e = watch.next(faulted + Duration::from_secs(30)).await.expect("both arms get a stop");
        if watch.is_stop(&e) {
            stops.push(e.arm);
        }
    }
    let stopped = faulted.elapsed();
    // Nothing moves after the stops.
    while let Some(e) = watch.next(Instant::now() + Duration::from_millis(500)).await {
        if e.status == Lifecycle::Executing {
            after_stop += 1;
        }
    }
    let output = tokio::task::spawn_blocking(move || child.wait_with_output().unwrap()).await.unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr).into_owned();
    camera.abort();
    assert_eq!(after_stop, 0, "no motion after the stop");
    assert!(!stderr.contains("panicked"), "{stderr}");
    let events = agdo_core::record::read_jsonl(&out.join("record.jsonl")).unwrap();
    let last = run_finished(&events);
    assert_eq!(last["outcome"], "failed", "{last}\n{stderr}");
    let reason = last["reason"].as_str().unwrap();
    assert!(reason.contains(&format!("no frame on `{key}` taken after the last motion ended")), "{reason}");
    if fault == CameraFault::Stale {
        // The stuck camera's newest frame is named, with its old stamp.
        assert!(reason.contains("newest: seq "), "{reason}");
    }
    // Only the step that was under way ran; no step grounded on an old frame.
    let executed: Vec<&serde_json::Value> = events.iter().filter(|e| e["event"] == "step_executed").collect();
    assert_eq!(executed.len(), 1, "{executed:?}");
    for e in events.iter().filter(|e| e["event"] == "step_executed") {
        for c in e["detail"]["commands"].as_array().into_iter().flatten() {
            let id = CommandId::new(c["command_id"].as_str().unwrap()).unwrap();
            let arm: Arm = c["arm"].as_str().unwrap().parse().unwrap();
            assert!(sim.executions(arm, &id) <= 1, "{id} executed twice");
        }
    }
    sim.shutdown().await;
    let _ = session.close().await;
    stopped
}

/// The run's end: the planner's last event, after which only the run's summaries (robot
/// time, and in the simulated cell the score and the world's figures) may come.
fn run_finished(events: &[serde_json::Value]) -> &serde_json::Value {
    let at = events.iter().rposition(|e| e["event"] == "run_finished").expect("a run_finished event");
    for e in &events[at + 1..] {
        assert!(
            ["robot_time", "scored", "world_stats"].contains(&e["event"].as_str().unwrap_or("")),
            "{e} after the end"
        );
    }
    &events[at]
}

#[test]
fn a_camera_that_stops_or_goes_stale_ends_the_run_with_both_arms_stopped() {
    crate::robots::run(Duration::from_secs(600), async {
        let dir = tempfile::tempdir().unwrap();
        for fault in [CameraFault::Stops, CameraFault::Stale] {
            let mut times = Vec::new();
            for trial in 0..trials() {
                let sub = dir.path().join(format!("{fault:?}"));
                std::fs::create_dir_all(&sub).unwrap();
                times.push(camera_fault_run(&sub, trial, fault).await);
            }
            let name = format!("camera_{}", format!("{fault:?}").to_lowercase());
            report(&name, "the fault to both arms stopped, with --settle-timeout 1", times);
        }
    });
}
