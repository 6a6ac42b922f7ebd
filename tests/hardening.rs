//! The readers of outside input under random and mutated input, in the normal suite: every
//! crash the fuzzers found (`fuzz/regressions/<target>/`) is fed again to the same entry point
//! (`agdo_core::inputs::targets`, `agdo_robots::readers::targets`); property tests give each
//! reader random bytes and mutations of its seeds and must see an error or a value, never a
//! panic; the fuzz seeds (`fuzz/seeds/`) are made by the project's own encoders and must read
//! back (`AGDO_BLESS=1` rewrites them); and the fuzz crate names exactly these targets.

use crate::common::repo;
use proptest::prelude::*;
use std::path::{Path, PathBuf};

type Target = fn(&[u8]);

fn all_targets() -> Vec<(&'static str, Target)> {
    agdo_core::inputs::targets::TARGETS.iter().chain(agdo_robots::readers::targets::TARGETS).copied().collect()
}

fn files(dir: &Path) -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> =
        std::fs::read_dir(dir).into_iter().flatten().flatten().map(|e| e.path()).filter(|p| p.is_file()).collect();
    out.sort();
    out
}

/// The seeds of a target: its folder under `fuzz/seeds/` and the repository files
/// `tools/fuzz.sh` copies in.
fn seeds(target: &str) -> Vec<Vec<u8>> {
    let mut paths = files(&repo("fuzz/seeds").join(target));
    let glob = |dir: &str, ext: &str| -> Vec<PathBuf> {
        files(&repo(dir)).into_iter().filter(|p| p.extension().is_some_and(|e| e == ext)).collect()
    };
    match target {
        "strategy" => paths.extend(glob("strategies", "yaml").into_iter().take(4)),
        "calibration" => paths.push(repo("examples/calibration.yaml")),
        "intrinsics" => paths.push(repo("tests/golden/runs/shorts/frames/0/intrinsics.json")),
        "frame_depth" => paths.push(repo("tests/golden/runs/shorts/frames/0/depth.png")),
        "assign_problem" => paths.extend(glob("examples", "json")),
        "run_record" => paths.extend(glob("tests/golden", "jsonl")),
        "scripted" => paths.extend(glob("tests/scripts", "yaml")),
        "settings" => paths.push(repo("robots/zenoh.example.json5")),
        _ => {}
    }
    paths.iter().filter_map(|p| std::fs::read(p).ok()).collect()
}

/// Feed every regression input to its reader; the number fed.
fn feed_regressions() -> usize {
    let mut fed = 0;
    for (name, target) in all_targets() {
        for file in files(&repo("fuzz/regressions").join(name)) {
            let bytes = std::fs::read(&file).unwrap();
            let outcome = std::panic::catch_unwind(|| target(&bytes));
            assert!(outcome.is_ok(), "{name}: {} panics again", file.display());
            fed += 1;
        }
    }
    fed
}

/// The regression inputs under a 1 GiB limit on the data segment, in a child process: an
/// input that makes a reader allocate without bound again aborts it.
#[test]
fn every_crash_the_fuzzers_found_stays_fixed() {
    let exe = std::env::current_exe().unwrap();
    let out = std::process::Command::new("sh")
        .args(["-c", "ulimit -d 1048576 && exec \"$0\" --exact hardening::regressions_within_a_memory_limit --ignored --nocapture"])
        .arg(&exe)
        .env("AGDO_REGRESSION_CHILD", "1")
        .output()
        .unwrap();
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "a regression input fails again:\n{stdout}{stderr}");
    assert!(stdout.contains("regressions fed:"), "{stdout}");
}

#[test]
#[ignore = "run by every_crash_the_fuzzers_found_stays_fixed under a memory limit"]
fn regressions_within_a_memory_limit() {
    if std::env::var_os("AGDO_REGRESSION_CHILD").is_none() {
        return;
    }
    let fed = feed_regressions();
    assert!(fed > 0, "fuzz/regressions holds the inputs found so far");
    println!("regressions fed: {fed}");
}

#[test]
fn the_fuzz_crate_has_a_target_per_reader() {
    let manifest = std::fs::read_to_string(repo("fuzz/Cargo.toml")).unwrap();
    let mut in_fuzz: Vec<String> = manifest
        .lines()
        .filter_map(|l| l.strip_prefix("name = \"").and_then(|n| n.strip_suffix('"')))
        .filter(|n| *n != "agdo-fuzz")
        .map(str::to_owned)
        .collect();
    let mut readers: Vec<String> = all_targets().iter().map(|(n, _)| (*n).to_owned()).collect();
    in_fuzz.sort();
    readers.sort();
    assert_eq!(in_fuzz, readers);
    for (name, _) in all_targets() {
        assert!(!seeds(name).is_empty(), "target {name} has seeds");
    }
}

/// Byte-level mutations like a fuzzer's: flips, overwrites, inserts, deletions, truncation.
#[derive(Debug, Clone)]
enum Mutation {
    Flip(usize, u8),
    Set(usize, u8),
    Insert(usize, Vec<u8>),
    Delete(usize, usize),
    Truncate(usize),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        (any::<usize>(), any::<u8>()).prop_map(|(i, b)| Mutation::Flip(i, b)),
        (any::<usize>(), prop_oneof![Just(0u8), Just(0xff), Just(b'9'), Just(b'"'), Just(b'-'), any::<u8>()])
            .prop_map(|(i, b)| Mutation::Set(i, b)),
        (any::<usize>(), proptest::collection::vec(any::<u8>(), 1..16)).prop_map(|(i, v)| Mutation::Insert(i, v)),
        (any::<usize>(), 1usize..64).prop_map(|(i, n)| Mutation::Delete(i, n)),
        any::<usize>().prop_map(Mutation::Truncate),
    ]
}

fn mutate(mut data: Vec<u8>, mutations: &[Mutation]) -> Vec<u8> {
    for m in mutations {
        let len = data.len().max(1);
        match m {
            Mutation::Flip(i, b) if !data.is_empty() => data[i % len] ^= b | 1,
            Mutation::Set(i, b) if !data.is_empty() => data[i % len] = *b,
            Mutation::Insert(i, v) => {
                let at = i % (data.len() + 1);
                data.splice(at..at, v.iter().copied());
            }
            Mutation::Delete(i, n) if !data.is_empty() => {
                let at = i % len;
                let end = (at + n).min(data.len());
                data.drain(at..end);
            }
            Mutation::Truncate(i) => data.truncate(i % (data.len() + 1)),
            _ => {}
        }
    }
    data
}

fn cases() -> u32 {
    std::env::var("AGDO_PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(256)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(), failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn random_bytes_never_panic_a_reader(data in proptest::collection::vec(any::<u8>(), 0..2048)) {
        for (_, target) in all_targets() {
            target(&data);
        }
    }

    #[test]
    fn mutated_seeds_never_panic_a_reader(pick in any::<usize>(), mutations in proptest::collection::vec(mutation(), 1..6)) {
        for (name, target) in all_targets() {
            let seeds = seeds(name);
            let seed = seeds[pick % seeds.len()].clone();
            target(&mutate(seed, &mutations));
        }
    }
}

/// The seeds the project's encoders make, by target and file name.
fn made_seeds() -> Vec<(&'static str, &'static str, Vec<u8>)> {
    use agdo_core::{Affordance, DepthImage, Frame, Grounding, Heatmap, Intrinsics};
    use agdo_robots::plane::{self, Action, ArmState, Command, CommandId, CommandReply, Lifecycle, Pose, StatusEvent};
    use agdo_robots::remote::wire;
    let rgb = image::RgbImage::from_fn(8, 6, |x, y| image::Rgb([x as u8 * 30, y as u8 * 40, 90]));
    let depth = DepthImage::from_millimetres(8, 6, &(0..48).map(|i| 400 + i * 10).collect::<Vec<u16>>()).unwrap();
    let intrinsics = Intrinsics { width: 8, height: 6, fx: 7.5, fy: 7.6, ppx: 4.0, ppy: 3.0 };
    let frame = Frame { id: 3, rgb: rgb.clone(), depth: Some(depth.clone()), intrinsics: Some(intrinsics) };
    let png = |img: &image::RgbImage| agdo_core::overlay::png_bytes(img).unwrap();
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 80).encode_image(&rgb).unwrap();
    let command = Command {
        command_id: CommandId::new("seed-left-1").unwrap(),
        arm: agdo_core::Arm::Left,
        issued_at_ms: 1_700_000_000_000,
        deadline_ms: 1_700_000_010_000,
        action: Action::MoveCartesian {
            pose: Pose::top_down([0.45, 0.1, 0.2], 0.3),
            reference: plane::Reference::Absolute,
            dynamics: plane::Dynamics::uniform(0.2),
            guards: vec![plane::ForceGuard { axis: plane::ForceAxis::Z, above_n: 5.0 }],
        },
        planner: Some("ws-1".into()),
    };
    let waypoints = Command {
        action: Action::MoveCartesianWaypoints {
            waypoints: vec![plane::Waypoint {
                pose: Pose::translation([0.0, 0.0, -0.05]),
                reference: plane::Reference::Relative,
            }],
            dynamics: plane::Dynamics::default(),
            guards: vec![],
        },
        ..command.clone()
    };
    let reply = CommandReply {
        command_id: command.command_id.clone(),
        arm: agdo_core::Arm::Left,
        accepted: true,
        reason: None,
        duplicate: false,
        last_status: Some(Lifecycle::Accepted),
    };
    let status = StatusEvent {
        command_id: command.command_id.clone(),
        arm: agdo_core::Arm::Left,
        status: Lifecycle::Aborted,
        stamp_ms: 1_700_000_000_500,
        errors: vec!["cartesian_reflex".into()],
        reason: Some("cartesian reflex".into()),
        guard_triggered: Some(0),
    };
    let state = ArmState {
        arm: agdo_core::Arm::Left,
        seq: 7,
        stamp_ms: 1_700_000_000_020,
        mode: plane::RobotMode::Move,
        q: agdo_robots::kinematics::START_POSE,
        dq: [0.01; 7],
        tcp: Pose::top_down([0.307, 0.0, 0.487], 0.0),
        gripper: plane::GripperState { width: 0.08, is_grasped: false },
        errors: vec![],
        active_command: Some(command.command_id.clone()),
        lease_holder: Some("ws-1".into()),
    };
    let json = |bytes: zenoh::bytes::ZBytes| bytes.to_bytes().to_vec();
    let prompts = vec![Affordance::new("grasp_sleeve").unwrap(), Affordance::new("put_center").unwrap()];
    let groundings: Vec<Grounding> = prompts
        .iter()
        .map(|p| Grounding {
            prompt: p.clone(),
            heatmap: Heatmap::from_fn(3, 2, |x, y| (x + y) as f32 / 4.0),
            confidence: 0.5,
        })
        .collect();
    let error = wire::ErrorKind::UnknownPrompt {
        plugin: "os-agdo".into(),
        prompt: "grasp_sleve".into(),
        suggestion: Some("grasp_sleeve".into()),
    };
    let mut stack = Vec::new();
    {
        use npyz::WriterBuilder;
        let mut w = npyz::WriteOptions::new().default_dtype().shape(&[15, 2, 3]).writer(&mut stack).begin_nd().unwrap();
        w.extend((0..90).map(|i| (i % 256) as u8)).unwrap();
        w.finish().unwrap();
    }
    let heat_dir = tempfile::tempdir().unwrap();
    Heatmap::from_fn(4, 3, |x, y| (x * y) as f32 / 6.0).write_npy(&heat_dir.path().join("h.npy")).unwrap();
    let heat = std::fs::read(heat_dir.path().join("h.npy")).unwrap();
    let annotations = serde_json::json!({"category": "towel", "view": "0", "seed": 1,
        "points": {"pick": [[2.0, 3.0]]}, "sigma_px": 4.0, "object_bbox": [0.0, 0.0, 8.0, 6.0],
        "camera_height_m": 0.8, "yaw_deg": 0.0});
    let header = r#"{"__metadata__":{"model":"ooal","affordances":"[\"grasp_sleeve\",\"put_center\"]"},"prompt_learner.ctx":{"dtype":"F32","shape":[2,2],"data_offsets":[0,16]},"w":{"dtype":"F16","shape":[3],"data_offsets":[16,22]}}"#;
    let mut safetensors = (header.len() as u64).to_le_bytes().to_vec();
    safetensors.extend_from_slice(header.as_bytes());
    safetensors.extend_from_slice(&[0u8; 22]);
    let settings = "{ rig: 'cell-1', mode: 'peer', listen: ['tcp/127.0.0.1:7447'], lease_ms: 800,\n  \
        access_control: { planner: { zids: ['a1b2c3d4'] }, drivers: { cert_common_names: ['agdo-driver'] },\n  \
        camera_keys: ['agdo/cell-1/camera/**'] },\n  safety: { max_waypoints: 16, table_floor_z: 0.03 } }\n";
    vec![
        ("frame_rgb", "small.png", png(&rgb)),
        ("frame_rgb", "small.jpg", jpeg),
        ("frame_depth", "small.png", depth.to_png_mm().unwrap()),
        ("safetensors", "tiny.safetensors", safetensors),
        ("dataset", "stack_u8.npy", stack),
        ("dataset", "heatmap_f32.npy", heat),
        ("dataset", "annotations.json", serde_json::to_vec_pretty(&annotations).unwrap()),
        ("plane", "command.json", json(plane::encode(&command).unwrap())),
        ("plane", "waypoints.json", json(plane::encode(&waypoints).unwrap())),
        ("plane", "reply.json", json(plane::encode(&reply).unwrap())),
        ("plane", "status.json", json(plane::encode(&status).unwrap())),
        ("plane", "state.json", json(plane::encode(&state).unwrap())),
        ("plane", "planner-token.txt", b"agdo/cell/planner/alive/ws-1".to_vec()),
        ("remote_wire", "request.bin", wire::encode_request(7, &frame, &prompts).unwrap()),
        ("remote_wire", "reply.bin", wire::encode_reply(7, 3, "scripted", &groundings).unwrap()),
        (
            "remote_wire",
            "reply_pool.bin",
            wire::encode_reply_served(
                7,
                3,
                "os-agdo",
                &groundings,
                Some(&wire::ServedBy { replica: "gpu-1".into(), batch: 4, forward_ms: 212.5 }),
            )
            .unwrap(),
        ),
        ("remote_wire", "error.json", wire::encode_error(Some(7), error).unwrap()),
        ("remote_wire", "describe.json", wire::encode_describe("os-agdo", &prompts, Some("sha256:00".into())).unwrap()),
        ("camera_frame", "frame.bin", agdo_robots::camera::encode_frame(&frame, 9, 1_700_000_000_000).unwrap()),
        ("settings", "peer.json5", settings.as_bytes().to_vec()),
    ]
}

#[test]
fn fuzz_seeds_come_from_the_encoders_and_read_back() {
    let bless = std::env::var_os("AGDO_BLESS").is_some();
    for (target, name, bytes) in made_seeds() {
        let path = repo("fuzz/seeds").join(target).join(name);
        if bless {
            std::fs::create_dir_all(path.parent().unwrap()).unwrap();
            std::fs::write(&path, &bytes).unwrap();
        }
        let on_disk = std::fs::read(&path).unwrap_or_default();
        let fresh = on_disk == bytes || name.ends_with(".jpg");
        assert!(fresh, "{} is stale: rerun with AGDO_BLESS=1", path.display());
    }
    // Each seed is a valid input of its reader.
    let core = |b: &[u8]| std::str::from_utf8(b).unwrap().to_owned();
    for (target, name, bytes) in made_seeds() {
        let ok = match target {
            "frame_rgb" => agdo_core::readers::decode_rgb(&bytes).is_ok(),
            "frame_depth" => agdo_core::inputs::decode_depth_mm(&bytes).is_ok(),
            "safetensors" => agdo_core::inputs::index_safetensors(&bytes).is_ok(),
            "dataset" if name == "stack_u8.npy" => agdo_core::inputs::decode_heatmap_stack(&bytes).is_ok(),
            "dataset" if name.ends_with(".npy") => agdo_core::Heatmap::from_npy_bytes(&bytes).is_ok(),
            "dataset" => agdo_core::inputs::parse_annotations(&core(&bytes)).is_ok(),
            "plane" => name.ends_with(".txt") || serde_json::from_slice::<serde_json::Value>(&bytes).is_ok(),
            "remote_wire" => match name {
                "request.bin" => agdo_robots::readers::decode_request(&bytes).is_ok(),
                "reply.bin" | "reply_pool.bin" => agdo_robots::readers::decode_reply(&bytes).is_ok(),
                "error.json" => agdo_robots::readers::decode_error(&bytes).is_ok(),
                _ => agdo_robots::readers::decode_describe(&bytes).is_ok(),
            },
            "camera_frame" => agdo_robots::readers::decode_rgbd_frame(&bytes, 0).is_ok(),
            "settings" => agdo_robots::readers::parse_settings(&core(&bytes), name).is_ok(),
            _ => false,
        };
        assert!(ok, "seed {target}/{name} does not read back");
    }
}
