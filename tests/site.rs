//! A site of two cells behind one router: `agdo router` with a site file naming two rigs
//! (`cell-a`, `cell-b`), each with its own simulated drivers (`agdo sim-arms`), camera node
//! and planner (`agdo organize --robot zenoh --camera ... --plugin remote`), and one grounding
//! pool (`agdo serve`) on a key both rigs share. Every session is a client of the router on
//! 127.0.0.1 and is named by a fixed Zenoh id; the router holds both rigs' role tables. Both
//! cells organize at once through the pool; and through the router: a session of no role
//! gets no answer from an arm, a planner of one rig none from the other rig's arms, and a
//! forged grounding replica is never seen by the planners.

use crate::common::{self, ChildGuard};
use agdo_core::record;
use agdo_robots::config::{self, Role, Settings};
use agdo_robots::remote::{self, GroundingServer, RemoteOptions, RemotePlugin};
use std::path::{Path, PathBuf};
use std::time::Duration;
use zenoh::Wait;

const POOL: &str = "agdo/site/grounding/pool";
const ROUTER_ZID: &str = "5a5a0000000000a1";
const GROUNDING_ZID: &str = "5a5a0000000000b1";
const VIEWER_ZID: &str = "5a5a0000000000c1";

/// The Zenoh id of `role` in rig `cell` (`a` or `b`); `probe` is the planner's second
/// session, the one its `remote` plugin opens (two sessions may not share an id).
fn zid(cell: char, role: &str) -> String {
    let r = ["planner", "drivers", "camera", "probe"].iter().position(|x| *x == role).unwrap();
    format!("5a5a00000000{}{r}", if cell == 'a' { "0a" } else { "0b" })
}

/// Rig `cell-X`'s settings as the session of `role` holds them (`None`: the router's copy).
fn rig_settings(cell: char, port: u16, zid: Option<String>) -> String {
    format!(
        "{{ prefix: 'agdo', rig: 'cell-{cell}', mode: 'client', connect: ['tcp/127.0.0.1:{port}'], {zid}\n  \
         access_control: {{ planner: {{ zids: ['{planner}', '{probe}'] }}, drivers: {{ zids: ['{drivers}'] }},\n  \
         camera: {{ zids: ['{camera}'] }}, grounding: {{ zids: ['{GROUNDING_ZID}'] }}, routers: {{ zids: ['{ROUTER_ZID}'] }},\n  \
         camera_keys: ['agdo/cell-{cell}/camera/**'], grounding_keys: ['agdo/site/grounding/**'] }} }}\n",
        zid = zid.map(|z| format!("zid: '{z}',")).unwrap_or_default(),
        planner = self::zid(cell, "planner"),
        probe = self::zid(cell, "probe"),
        drivers = self::zid(cell, "drivers"),
        camera = self::zid(cell, "camera"),
    )
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

fn session(path: &Path) -> zenoh::Session {
    let settings = Settings::load(path).unwrap();
    remote::open_session(settings.to_zenoh(Role::Planner).unwrap()).unwrap()
}

/// Whether any answer (reply or error reply) comes back to a query on `key`.
fn answered(session: &zenoh::Session, key: &str) -> bool {
    let replies = session.get(key).payload("not a command").timeout(Duration::from_millis(1500)).wait().unwrap();
    replies.recv_timeout(Duration::from_secs(3)).ok().flatten().is_some()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_cells_organize_at_once_through_one_router_and_one_grounding_pool() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let port = config::free_loopback_port().unwrap();
    for cell in ['a', 'b'] {
        write(d, &format!("cell-{cell}.json5"), &rig_settings(cell, port, None));
        for role in ["planner", "drivers", "camera", "probe"] {
            write(d, &format!("{role}-{cell}.json5"), &rig_settings(cell, port, Some(zid(cell, role))));
        }
    }
    write(d, "grounding.json5", &rig_settings('a', port, Some(GROUNDING_ZID.into())));
    write(d, "viewer.json5", &rig_settings('a', port, Some(VIEWER_ZID.into())));
    let site = write(
        d,
        "site.json5",
        &format!(
            "{{ listen: ['tcp/127.0.0.1:{port}'], zid: '{ROUTER_ZID}', rigs: ['cell-a.json5', 'cell-b.json5'] }}\n"
        ),
    );
    let path = |name: &str| d.join(name).to_str().unwrap().to_owned();
    let (_router, line) = common::spawn_announced(&["router", "--config", &path("site.json5")], "routing for rigs");
    assert!(line.contains("cell-a, cell-b"), "{line}");
    let _ = site;
    let mut drivers: Vec<ChildGuard> = Vec::new();
    for cell in ['a', 'b'] {
        let rig = format!("cell-{cell}");
        let config = path(&format!("drivers-{cell}.json5"));
        let child = std::process::Command::new(env!("CARGO_BIN_EXE_agdo"))
            .args(["sim-arms", "--rig", &rig, "--config", &config, "--speedup", "4", "--object-width", "0.002"])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        drivers.push(ChildGuard(child));
    }
    let (_pool, line) = common::spawn_announced(
        &[
            "serve",
            "--plugin",
            "heuristic",
            "--category",
            "shorts",
            "--key",
            POOL,
            "--replica",
            "g1",
            "--max-batch",
            "2",
            "--max-wait-ms",
            "20",
            "--settings",
            &path("grounding.json5"),
        ],
        "as replica g1",
    );
    assert!(line.contains("serving heuristic"), "{line}");

    // A forged replica: a session of no role declares a queryable and a token in the pool.
    let viewer = session(&d.join("viewer.json5"));
    let forged = GroundingServer::serve_with(
        &viewer,
        POOL,
        Box::new(
            agdo_core::scripted::ScriptedPlugin::from_file(&common::repo("tests/scripts/shorts_fallback.yaml"))
                .unwrap(),
        ),
        &remote::ServeOptions { replica: Some("forged".into()), ..Default::default() },
    )
    .unwrap();

    // Through the router: the probe (a planner of cell-a) reaches its own arms, not the
    // other rig's; the viewer reaches neither; the probe sees only the real replica.
    let probe = session(&d.join("probe-a.json5"));
    let options =
        RemoteOptions { key: POOL.into(), timeout: Duration::from_secs(10), connect_timeout: Duration::from_secs(10) };
    let pool = RemotePlugin::connect(&probe, &options).unwrap();
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(pool.replicas(), ["g1"], "the forged replica's token stops at the router");
    assert_eq!(pool.served_plugin(), "heuristic");
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    while !answered(&probe, "agdo/cell-a/arm/left/cmd") {
        assert!(std::time::Instant::now() < deadline, "cell-a's drivers never answered its planner");
    }
    assert!(!answered(&probe, "agdo/cell-b/arm/left/cmd"), "a planner of cell-a commanded cell-b's arm");
    assert!(!answered(&viewer, "agdo/cell-a/arm/left/cmd"), "a session of no role reached an arm");
    assert!(!answered(&viewer, "agdo/cell-b/arm/right/cmd"), "a session of no role reached an arm");
    drop(pool);
    probe.close().wait().unwrap();
    // The planners' grounding sessions take the probes' ids.
    std::thread::sleep(Duration::from_millis(300));

    // Each cell's camera node publishes its scene; both planners organize at once.
    let mut cameras = Vec::new();
    let mut scenes = Vec::new();
    for cell in ['a', 'b'] {
        let scene = d.join(format!("scene-{cell}"));
        let out = common::agdo(&["demo", "--categories", "shorts", "--out", scene.to_str().unwrap(), "--dry-run"]);
        assert!(out.status.success(), "{:?}", common::text(&out));
        let camera = session(&d.join(format!("camera-{cell}.json5")));
        let key = format!("agdo/cell-{cell}/camera/rgbd");
        let publisher =
            agdo_robots::camera::FileFramePublisher::spawn(&camera, &key, &scene.join("shorts/frame"), 10.0)
                .await
                .unwrap();
        cameras.push((camera, publisher));
        scenes.push(scene);
    }
    let planners: Vec<_> = ['a', 'b']
        .iter()
        .zip(&scenes)
        .map(|(cell, scene)| {
            let settings = path(&format!("planner-{cell}.json5"));
            let args: Vec<String> = [
                "organize",
                "--category",
                "shorts",
                "--robot",
                "zenoh",
                "--zenoh",
                &settings,
                "--camera",
                &format!("agdo/cell-{cell}/camera/rgbd"),
                "--calibration",
                scene.join("shorts/calibration.yaml").to_str().unwrap(),
                "--plugin",
                "remote",
                "--plugin-option",
                &format!("key={POOL}"),
                "--plugin-option",
                &format!("settings={}", path(&format!("probe-{cell}.json5"))),
                "--out",
                d.join(format!("run-{cell}")).to_str().unwrap(),
            ]
            .iter()
            .map(|s| s.to_string())
            .collect();
            std::thread::spawn(move || common::agdo(&args.iter().map(String::as_str).collect::<Vec<_>>()))
        })
        .collect();
    let started = std::time::Instant::now();
    let outputs: Vec<_> = planners.into_iter().map(|p| p.join().unwrap()).collect();
    println!("both cells organized in {:.1} s", started.elapsed().as_secs_f64());
    for (cell, out) in ['a', 'b'].iter().zip(&outputs) {
        let (stdout, stderr) = common::text(out);
        assert!(out.status.success(), "cell-{cell}: {stdout}{stderr}");
        let events = record::read_jsonl(&d.join(format!("run-{cell}/record.jsonl"))).unwrap();
        let finished = events.iter().rev().find(|e| e["event"] == "run_finished").unwrap();
        assert_eq!(finished["outcome"], "succeeded", "cell-{cell}");
        let started = events.iter().find(|e| e["event"] == "run_started").unwrap();
        assert!(started.to_string().contains("remote"), "cell-{cell} grounded with the remote plugin: {started}");
        let steps = events.iter().filter(|e| e["event"] == "step_executed" && e["outcome"] == "done").count();
        assert!(steps >= 2, "cell-{cell}: {steps} steps done");
        let grounded = events.iter().filter(|e| e["event"] == "step").count();
        assert!(grounded >= steps, "cell-{cell}: every step grounded through the pool");
    }
    assert_eq!(forged.served(), 0, "no planner's query reached the forged replica");
    for (camera, publisher) in cameras {
        publisher.stop().await;
        camera.close().await.unwrap();
    }
    forged.stop().unwrap();
    viewer.close().await.unwrap();
}
