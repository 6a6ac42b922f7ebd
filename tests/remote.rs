//! The grounding service over real in-process Zenoh peers on 127.0.0.1 (multicast scouting
//! and gossip off): a `GroundingServer` on one session serves the scripted plugin, the
//! `RemotePlugin` on the other asks it. Answers must equal the local plugin's bit for bit;
//! typed errors come back as the same `GroundingError` variant; a missing or slow server is
//! an error within its timeout; unreadable requests get an error reply. Also `agdo serve`
//! as a child process reached through the plugin registry.

#![allow(clippy::unwrap_used)]

use crate::common::{self, ChildGuard};
use agdo_core::scripted::ScriptedPlugin;
use agdo_core::{
    Affordance, DepthImage, Frame, Grounding, GroundingError, GroundingPlugin, Intrinsics, PluginConfig, PluginRegistry,
};
use agdo_robots::config::{self, Role};
use agdo_robots::remote::{self, GroundingServer, RemoteError, RemoteOptions, RemotePlugin, wire};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Two connected peer sessions: the server's (listening) and the planner's.
fn sessions() -> (zenoh::Session, zenoh::Session) {
    let port = config::free_loopback_port().unwrap();
    let open = |listen, connect| {
        let settings = config::loopback_settings("remote-test", listen, connect);
        remote::open_session(settings.to_zenoh(Role::Planner).unwrap()).unwrap()
    };
    let server = open(Some(port), None);
    let planner = open(None, Some(port));
    (server, planner)
}

fn script(name: &str) -> ScriptedPlugin {
    ScriptedPlugin::from_file(&common::repo(&format!("tests/scripts/{name}"))).unwrap()
}

fn prompts(names: &[&str]) -> Vec<Affordance> {
    names.iter().map(|n| Affordance::new(n).unwrap()).collect()
}

fn options(key: &str, timeout_ms: u64) -> RemoteOptions {
    RemoteOptions {
        key: key.into(),
        timeout: Duration::from_millis(timeout_ms),
        connect_timeout: Duration::from_millis(3000),
    }
}

/// A 64x48 frame with a colour gradient, depth in millimetres and intrinsics.
fn rgbd_frame(id: u64) -> Frame {
    let (w, h) = (64u32, 48u32);
    let rgb = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 4) as u8, (y * 5) as u8, ((x + y) * 3) as u8]));
    let mm: Vec<u16> = (0..w * h).map(|i| if i % 7 == 0 { 0 } else { 600 + (i % 500) as u16 }).collect();
    let depth = DepthImage::from_millimetres(w, h, &mm).unwrap();
    let intrinsics = Intrinsics { width: w, height: h, fx: 60.5, fy: 61.0, ppx: 32.0, ppy: 24.0 };
    Frame { id, rgb, depth: Some(depth), intrinsics: Some(intrinsics) }
}

fn assert_bitwise_equal(remote: &[Grounding], local: &[Grounding]) {
    assert_eq!(remote.len(), local.len());
    for (r, l) in remote.iter().zip(local) {
        assert_eq!(r.prompt, l.prompt);
        assert_eq!(r.confidence.to_bits(), l.confidence.to_bits(), "confidence of {}", r.prompt);
        assert_eq!((r.heatmap.width(), r.heatmap.height()), (l.heatmap.width(), l.heatmap.height()));
        let bits = |g: &Grounding| g.heatmap.data().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(r), bits(l), "heatmap of {}", r.prompt);
    }
}

#[test]
fn served_scripted_plugin_answers_bit_for_bit_like_the_local_one() {
    let (server_session, planner_session) = sessions();
    let server =
        GroundingServer::serve(&server_session, "agdo/test/ground", Box::new(script("dress_optional.yaml"))).unwrap();
    let remote = RemotePlugin::connect(&planner_session, &options("agdo/test/ground", 3000)).unwrap();
    let local = script("dress_optional.yaml");
    assert_eq!(remote.name(), "remote");
    assert_eq!(remote.served_plugin(), "scripted");
    assert_eq!(remote.vocabulary(), local.vocabulary());
    assert_eq!(remote.weights_hash(), local.weights_hash());
    assert!(remote.weights_hash().is_some_and(|h| h.starts_with("sha256:")));
    // The shoulder's first answer is weak, the second strong: three rounds walk the script.
    let asked = prompts(&["grasp_shoulder", "grasp_sleeve", "put_hem", "put_center"]);
    for round in 0..3 {
        let frame = rgbd_frame(round);
        let from_remote = remote.ground(&frame, &asked).unwrap();
        let from_local = local.ground(&frame, &asked).unwrap();
        assert_bitwise_equal(&from_remote, &from_local);
    }
    assert!(remote.ground(&rgbd_frame(9), &[]).unwrap().is_empty());
    assert_eq!(server.served(), 3);
    server.stop().unwrap();
}

/// A fixture plugin whose answer is computed from the frame it is handed: the heatmap is
/// the red channel plus the depth in metres, the confidence encodes the frame id.
struct FrameEcho;

impl GroundingPlugin for FrameEcho {
    fn name(&self) -> &str {
        "frame-echo"
    }
    fn vocabulary(&self) -> &[Affordance] {
        static VOCAB: std::sync::OnceLock<Vec<Affordance>> = std::sync::OnceLock::new();
        VOCAB.get_or_init(|| prompts(&["grasp_sleeve"]))
    }
    fn ground(&self, frame: &Frame, asked: &[Affordance]) -> Result<Vec<Grounding>, GroundingError> {
        self.check_prompts(asked)?;
        let depth = frame
            .depth
            .as_ref()
            .ok_or(GroundingError::BadFrame { plugin: "frame-echo".into(), reason: "no depth".into() })?;
        let (w, h) = frame.rgb.dimensions();
        let heatmap = agdo_core::Heatmap::from_fn(w as usize, h as usize, |x, y| {
            f32::from(frame.rgb.get_pixel(x as u32, y as u32).0[0]) / 255.0 + depth.data[y * w as usize + x]
        });
        let confidence = frame.id as f32 / 100.0 + frame.intrinsics.map_or(0.0, |i| i.fx as f32 / 1000.0);
        Ok(asked.iter().map(|p| Grounding { prompt: p.clone(), heatmap: heatmap.clone(), confidence }).collect())
    }
}

#[test]
fn the_server_hands_the_plugin_the_frame_that_was_sent() {
    let (server_session, planner_session) = sessions();
    let _server = GroundingServer::serve(&server_session, "agdo/test/echo", Box::new(FrameEcho)).unwrap();
    let remote = RemotePlugin::connect(&planner_session, &options("agdo/test/echo", 3000)).unwrap();
    let frame = rgbd_frame(42);
    let asked = prompts(&["grasp_sleeve"]);
    assert_bitwise_equal(&remote.ground(&frame, &asked).unwrap(), &FrameEcho.ground(&frame, &asked).unwrap());
    // Without depth the served plugin's own `BadFrame` comes back.
    let err = remote.ground(&Frame::rgb_only(1, frame.rgb.clone()), &asked).unwrap_err();
    assert!(
        matches!(&err, GroundingError::BadFrame { plugin, reason } if plugin == "frame-echo" && reason == "no depth"),
        "{err}"
    );
}

#[test]
fn unknown_prompt_comes_back_typed_with_the_suggestion() {
    let (server_session, planner_session) = sessions();
    let _server =
        GroundingServer::serve(&server_session, "agdo/test/typo", Box::new(script("short_T-shirt.yaml"))).unwrap();
    let remote = RemotePlugin::connect(&planner_session, &options("agdo/test/typo", 3000)).unwrap();
    let asked = prompts(&["grasp_sleve"]);
    let err = remote.ground(&rgbd_frame(0), &asked).unwrap_err();
    match &err {
        GroundingError::UnknownPrompt { plugin, prompt, suggestion } => {
            assert_eq!(plugin, "scripted");
            assert_eq!(prompt, "grasp_sleve");
            assert_eq!(suggestion.as_deref(), Some("grasp_sleeve"));
        }
        other => panic!("expected UnknownPrompt, got {other:?}"),
    }
    let local = script("short_T-shirt.yaml").ground(&rgbd_frame(0), &asked).unwrap_err();
    assert_eq!(err.to_string(), local.to_string());
}

#[test]
fn no_server_is_a_clear_error_within_the_timeout() {
    let (server_session, planner_session) = sessions();
    let started = Instant::now();
    let short = RemoteOptions { connect_timeout: Duration::from_millis(300), ..options("agdo/test/nobody", 300) };
    let err = RemotePlugin::connect(&planner_session, &short).err().expect("nobody serves this key");
    assert!(matches!(&err, RemoteError::NoServer { key, timeout_ms: 300 } if key == "agdo/test/nobody"), "{err}");
    assert!(started.elapsed() < Duration::from_secs(2), "took {:?}", started.elapsed());

    // A server that goes away after the plugin was built: the next query fails fast.
    let server =
        GroundingServer::serve(&server_session, "agdo/test/gone", Box::new(script("short_T-shirt.yaml"))).unwrap();
    let remote = RemotePlugin::connect(&planner_session, &options("agdo/test/gone", 2000)).unwrap();
    assert!(remote.ground(&rgbd_frame(0), &prompts(&["put_center"])).is_ok());
    server.stop().unwrap();
    let started = Instant::now();
    let mut err = None;
    while started.elapsed() < Duration::from_secs(3) {
        match remote.ground(&rgbd_frame(1), &prompts(&["put_center"])) {
            Ok(_) => std::thread::yield_now(),
            Err(e) => {
                err = Some(e);
                break;
            }
        }
    }
    let err = err.expect("a stopped server must not keep answering");
    assert!(err.to_string().contains("no grounding server answered on `agdo/test/gone`"), "{err}");
    assert!(started.elapsed() < Duration::from_secs(3));
}

/// Wraps the scripted plugin and takes `delay` per grounding, like a slow model.
struct Slow(ScriptedPlugin, Duration);

impl GroundingPlugin for Slow {
    fn name(&self) -> &str {
        self.0.name()
    }
    fn vocabulary(&self) -> &[Affordance] {
        self.0.vocabulary()
    }
    fn ground(&self, frame: &Frame, asked: &[Affordance]) -> Result<Vec<Grounding>, GroundingError> {
        std::thread::sleep(self.1);
        self.0.ground(frame, asked)
    }
}

#[test]
fn slow_server_times_out_instead_of_hanging() {
    let (server_session, planner_session) = sessions();
    let slow = Slow(script("short_T-shirt.yaml"), Duration::from_millis(1200));
    let _server = GroundingServer::serve(&server_session, "agdo/test/slow", Box::new(slow)).unwrap();
    let remote = RemotePlugin::connect(&planner_session, &options("agdo/test/slow", 300)).unwrap();
    let started = Instant::now();
    let err = remote.ground(&rgbd_frame(0), &prompts(&["put_center"])).unwrap_err();
    let took = started.elapsed();
    assert!(matches!(&err, GroundingError::Backend { plugin, .. } if plugin == "remote"), "{err:?}");
    assert!(err.to_string().contains("did not reply within 300 ms"), "{err}");
    assert!(took >= Duration::from_millis(250) && took < Duration::from_millis(1000), "took {took:?}");
}

/// Send raw bytes to `KEY/ground` and decode the error reply.
fn raw_error(
    session: &zenoh::Session,
    key: &str,
    payload: Vec<u8>,
    encoding: zenoh::bytes::Encoding,
) -> wire::ErrorReply {
    let replies = session
        .get(format!("{key}/ground"))
        .payload(payload)
        .encoding(encoding)
        .timeout(Duration::from_secs(3))
        .wait()
        .unwrap();
    let reply = replies.recv_timeout(Duration::from_secs(4)).unwrap().expect("a reply");
    let err = reply.result().expect_err("an error reply");
    assert_eq!(err.encoding().to_string(), "application/json;agdo.grounding.error/1");
    wire::decode_error(&err.payload().to_bytes()).unwrap()
}

#[test]
fn malformed_requests_get_an_error_reply() {
    let (server_session, planner_session) = sessions();
    let server =
        GroundingServer::serve(&server_session, "agdo/test/raw", Box::new(script("short_T-shirt.yaml"))).unwrap();
    // Connecting waits until the server's queryables are visible from the planner's session.
    let _remote = RemotePlugin::connect(&planner_session, &options("agdo/test/raw", 3000)).unwrap();
    let reason = |reply: wire::ErrorReply| match reply.error {
        wire::ErrorKind::BadRequest { reason } => {
            assert_eq!(reply.request_id, None);
            reason
        }
        other => panic!("expected bad_request, got {other:?}"),
    };
    let garbage = raw_error(&planner_session, "agdo/test/raw", b"not a request".to_vec(), wire::request_encoding());
    assert!(reason(garbage).contains("`GRDQ` magic"));
    let valid = wire::encode_request(5, &rgbd_frame(5), &prompts(&["put_center"])).unwrap();
    let truncated =
        raw_error(&planner_session, "agdo/test/raw", valid[..valid.len() - 10].to_vec(), wire::request_encoding());
    assert!(reason(truncated).contains("declares"));
    let wrong = raw_error(&planner_session, "agdo/test/raw", valid.clone(), zenoh::bytes::Encoding::TEXT_PLAIN);
    assert!(reason(wrong).contains("expected encoding `application/octet-stream;agdo.grounding.request/1`"));
    // The server keeps serving well-formed requests afterwards.
    let replies =
        planner_session.get("agdo/test/raw/ground").payload(valid).encoding(wire::request_encoding()).wait().unwrap();
    let sample = replies.recv_timeout(Duration::from_secs(3)).unwrap().expect("a reply").into_result().unwrap();
    let answer = wire::decode_reply(&sample.payload().to_bytes()).unwrap();
    assert_eq!((answer.request_id, answer.frame_id, answer.plugin.as_str()), (5, 5, "scripted"));
    assert_eq!(server.served(), 4);
}

#[test]
fn remote_plugin_options_are_checked_before_connecting() {
    let mut registry = PluginRegistry::new();
    remote::register(&mut registry);
    let with = |pairs: &[(&str, &str)]| PluginConfig {
        options: pairs.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect(),
        ..Default::default()
    };
    let err = registry.create("remote", &with(&[])).err().unwrap();
    assert!(matches!(&err, GroundingError::MissingConfig { what, .. } if what.contains("option `key`")), "{err}");
    let err = registry.create("remote", &with(&[("key", "a/b"), ("timeout_ms", "soon")])).err().unwrap();
    assert!(err.to_string().contains("`timeout_ms` as a positive number of milliseconds (got `soon`)"), "{err}");
    let err = registry.create("remote", &with(&[("key", "a/b"), ("colour", "red")])).err().unwrap();
    assert!(err.to_string().contains("got `colour`"), "{err}");
    let err = registry.create("remote", &with(&[("key", "a/*")])).err().unwrap();
    assert!(err.to_string().contains("may not contain `*`"), "{err}");
}

#[test]
fn agdo_serve_answers_the_registry_built_remote_plugin() {
    let port = config::free_loopback_port().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let script_path = common::repo("tests/scripts/short_T-shirt.yaml");
    let args = ["serve", "--plugin", "scripted", "--key", "agdo/test/cli", "--listen", &endpoint, "--script"];
    let (_child, line) = common::spawn_announced(&[&args[..], &[script_path.to_str().unwrap()]].concat(), "serving");
    assert!(line.starts_with("serving scripted (") && line.contains("agdo/test/cli/ground"), "{line}");

    let mut registry = PluginRegistry::with_core_plugins();
    remote::register(&mut registry);
    let cfg = PluginConfig {
        options: [("key", "agdo/test/cli"), ("connect", endpoint.as_str()), ("timeout_ms", "3000")]
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect(),
        ..Default::default()
    };
    let remote = registry.create("remote", &cfg).unwrap();
    let local = registry.create("scripted", &PluginConfig { script: Some(script_path), ..Default::default() }).unwrap();
    assert_eq!(remote.weights_hash(), local.weights_hash());
    let asked = prompts(&["grasp_sleeve", "put_center", "grasp_shoulder", "put_hem"]);
    let frame = Frame::rgb_only(7, rgbd_frame(7).rgb);
    assert_bitwise_equal(&remote.ground(&frame, &asked).unwrap(), &local.ground(&frame, &asked).unwrap());
}

/// `agdo serve` of the scripted plugin as replica `name` of the pool on `key`, listening on
/// `port`, each forward pass held `delay_ms`; waits for its announcement.
fn replica(key: &str, name: &str, port: u16, delay_ms: u64) -> ChildGuard {
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let script = common::repo("tests/scripts/short_T-shirt.yaml");
    let delay = delay_ms.to_string();
    let args = ["serve", "--plugin", "scripted", "--key", key, "--listen", &endpoint, "--replica", name];
    let args = [&args[..], &["--fault-delay-ms", &delay, "--script", script.to_str().unwrap()]].concat();
    common::spawn_announced(&args, &format!("as replica {name} ")).0
}

fn wait_for_replicas(remote: &RemotePlugin, want: &[&str]) {
    let deadline = Instant::now() + Duration::from_secs(10);
    while remote.replicas() != want {
        assert!(Instant::now() < deadline, "replicas seen: {:?}, want {want:?}", remote.replicas());
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn a_pool_spreads_the_queries_and_a_replica_killed_mid_query_costs_less_than_a_deadline() {
    let key = "agdo/test/pool";
    let (pa, pb) = (config::free_loopback_port().unwrap(), config::free_loopback_port().unwrap());
    let delay = Duration::from_millis(300);
    let mut a = replica(key, "a", pa, delay.as_millis() as u64);
    let _b = replica(key, "b", pb, delay.as_millis() as u64);
    let config =
        remote::session_config(None, &[], &[format!("tcp/127.0.0.1:{pa}"), format!("tcp/127.0.0.1:{pb}")]).unwrap();
    let session = remote::open_session(config).unwrap();
    let timeout = Duration::from_millis(3000);
    let remote = std::sync::Arc::new(RemotePlugin::connect(&session, &options(key, 3000)).unwrap());
    wait_for_replicas(&remote, &["a", "b"]);
    let asked = prompts(&["put_center"]);
    // In turn: four queries, two to each replica.
    let mut served = Vec::new();
    for i in 0..4 {
        remote.ground(&rgbd_frame(i), &asked).unwrap();
        served.push(remote.last_served().unwrap().replica);
    }
    served.sort();
    assert_eq!(served, ["a", "a", "b", "b"]);
    // Two queries at once go to different replicas; `a` is killed while both are in flight.
    let started = Instant::now();
    let queries: Vec<_> = (0..2)
        .map(|i| {
            let (remote, asked) = (remote.clone(), asked.clone());
            std::thread::spawn(move || {
                let t = Instant::now();
                let answer = remote.ground(&rgbd_frame(10 + i), &asked);
                (answer.map(|g| g.len()), t.elapsed())
            })
        })
        .collect();
    std::thread::sleep(delay / 3);
    a.0.kill().unwrap();
    for q in queries {
        let (answer, took) = q.join().unwrap();
        println!("query in flight when replica a was killed: {answer:?} in {took:?}");
        assert_eq!(answer.unwrap(), 1, "the query lost with `a` is answered by `b`");
        assert!(took < timeout, "a lost replica cost {took:?}, more than the {timeout:?} deadline");
    }
    println!("both answered {:?} after the kill began", started.elapsed());
    wait_for_replicas(&remote, &["b"]);
    for i in 0..3 {
        let t = Instant::now();
        remote.ground(&rgbd_frame(20 + i), &asked).unwrap();
        assert_eq!(remote.last_served().unwrap().replica, "b");
        assert!(t.elapsed() < delay * 3, "took {:?}", t.elapsed());
    }
}

#[test]
fn a_replica_batches_the_frames_that_arrive_together_and_answers_each_its_own() {
    let (server_session, planner_session) = sessions();
    let key = "agdo/test/batch";
    let options_batch =
        remote::ServeOptions { replica: Some("one".into()), max_batch: 4, max_wait: Duration::from_millis(300) };
    let server = GroundingServer::serve_with(&server_session, key, Box::new(FrameEcho), &options_batch).unwrap();
    let remote = std::sync::Arc::new(RemotePlugin::connect(&planner_session, &options(key, 3000)).unwrap());
    wait_for_replicas(&remote, &["one"]);
    let asked = prompts(&["grasp_sleeve"]);
    // Four planners ask at once, one of them for a prompt the plugin does not know.
    let asks: Vec<_> = (0..4u64)
        .map(|i| {
            let (remote, asked) = (remote.clone(), asked.clone());
            std::thread::spawn(move || {
                let asked = if i == 2 { prompts(&["grasp_hem"]) } else { asked };
                let answer = remote.ground(&rgbd_frame(30 + i), &asked);
                (i, answer, remote.last_served())
            })
        })
        .collect();
    for ask in asks {
        let (i, answer, served) = ask.join().unwrap();
        if i == 2 {
            assert!(matches!(answer, Err(GroundingError::UnknownPrompt { .. })), "{answer:?}");
            continue;
        }
        let local = FrameEcho.ground(&rgbd_frame(30 + i), &asked).unwrap();
        assert_bitwise_equal(&answer.unwrap(), &local);
        let served = served.unwrap();
        assert_eq!((served.replica.as_str(), served.batch), ("one", 4), "{served:?}");
    }
    let stats = server.stats();
    assert_eq!(stats.served, 4);
    assert_eq!(stats.batches, [(4, 1)].into_iter().collect());
    // Alone, a query waits at most the batch wait, then goes in a batch of one.
    let t = Instant::now();
    remote.ground(&rgbd_frame(40), &asked).unwrap();
    assert!(t.elapsed() < Duration::from_millis(1000), "took {:?}", t.elapsed());
    assert_eq!(remote.last_served().unwrap().batch, 1);
    server.stop().unwrap();
}

#[test]
fn a_replica_serving_another_model_is_left_out_of_the_pool() {
    let (server_session, planner_session) = sessions();
    let key = "agdo/test/mixed";
    let one = |name: &str, script_file: &str| {
        let options = remote::ServeOptions { replica: Some(name.into()), ..Default::default() };
        GroundingServer::serve_with(&server_session, key, Box::new(script(script_file)), &options).unwrap()
    };
    let first = one("first", "short_T-shirt.yaml");
    let remote = RemotePlugin::connect(&planner_session, &options(key, 3000)).unwrap();
    wait_for_replicas(&remote, &["first"]);
    // Another model joins the pool under the same key: the client sees it and never asks it.
    let other = one("other", "dress_optional.yaml");
    wait_for_replicas(&remote, &["first", "other"]);
    let asked = prompts(&["put_center"]);
    for i in 0..4 {
        remote.ground(&rgbd_frame(50 + i), &asked).unwrap();
        assert_eq!(remote.last_served().unwrap().replica, "first");
    }
    assert_eq!((first.served(), other.served()), (4, 0));
    // With only the other model up, a query fails at once rather than ask it.
    first.stop().unwrap();
    wait_for_replicas(&remote, &["other"]);
    let t = Instant::now();
    let err = remote.ground(&rgbd_frame(60), &asked).unwrap_err();
    assert!(err.to_string().contains("no grounding server answered"), "{err}");
    assert!(t.elapsed() < Duration::from_millis(500), "took {:?}", t.elapsed());
    assert_eq!(other.served(), 0);
}
