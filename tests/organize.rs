//! `agdo organize`, `agdo demo` and `agdo replay` end to end: synthetic scenes, the heuristic
//! plugin, simulated arms over real Zenoh sessions, run records with provenance, the dry run
//! that sends nothing, input errors, and replay of a golden run.

use crate::common::{agdo, agdo_in, repo, text};
use agdo_core::record;
use serde_json::Value;
use std::path::Path;

fn synth_scene(dir: &Path, category: &str) {
    let out = agdo(&["demo", "--categories", category, "--out", dir.to_str().unwrap(), "--dry-run"]);
    let (stdout, stderr) = text(&out);
    assert!(dir.join(category).join("frame/depth.png").exists(), "{stdout}{stderr}");
}

fn commands(events: &[Value]) -> Vec<Value> {
    events
        .iter()
        .filter(|e| e["event"] == "step_executed")
        .flat_map(|e| e["detail"]["commands"].as_array().cloned().unwrap_or_default())
        .collect()
}

#[test]
fn still_demo_completes_three_categories_with_simulated_arms() {
    let dir = tempfile::tempdir().unwrap();
    let out = agdo(&["demo", "--still", "--categories", "shorts,socks,tissue", "--out", dir.path().to_str().unwrap()]);
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "{stdout}{stderr}");
    for c in ["shorts", "socks", "tissue"] {
        let run = dir.path().join(c).join("run");
        let events = record::read_jsonl(&run.join("record.jsonl")).unwrap();
        assert_eq!(events.last().unwrap()["outcome"], "succeeded", "{c}");
        let cmds = commands(&events);
        assert!(cmds.len() >= 8, "{c}: {} commands", cmds.len());
        assert!(cmds.iter().all(|c| c["outcome"] == "succeeded"), "{c}: every command succeeded");
        let html = std::fs::read_to_string(run.join("report.html")).unwrap();
        assert!(html.contains("data:image/png;base64,"), "{c}: report embeds its overlays");
    }
    assert!(stdout.contains("report:"), "{stdout}");
}

#[test]
fn every_command_carries_its_provenance() {
    let dir = tempfile::tempdir().unwrap();
    let out = agdo(&["demo", "--still", "--categories", "shorts", "--out", dir.path().to_str().unwrap()]);
    assert!(out.status.success(), "{:?}", text(&out));
    let events = record::read_jsonl(&dir.path().join("shorts/run/record.jsonl")).unwrap();
    let cmds = commands(&events);
    assert!(!cmds.is_empty());
    for c in &cmds {
        let p = &c["provenance"];
        for field in
            ["step", "prompt", "plugin", "weights_hash", "heatmap_file", "peak_pixel", "depth_m", "point_world"]
        {
            assert!(!p[field].is_null(), "command {} lacks `{field}`: {p}", c["command_id"]);
        }
        assert!(p["calibration"]["sha256"].as_str().unwrap().starts_with("sha256:"));
        assert_eq!(p["solver_status"], "solved");
        assert!(p["timings_ms"]["total"].as_f64().unwrap() >= 0.0);
        assert!(c["arm"] == "left" || c["arm"] == "right");
        let heatmap = dir.path().join("shorts/run/heatmaps").join(p["heatmap_file"].as_str().unwrap());
        assert!(heatmap.exists(), "{}", heatmap.display());
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dry_run_sends_nothing_while_a_real_run_does() {
    use agdo_robots::{RigKeys, SimOptions, SimRig};
    let dir = tempfile::tempdir().unwrap();
    synth_scene(dir.path(), "tissue");
    let scene = dir.path().join("tissue");
    // A simulated rig on a loopback peer, and a counter of every status message it publishes.
    let port = agdo_robots::config::free_loopback_port().unwrap();
    let settings = agdo_robots::config::loopback_settings("count", Some(port), None);
    let session = agdo_robots::config::open(settings.to_zenoh(agdo_robots::Role::Driver).unwrap()).await.unwrap();
    let keys = RigKeys::new("agdo", "count").unwrap();
    let sim = SimRig::spawn(
        &session,
        keys,
        SimOptions { speedup: 8.0, default_object_width: Some(0.002), ..Default::default() },
    )
    .await
    .unwrap();
    let counter = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let c2 = counter.clone();
    let _sub = session
        .declare_subscriber("agdo/count/arm/*/status")
        .callback(move |_| {
            c2.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        })
        .await
        .unwrap();
    let settings_file = dir.path().join("zenoh.json5");
    std::fs::write(
        &settings_file,
        format!("{{ rig: \"count\", mode: \"peer\", connect: [\"tcp/127.0.0.1:{port}\"] }}"),
    )
    .unwrap();
    let run = |extra: &[&str], out: &str| {
        let path = |p: &Path| p.to_str().unwrap().to_owned();
        let mut args: Vec<String> = vec![
            "organize".into(),
            "--category".into(),
            "tissue".into(),
            "--frame".into(),
            path(&scene.join("frame")),
            "--calibration".into(),
            path(&scene.join("calibration.yaml")),
            "--robot".into(),
            "zenoh".into(),
            "--zenoh".into(),
            path(&settings_file),
            "--out".into(),
            path(&dir.path().join(out)),
        ];
        args.extend(extra.iter().map(|s| s.to_string()));
        // The binary runs in its own thread so this runtime keeps serving the simulated rig.
        std::thread::spawn(move || agdo(&args.iter().map(String::as_str).collect::<Vec<_>>())).join().unwrap()
    };
    let dry = run(&["--dry-run"], "dry");
    assert!(dry.status.success(), "{:?}", text(&dry));
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    assert_eq!(counter.load(std::sync::atomic::Ordering::SeqCst), 0, "a dry run sends no command");
    let dry_events = record::read_jsonl(&dir.path().join("dry/record.jsonl")).unwrap();
    let planned = commands(&dry_events);
    assert!(!planned.is_empty(), "the dry run still plans the commands");
    assert!(planned.iter().all(|c| c["outcome"] == "not_sent"));

    let real = run(&[], "real");
    assert!(real.status.success(), "{:?}", text(&real));
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    let sent = counter.load(std::sync::atomic::Ordering::SeqCst);
    assert!(sent as usize >= planned.len(), "each sent command reports status: {sent} for {}", planned.len());
    sim.shutdown().await;
    session.close().await.unwrap();
}

#[test]
fn unknown_category_is_refused_first() {
    let out = agdo(&["organize", "--category", "sweater", "--frame", "/nonexistent", "--calibration", "/nonexistent"]);
    let (_, stderr) = text(&out);
    assert!(!out.status.success());
    assert!(stderr.contains("unknown category `sweater`"), "{stderr}");
    assert!(stderr.contains("short_T-shirt") && stderr.contains("towel"), "lists the known ones: {stderr}");
}

#[test]
fn without_category_and_terminal_it_lists_the_categories() {
    let out = agdo(&["organize", "--frame", "/nonexistent", "--calibration", "/nonexistent"]);
    let (_, stderr) = text(&out);
    assert!(!out.status.success());
    assert!(stderr.contains("no --category given and no terminal"), "{stderr}");
    assert!(stderr.contains("bag, cloth_hat"), "{stderr}");
}

#[test]
fn frame_without_depth_and_missing_calibration_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    synth_scene(dir.path(), "towel");
    let scene = dir.path().join("towel");
    let frame = scene.join("frame");
    let calibration = scene.join("calibration.yaml");
    let missing = agdo(&[
        "organize",
        "--category",
        "towel",
        "--frame",
        frame.to_str().unwrap(),
        "--calibration",
        "/nonexistent/calibration.yaml",
        "--dry-run",
    ]);
    let (_, stderr) = text(&missing);
    assert!(!missing.status.success());
    assert!(stderr.contains("/nonexistent/calibration.yaml"), "{stderr}");
    std::fs::remove_file(frame.join("depth.png")).unwrap();
    let no_depth = agdo(&[
        "organize",
        "--category",
        "towel",
        "--frame",
        frame.to_str().unwrap(),
        "--calibration",
        calibration.to_str().unwrap(),
        "--dry-run",
    ]);
    let (_, stderr) = text(&no_depth);
    assert!(!no_depth.status.success());
    assert!(stderr.contains("no depth image (expected depth.png)"), "{stderr}");
}

#[test]
fn replay_reproduces_the_golden_run() {
    let golden = repo("tests/golden/runs/shorts");
    if std::env::var_os("AGDO_BLESS").is_some() {
        let dir = tempfile::tempdir().unwrap();
        let out = agdo(&["demo", "--still", "--categories", "shorts", "--out", dir.path().to_str().unwrap()]);
        assert!(out.status.success(), "{:?}", text(&out));
        let run = dir.path().join("shorts/run");
        let _ = std::fs::remove_dir_all(&golden);
        std::fs::create_dir_all(golden.join("frames")).unwrap();
        for f in ["record.jsonl", "calibration.yaml"] {
            std::fs::copy(run.join(f), golden.join(f)).unwrap();
        }
        for entry in std::fs::read_dir(run.join("frames")).unwrap() {
            let entry = entry.unwrap();
            let target = golden.join("frames").join(entry.file_name());
            std::fs::create_dir_all(&target).unwrap();
            for f in std::fs::read_dir(entry.path()).unwrap() {
                let f = f.unwrap();
                std::fs::copy(f.path(), target.join(f.file_name())).unwrap();
            }
        }
    }
    let out_dir = tempfile::tempdir().unwrap();
    let out = agdo_in(
        &repo("."),
        &["replay", golden.to_str().unwrap(), "--out", out_dir.path().join("replay").to_str().unwrap()],
    );
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "{stdout}{stderr}");
    assert!(stdout.contains("replay: no differences"), "{stdout}");
}

#[test]
fn replay_with_another_plugin_reports_the_differences() {
    let golden = repo("tests/golden/runs/shorts");
    let out_dir = tempfile::tempdir().unwrap();
    let out = agdo(&[
        "replay",
        golden.to_str().unwrap(),
        "--plugin",
        "scripted",
        "--out",
        out_dir.path().join("replay").to_str().unwrap(),
    ]);
    let (stdout, _) = text(&out);
    assert!(!out.status.success());
    assert!(stdout.contains("differences from"), "{stdout}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn organize_reads_frames_from_a_camera_key() {
    let dir = tempfile::tempdir().unwrap();
    synth_scene(dir.path(), "socks");
    let scene = dir.path().join("socks");
    let port = agdo_robots::config::free_loopback_port().unwrap();
    let settings = agdo_robots::config::loopback_settings("cam", Some(port), None);
    let session = agdo_robots::config::open(settings.to_zenoh(agdo_robots::Role::Driver).unwrap()).await.unwrap();
    let publisher =
        agdo_robots::camera::FileFramePublisher::spawn(&session, "lab/camera/rgbd", &scene.join("frame"), 20.0)
            .await
            .unwrap();
    let settings_file = dir.path().join("zenoh.json5");
    std::fs::write(&settings_file, format!("{{ rig: \"cam\", mode: \"peer\", connect: [\"tcp/127.0.0.1:{port}\"] }}"))
        .unwrap();
    let args: Vec<String> = [
        "organize",
        "--category",
        "socks",
        "--camera",
        "lab/camera/rgbd",
        "--zenoh",
        settings_file.to_str().unwrap(),
        "--calibration",
        scene.join("calibration.yaml").to_str().unwrap(),
        "--dry-run",
        "--out",
        dir.path().join("run").to_str().unwrap(),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let out = std::thread::spawn(move || agdo(&args.iter().map(String::as_str).collect::<Vec<_>>())).join().unwrap();
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "{stdout}{stderr}");
    // The frames it grounded on came over Zenoh and equal the published directory.
    let sent = agdo_core::Frame::load_dir(&scene.join("frame"), 0, true).unwrap();
    let got = agdo_core::Frame::load_dir(&dir.path().join("run/frames/0"), 0, true).unwrap();
    assert_eq!(sent.rgb, got.rgb);
    assert_eq!(sent.depth, got.depth);
    publisher.stop().await;
    session.close().await.unwrap();
}

#[test]
fn confirm_pauses_each_step_for_the_operator() {
    // `script` gives the run a terminal; the answers: re-ground the first step, approve it,
    // then abort at the second.
    let dir = tempfile::tempdir().unwrap();
    synth_scene(dir.path(), "tissue");
    let scene = dir.path().join("tissue");
    let run = dir.path().join("run");
    let command = format!(
        "{} organize --category tissue --frame {} --calibration {} --confirm --dry-run --out {}",
        env!("CARGO_BIN_EXE_agdo"),
        scene.join("frame").display(),
        scene.join("calibration.yaml").display(),
        run.display()
    );
    let mut child = std::process::Command::new("script")
        .args(["-qec", &command, "/dev/null"])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("script(1) from util-linux");
    use std::io::Write;
    child.stdin.take().unwrap().write_all(b"r\na\nb\n").unwrap();
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("[a]pprove, [r]e-ground, [s]kip, a[b]ort?"), "{stdout}");
    let events = record::read_jsonl(&run.join("record.jsonl")).unwrap();
    let outcomes = crate::common::step_outcomes(&events);
    let expected: Vec<(String, String)> =
        [("pull_sheet", "reground"), ("pull_sheet", "done"), ("place_sheet", "failed")]
            .iter()
            .map(|(a, b)| (a.to_string(), b.to_string()))
            .collect();
    assert_eq!(outcomes, expected);
    let last = events.last().unwrap();
    assert_eq!(last["outcome"], "failed");
    assert!(last["reason"].as_str().unwrap().contains("operator aborted the run"), "{last}");
    assert!(run.join("overlays/pull_sheet-0.png").exists(), "the overlay is written before asking");
    assert!(run.join("heatmaps/pull_sheet-1.npy").exists(), "the re-grounding keeps its own heatmap");
}
