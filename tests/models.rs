//! models tests: the tch OS-AGDO and OOAL plugins against the PyTorch reference of
//! `tools/reference`. The fixtures are made at test time with small random weights under the
//! real names (`tools/make_model_fixtures.py`), converted by `tools/export_checkpoint.py` as a
//! published checkpoint would be, and compared in fp32 within 1e-5 for every affordance, with
//! and without OEKFM on fixed keypoints; bf16 is compared with fp32 by SIM. Also: weight files
//! with missing or mis-shaped tensors, prompts outside the vocabulary, the CLIP BPE tokens,
//! `tools/export_backbones.py` on random backbones, random models saved and reloaded,
//! `agdo ground`, and OEKFM's released ORB mode (ORB on the normalised input times 255 cast to
//! uint8): the same picture as the reference makes, the same keypoints as OpenCV finds on it,
//! the same fused map as the reference gives with those keypoints.

use crate::common::{agdo, python, repo, text};
use agdo_core::{
    Affordance, BatchRequest, Frame, GroundingError, GroundingPlugin, Heatmap, PluginConfig, Precision,
    PrecisionChoice, metrics,
};
use agdo_plugins::learned::LearnedPlugin;
use agdo_plugins::models::model::TRAINABLE_PREFIXES;
use agdo_plugins::models::oekfm::{self, OekfmInput, OrbParams};
use agdo_plugins::models::preprocess;
use agdo_plugins::models::tokenizer::ClipTokenizer;
use agdo_plugins::models::weights::WeightFile;
use agdo_plugins::models::{GroundingModel, ModelConfig, ModelKind};
use agdo_plugins::tch::{Device, Kind, Tensor};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

const TOLERANCE: f64 = 1e-5;
const KINDS: [ModelKind; 2] = [ModelKind::OsAgdo, ModelKind::Ooal];

struct Fixtures {
    _dir: tempfile::TempDir,
    root: PathBuf,
    expected: WeightFile,
}

fn run_python(args: &[&str]) -> String {
    let out = Command::new(python()).args(args).current_dir(repo("")).output().expect("run python");
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "python {args:?} failed:\n{stdout}\n{stderr}");
    stdout
}

/// Reference fixtures and the two converted weight files, made once per test run.
fn fixtures() -> &'static Fixtures {
    static FIXTURES: OnceLock<Fixtures> = OnceLock::new();
    FIXTURES.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().to_owned();
        let r = root.to_str().unwrap();
        run_python(&["tools/make_model_fixtures.py", "models", r]);
        for kind in KINDS {
            let name = kind.name();
            let (pth, st) = (format!("{r}/{name}.pth"), format!("{r}/{name}.safetensors"));
            let heads = ["--dino-heads", "2", "--text-heads", "2", "--decoder-heads", "2"];
            let mut args = vec!["tools/export_checkpoint.py", pth.as_str(), st.as_str()];
            args.extend(heads);
            print!("{}", run_python(&args));
        }
        let expected = WeightFile::open(&root.join("expected.safetensors")).unwrap();
        Fixtures { _dir: dir, root, expected }
    })
}

fn weights(kind: ModelKind) -> PathBuf {
    fixtures().root.join(format!("{}.safetensors", kind.name()))
}

fn plugin(kind: ModelKind, precision: Precision, no_oekfm: bool) -> LearnedPlugin {
    let cfg =
        PluginConfig { weights: Some(weights(kind)), precision: precision.into(), no_oekfm, ..Default::default() };
    LearnedPlugin::from_config(kind, &cfg).unwrap()
}

fn expected(name: &str) -> Tensor {
    fixtures().expected.tensor(name).unwrap()
}

fn image(name: &str) -> image::RgbImage {
    let t = expected(name);
    let size = t.size();
    let n = t.numel();
    let mut data = vec![0u8; n];
    t.copy_data(&mut data, n);
    image::RgbImage::from_raw(size[1] as u32, size[0] as u32, data).unwrap()
}

fn keypoints() -> Vec<[f32; 2]> {
    let t = expected("keypoints");
    let n = t.numel();
    let mut flat = vec![0f32; n];
    t.copy_data(&mut flat, n);
    flat.chunks(2).map(|c| [c[0], c[1]]).collect()
}

fn vocabulary() -> Vec<Affordance> {
    agdo_core::vocab::agddo15_affordances()
}

fn max_abs_diff(map: &Heatmap, reference: &Tensor) -> f64 {
    let r = reference.to_kind(Kind::Float).contiguous();
    let n = r.numel();
    assert_eq!(n, map.data().len());
    let mut data = vec![0f32; n];
    r.copy_data(&mut data, n);
    map.data().iter().zip(&data).map(|(a, b)| f64::from((a - b).abs())).fold(0.0, f64::max)
}

fn sim(a: &Heatmap, b: &Heatmap) -> f64 {
    let prep = |h: &Heatmap| {
        let d: Vec<f64> = h.data().iter().map(|&v| f64::from(v)).collect();
        metrics::prepare_prediction(&d, h.width(), h.height()).unwrap()
    };
    metrics::evaluate_prepared(&prep(a), &prep(b)).unwrap().sim
}

#[test]
fn fp32_matches_reference_for_every_affordance() {
    let prompts = vocabulary();
    for kind in KINDS {
        let p = plugin(kind, Precision::Fp32, false);
        p.set_fixed_keypoints(Some(keypoints()));
        let staged = p.ground_stages(&Frame::rgb_only(1, image("image")), &prompts).unwrap();
        let raw_ref = expected(&format!("{}.raw", kind.name()));
        let oekfm_ref = (kind == ModelKind::OsAgdo).then(|| expected("os-agdo.oekfm"));
        let (mut worst_raw, mut worst_oekfm) = (0.0f64, 0.0f64);
        for (i, g) in staged.iter().enumerate() {
            let d = max_abs_diff(&g.raw, &raw_ref.get(i as i64));
            assert!(d < TOLERANCE, "{} {}: raw max abs diff {d:e}", kind.name(), g.prompt);
            worst_raw = worst_raw.max(d);
            match (kind, &g.refined) {
                (ModelKind::OsAgdo, Some(refined)) => {
                    let d = max_abs_diff(refined, &oekfm_ref.as_ref().unwrap().get(i as i64));
                    assert!(d < TOLERANCE, "{} {}: OEKFM max abs diff {d:e}", kind.name(), g.prompt);
                    worst_oekfm = worst_oekfm.max(d);
                }
                (ModelKind::Ooal, None) => {}
                other => panic!("unexpected refinement state {other:?}"),
            }
        }
        match kind {
            ModelKind::OsAgdo => {
                println!("parity os-agdo fp32: raw max abs diff {worst_raw:.3e}, with OEKFM {worst_oekfm:.3e}")
            }
            ModelKind::Ooal => println!("parity ooal fp32: raw max abs diff {worst_raw:.3e} (OOAL has no OEKFM)"),
        }
        // Different affordances must give different maps, or the check above proves little.
        assert!(max_abs_diff(&staged[0].raw, &raw_ref.get(4)) > 1e-3);
    }
}

#[test]
fn resized_input_and_single_prompts_match_reference() {
    for kind in KINDS {
        let p = plugin(kind, Precision::Fp32, true);
        let rect = Frame::rgb_only(2, image("image_rect"));
        let reference = expected(&format!("{}.rect_raw", kind.name()));
        // One prompt at a time, in a different order: each query is independent.
        let mut worst = 0.0f64;
        for (i, a) in vocabulary().iter().enumerate().rev() {
            let g = p.ground(&rect, std::slice::from_ref(a)).unwrap();
            let d = max_abs_diff(&g[0].heatmap, &reference.get(i as i64));
            assert!(d < TOLERANCE, "{} {a} on 320x240: max abs diff {d:e}", kind.name());
            worst = worst.max(d);
        }
        println!("parity {} fp32 on a resized 320x240 photo, one prompt per call: {worst:.3e}", kind.name());
    }
}

#[test]
fn bf16_stays_close_to_fp32() {
    let prompts = vocabulary();
    let frame = Frame::rgb_only(3, image("image"));
    for kind in KINDS {
        let full = plugin(kind, Precision::Fp32, false);
        let half = plugin(kind, Precision::Bf16, false);
        full.set_fixed_keypoints(Some(keypoints()));
        half.set_fixed_keypoints(Some(keypoints()));
        let a = full.ground(&frame, &prompts).unwrap();
        let b = half.ground(&frame, &prompts).unwrap();
        let sims: Vec<f64> = a.iter().zip(&b).map(|(x, y)| sim(&x.heatmap, &y.heatmap)).collect();
        let mean = sims.iter().sum::<f64>() / sims.len() as f64;
        let min = sims.iter().copied().fold(1.0, f64::min);
        let diff = a.iter().zip(&b).map(|(x, y)| max_abs_diff(&x.heatmap, &to_tensor(&y.heatmap))).fold(0.0, f64::max);
        println!("bf16 vs fp32 {}: SIM mean {mean:.4}, min {min:.4}, max abs diff {diff:.3e}", kind.name());
        assert!(min >= 0.99, "{}: bf16 SIM {min}", kind.name());
    }
}

#[test]
fn a_batch_of_frames_gives_each_frame_the_maps_it_gets_alone() {
    let vocab = vocabulary();
    let pick = |idx: &[usize]| idx.iter().map(|&i| vocab[i].clone()).collect::<Vec<_>>();
    let mirrored = image::imageops::flip_horizontal(&image("image"));
    let frames =
        [Frame::rgb_only(10, image("image")), Frame::rgb_only(11, image("image_rect")), Frame::rgb_only(12, mirrored)];
    let prompts = [pick(&[0, 4, 7]), pick(&[4]), pick(&[9, 2, 0, 13])];
    let unknown = vec![Affordance::new("grasp_sleve").unwrap()];
    for kind in KINDS {
        for precision in [Precision::Fp32, Precision::Bf16] {
            // ORB runs on each frame of the batch (no fixed keypoints): OEKFM refines every
            // frame with its own.
            let p = plugin(kind, precision, false);
            let mut batch: Vec<BatchRequest<'_>> =
                frames.iter().zip(&prompts).map(|(frame, prompts)| BatchRequest { frame, prompts }).collect();
            batch.insert(1, BatchRequest { frame: &frames[0], prompts: &unknown });
            let batched = p.ground_batch(&batch);
            assert_eq!(batched.len(), 4);
            assert!(
                matches!(batched[1], Err(GroundingError::UnknownPrompt { .. })),
                "the bad request gets its own error: {:?}",
                batched[1].as_ref().err()
            );
            let answers: Vec<&Vec<agdo_core::Grounding>> =
                [0, 2, 3].iter().map(|&i| batched[i].as_ref().unwrap()).collect();
            let (mut worst_diff, mut worst_sim) = (0.0f64, 1.0f64);
            for ((frame, prompts), answer) in frames.iter().zip(&prompts).zip(answers) {
                let alone = p.ground(frame, prompts).unwrap();
                assert_eq!(answer.len(), prompts.len());
                for (a, b) in alone.iter().zip(answer) {
                    assert_eq!(a.prompt, b.prompt);
                    worst_diff = worst_diff.max(max_abs_diff(&a.heatmap, &to_tensor(&b.heatmap)));
                    worst_sim = worst_sim.min(sim(&a.heatmap, &b.heatmap));
                }
            }
            println!(
                "{} {precision}: batch of 3 frames vs one at a time: max abs diff {worst_diff:.3e}, SIM min {worst_sim:.5}",
                kind.name()
            );
            match precision {
                Precision::Fp32 => {
                    assert!(worst_diff < TOLERANCE, "{}: fp32 batch differs by {worst_diff:e}", kind.name())
                }
                Precision::Bf16 => assert!(worst_sim >= 0.99, "{}: bf16 batch SIM {worst_sim}", kind.name()),
            }
        }
    }
}

fn to_tensor(h: &Heatmap) -> Tensor {
    Tensor::from_slice(h.data())
}

#[test]
fn tokenizer_and_end_of_text_positions_match_open_clip() {
    let tokens: serde_json::Map<String, serde_json::Value> =
        serde_json::from_str(&fixtures().expected.metadata()["tokens"]).unwrap();
    let tokenizer = ClipTokenizer::new();
    for (text, ids) in &tokens {
        let ids: Vec<u16> = serde_json::from_value(ids.clone()).unwrap();
        assert_eq!(tokenizer.encode(text), ids, "tokens of {text:?}");
    }
    for kind in KINDS {
        let model = GroundingModel::load(&weights(kind), Device::Cpu, Precision::Fp32).unwrap();
        let reference = expected(&format!("{}.eot", kind.name()));
        let eot: Vec<i64> = (0..reference.numel() as i64).map(|i| reference.int64_value(&[i])).collect();
        assert_eq!(model.network().eot, eot, "{} end-of-text positions", kind.name());
    }
}

/// Rewrite a weight file through Python: drop `drop` tensors, reshape `reshape` to [2, 3].
fn edited_weights(kind: ModelKind, drop: &[&str], reshape: &[&str], out: &Path) {
    let code = "import sys, json, torch\n\
        from safetensors import safe_open\nfrom safetensors.torch import save_file\n\
        src, dst, drop, reshape = sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), json.loads(sys.argv[4])\n\
        f = safe_open(src, 'pt')\n\
        t = {k: f.get_tensor(k) for k in f.keys() if k not in drop}\n\
        t.update({k: torch.zeros(2, 3) for k in reshape})\n\
        save_file(t, dst, metadata=f.metadata())\n";
    let (d, r) = (serde_json::to_string(drop).unwrap(), serde_json::to_string(reshape).unwrap());
    run_python(&["-c", code, weights(kind).to_str().unwrap(), out.to_str().unwrap(), &d, &r]);
}

fn load_error(kind: ModelKind, path: &Path) -> String {
    let cfg = PluginConfig { weights: Some(path.to_owned()), ..Default::default() };
    match LearnedPlugin::from_config(kind, &cfg) {
        Err(e @ GroundingError::Weights { .. }) => e.to_string(),
        Err(other) => panic!("expected a weights error, got {other}"),
        Ok(_) => panic!("a broken weight file loaded"),
    }
}

#[test]
fn missing_and_misshaped_tensors_are_listed() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("missing.safetensors");
    let gone = ["seg_decoder.decoder.layers.1.multihead_attn.k.weight", "sem.spatial_att.0.bias"];
    edited_weights(ModelKind::OsAgdo, &gone, &[], &missing);
    let err = load_error(ModelKind::OsAgdo, &missing);
    println!("missing tensors: {err}");
    assert!(gone.iter().all(|g| err.contains(g)) && err.contains("2 missing tensor(s)"), "{err}");

    let shaped = dir.path().join("misshaped.safetensors");
    edited_weights(ModelKind::Ooal, &[], &["lln_linear.1.weight"], &shaped);
    let err = load_error(ModelKind::Ooal, &shaped);
    println!("mis-shaped tensor: {err}");
    assert!(err.contains("lln_linear.1.weight: stored [2, 3], expected [64, 64]"), "{err}");

    // A tensor the architecture is read from is reported the same way.
    let shape_source = dir.path().join("no_pos.safetensors");
    edited_weights(ModelKind::Ooal, &["aff_text_encoder.positional_embedding"], &[], &shape_source);
    let err = load_error(ModelKind::Ooal, &shape_source);
    assert!(err.contains("aff_text_encoder.positional_embedding"), "{err}");

    // The wrong model for the plugin.
    let err = load_error(ModelKind::OsAgdo, &weights(ModelKind::Ooal));
    assert!(err.contains("holds a `ooal` model, not `os-agdo`"), "{err}");
}

#[test]
fn prompts_outside_the_vocabulary_are_refused() {
    let p = plugin(ModelKind::Ooal, Precision::Fp32, false);
    let frame = Frame::rgb_only(4, image("image"));
    match p.ground(&frame, &[Affordance::new("grasp_sleve").unwrap()]) {
        Err(GroundingError::UnknownPrompt { prompt, suggestion, .. }) => {
            assert_eq!(prompt, "grasp_sleve");
            assert_eq!(suggestion.as_deref(), Some("grasp_sleeve"));
        }
        other => panic!("expected an unknown-prompt error, got {other:?}"),
    }
    let err = p.ground(&frame, &[Affordance::new("fold_towel").unwrap()]).unwrap_err();
    println!("unknown prompt: {err}");
    assert!(matches!(err, GroundingError::UnknownPrompt { .. }));
    let missing = LearnedPlugin::from_config(ModelKind::Ooal, &PluginConfig::default()).err().unwrap();
    assert!(matches!(missing, GroundingError::MissingConfig { .. }), "{missing}");
}

#[test]
fn export_backbones_maps_random_dinov2_and_open_clip() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().to_str().unwrap();
    run_python(&["tools/make_model_fixtures.py", "backbones", d]);
    let out = format!("{d}/init.safetensors");
    let (dino, clip) = (format!("{d}/dinov2.pth"), format!("{d}/clip.pt"));
    let heads = ["--dino-heads", "2", "--text-heads", "2", "--decoder-heads", "2"];
    for kind in KINDS {
        let mut args = vec![
            "tools/export_backbones.py",
            "--model",
            kind.name(),
            "--dinov2",
            &dino,
            "--clip",
            &clip,
            "--out",
            &out,
        ];
        args.extend(heads);
        print!("{}", run_python(&args));
        let model = GroundingModel::load(Path::new(&out), Device::Cpu, Precision::Fp32).unwrap();
        assert_eq!(model.kind(), kind);
        let reference = WeightFile::open(&dir.path().join("backbone_reference.safetensors")).unwrap();
        let vars = model.var_store().variables();
        for name in ["dino_model.blocks.3.attn.qkv.weight", "dino_model.pos_embed", "dino_model.norm.bias"] {
            let diff = (&vars[name] - reference.tensor(name).unwrap()).abs().max().double_value(&[]);
            assert_eq!(diff, 0.0, "{name} copied from the DINOv2 state dict");
        }
        // The prompt buffers built in Python (open_clip BPE) equal those built here.
        let learner = &model.network().prompt_learner;
        let (prefix, suffix) = (learner.token_prefix.copy(), learner.token_suffix.copy());
        let embedding = reference.tensor("token_embedding").unwrap();
        learner.fill_from_token_embedding(&embedding, model.affordances(), &ClipTokenizer::new()).unwrap();
        let d1 = (&prefix - &learner.token_prefix).abs().max().double_value(&[]);
        let d2 = (&suffix - &learner.token_suffix).abs().max().double_value(&[]);
        assert_eq!((d1, d2), (0.0, 0.0), "{}: prompt buffers differ", kind.name());
        let p = LearnedPlugin::from_model(model, false).unwrap();
        let g = p.ground(&Frame::rgb_only(5, image("image")), &vocabulary()[..2]).unwrap();
        assert!(g.iter().all(|g| g.heatmap.max() > 0.0 && g.heatmap.max() < 1.0));
    }
}

#[test]
fn random_models_save_and_reload_with_every_name() {
    let dir = tempfile::tempdir().unwrap();
    let names: Vec<String> = agdo_core::vocab::AGDDO15_AFFORDANCES.iter().map(|s| s.to_string()).collect();
    let model = GroundingModel::random(&ModelConfig::tiny(ModelKind::OsAgdo), &names, Device::Cpu, 3).unwrap();
    let path = dir.path().join("random.safetensors");
    model.save(&path).unwrap();
    let stored = WeightFile::open(&path).unwrap().shapes();
    for name in [
        "dino_model.mask_token",
        "seg_decoder.decoder.layers.0.self_attn.in_proj_weight",
        "prompt_learner.token_suffix",
    ] {
        assert!(stored.contains_key(name), "{name} not saved");
    }
    assert_eq!(stored["prompt_learner.token_suffix"], vec![15, 52, 32]);
    let trainable = model.variables_with_prefix(&TRAINABLE_PREFIXES);
    assert!(trainable.iter().any(|(n, _)| n == "prompt_learner.ctx"));
    assert!(trainable.iter().all(|(n, _)| !n.starts_with("dino_model.") && !n.starts_with("sem.")));

    let frame = Frame::rgb_only(6, image("image"));
    let prompts = &vocabulary()[3..6];
    let in_memory = LearnedPlugin::from_model(model, false).unwrap().ground(&frame, prompts).unwrap();
    let cfg =
        PluginConfig { weights: Some(path), no_oekfm: true, precision: PrecisionChoice::Fp32, ..Default::default() };
    let reloaded = LearnedPlugin::from_config(ModelKind::OsAgdo, &cfg).unwrap().ground(&frame, prompts).unwrap();
    // The reloaded weights are the same numbers, but memory-mapped at another alignment, so
    // libtorch may block and vectorise the products differently and sum in another order: the
    // maps agree to fp32 rounding, not bit for bit (on an AVX2 EPYC they differ every time).
    // TOLERANCE (1e-5 on maps in [0, 1]) is the bound the reference parity uses: a product of
    // K <= 3072 fp32 terms reordered moves by about sqrt(K) * 6e-8 = 3e-6 of its magnitude.
    for (a, b) in in_memory.iter().zip(&reloaded) {
        let d = max_abs_diff(&a.heatmap, &to_tensor(&b.heatmap));
        assert!(d < TOLERANCE, "{} differs after save and load by {d:e}", a.prompt);
        assert!(a.heatmap.max() > 0.0, "{}: an empty map proves nothing", a.prompt);
    }
}

#[test]
fn agdo_ground_writes_raw_heatmaps_and_overlays() {
    let dir = tempfile::tempdir().unwrap();
    let photo = dir.path().join("photo.png");
    image("image").save(&photo).unwrap();
    let (raw, overlay) = (dir.path().join("heat.npy"), dir.path().join("overlay.png"));
    let w = weights(ModelKind::OsAgdo);
    let args = [
        "ground",
        "--plugin",
        "os-agdo",
        "--weights",
        w.to_str().unwrap(),
        "--image",
        photo.to_str().unwrap(),
        "--prompt",
        "grasp_sleeve",
        "--prompt",
        "hang",
        "--raw-out",
        raw.to_str().unwrap(),
        "--overlay",
        overlay.to_str().unwrap(),
        "--no-oekfm",
        "--precision",
        "fp32",
    ];
    let out = agdo(&args);
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "{stdout}\n{stderr}");
    println!("{stdout}");
    assert!(stderr.contains("os-agdo: computing in fp32 (fp32 as asked)"), "{stderr}");
    let reference = expected("os-agdo.raw");
    for (name, channel) in [("grasp_sleeve", 4), ("hang", 6)] {
        let map = Heatmap::read_npy(&dir.path().join(format!("heat-{name}.npy"))).unwrap();
        assert!(max_abs_diff(&map, &reference.get(channel)) < TOLERANCE, "{name}");
        let picture = image::open(dir.path().join(format!("overlay-{name}.png"))).unwrap();
        assert_eq!((picture.width(), picture.height()), (224, 224));
    }
    // Without --precision the CPU decides, and says how.
    let auto = agdo(&args[..args.len() - 2]);
    let (_, auto_err) = text(&auto);
    assert!(auto.status.success(), "{auto_err}");
    let native = agdo_plugins::cpu::this_cpu().native_bf16;
    let want = if native { "computing in bf16 (auto: bf16" } else { "computing in fp32 (auto: fp32" };
    assert!(auto_err.contains(want), "{auto_err}");
    let bad = agdo(&[
        "ground",
        "--plugin",
        "ooal",
        "--weights",
        w.to_str().unwrap(),
        "--image",
        photo.to_str().unwrap(),
        "--prompt",
        "hang",
    ]);
    assert!(!bad.status.success());
    assert!(text(&bad).1.contains("not `ooal`"), "{}", text(&bad).1);
}

#[test]
fn released_orb_mode_matches_opencv_and_the_reference_fusion() {
    let photo = image("image");
    let cfg = |mode: &str| {
        let mut c = PluginConfig {
            weights: Some(weights(ModelKind::OsAgdo)),
            precision: PrecisionChoice::Fp32,
            ..Default::default()
        };
        c.options.insert("oekfm_input".into(), mode.into());
        c
    };
    let released = LearnedPlugin::from_config(ModelKind::OsAgdo, &cfg("released")).unwrap();
    assert_eq!(released.oekfm_input(), OekfmInput::Released);
    let staged = released.ground_stages(&Frame::rgb_only(7, photo.clone()), &vocabulary()).unwrap();
    let keypoints = released.last_keypoints().unwrap();
    assert!(keypoints.len() > 20, "only {} released-mode keypoints", keypoints.len());

    // The reference makes the released picture from its own preprocessing (truncate, wrap
    // modulo 256) and fuses its raw maps with our keypoints.
    let dir = tempfile::tempdir().unwrap();
    let (kp_path, out_path) = (dir.path().join("keypoints.json"), dir.path().join("released.safetensors"));
    std::fs::write(&kp_path, serde_json::to_string(&keypoints).unwrap()).unwrap();
    let code = "import sys, json, torch\n\
        sys.path.insert(0, 'tools')\n\
        from reference import models as ref\n\
        from safetensors import safe_open\nfrom safetensors.torch import save_file\n\
        f = safe_open(sys.argv[1], 'pt')\n\
        x = ref.preprocess(f.get_tensor('image'))[0].permute(1, 2, 0)\n\
        picture = (torch.trunc(x * 255).to(torch.int64) % 256).to(torch.uint8).contiguous()\n\
        kps = [tuple(k) for k in json.load(open(sys.argv[2]))]\n\
        fused = ref.oekfm(f.get_tensor('os-agdo.raw'), kps).contiguous()\n\
        save_file({'picture': picture, 'fused': fused}, sys.argv[3])\n";
    let expected_path = fixtures().root.join("expected.safetensors");
    run_python(&["-c", code, expected_path.to_str().unwrap(), kp_path.to_str().unwrap(), out_path.to_str().unwrap()]);
    let reference = WeightFile::open(&out_path).unwrap();

    let ours = oekfm::released_image(&preprocess::prepare(&photo, Device::Cpu).unwrap().tensor).unwrap();
    let picture = reference.tensor("picture").unwrap();
    let mut theirs = vec![0u8; picture.numel()];
    let n = theirs.len();
    picture.copy_data(&mut theirs, n);
    assert_eq!(ours.as_raw(), &theirs, "the released picture differs from the reference's");
    let wrapped = theirs.iter().zip(photo.as_raw()).filter(|(a, b)| a != b).count();
    assert!(wrapped > theirs.len() / 2, "the released picture should not be the photo");

    // OpenCV on the reference's picture finds exactly the keypoints the plugin used.
    let from_opencv =
        oekfm::orb_keypoints(&image::RgbImage::from_raw(224, 224, theirs).unwrap(), &OrbParams::default()).unwrap();
    assert_eq!(from_opencv, keypoints, "released-mode keypoints differ from OpenCV ORB on the released picture");
    let photo_mode = oekfm::orb_keypoints(&photo, &OrbParams::default()).unwrap();
    assert_ne!(photo_mode, keypoints, "the two modes should see different pictures");

    let fused = reference.tensor("fused").unwrap();
    let mut worst = 0.0f64;
    for (i, g) in staged.iter().enumerate() {
        let d = max_abs_diff(g.refined.as_ref().unwrap(), &fused.get(i as i64));
        assert!(d < TOLERANCE, "{}: released-mode fused map differs by {d:e}", g.prompt);
        worst = worst.max(d);
    }
    println!(
        "released ORB mode: {} keypoints, same as OpenCV on the reference picture; fused maps max abs diff {worst:.3e}",
        keypoints.len()
    );
    let bad = LearnedPlugin::from_config(ModelKind::OsAgdo, &cfg("tensor")).err().unwrap().to_string();
    assert!(bad.contains("unknown OEKFM input `tensor`"), "{bad}");
}

#[test]
fn fp32_weights_are_mapped_and_bf16_converted_once() {
    let path = weights(ModelKind::OsAgdo);
    let full = GroundingModel::load(&path, Device::Cpu, Precision::Fp32).unwrap();
    assert!(full.is_mapped(), "fp32 on the CPU maps the file");
    let half = GroundingModel::load(&path, Device::Cpu, Precision::Bf16).unwrap();
    assert!(!half.is_mapped());
    let file = WeightFile::open(&path).unwrap();
    for (name, var) in half.var_store().variables() {
        assert_eq!(var.kind(), Kind::BFloat16, "{name}");
        let stored = file.tensor(&name).unwrap().to_kind(Kind::BFloat16).to_kind(Kind::Float);
        assert_eq!((var.to_kind(Kind::Float) - &stored).abs().max().double_value(&[]), 0.0, "{name}");
        let mapped = &full.var_store().variables()[&name];
        assert_eq!(mapped.kind(), Kind::Float);
        assert_eq!((mapped - file.tensor(&name).unwrap()).abs().max().double_value(&[]), 0.0, "{name}");
    }
    // The hash is computed on first use and is the SHA-256 of the file.
    use sha2::Digest;
    let want: String = sha2::Sha256::digest(std::fs::read(&path).unwrap()).iter().map(|b| format!("{b:02x}")).collect();
    assert_eq!(full.weights_hash(), Some(want.as_str()));
    let p = plugin(ModelKind::OsAgdo, Precision::Bf16, false);
    assert_eq!(GroundingPlugin::weights_hash(&p), Some(want));
}

#[test]
fn cpu_detection_agrees_with_libtorch() {
    // The Python torch of the virtualenv is the same libtorch build; it reads the same
    // environment caps (ATEN_CPU_CAPABILITY, ONEDNN_MAX_CPU_ISA) this process does.
    let cpu = agdo_plugins::cpu::this_cpu();
    let out = run_python(&[
        "-c",
        "import torch; print(torch.backends.cpu.get_cpu_capability()); print(torch.ops.mkldnn._is_mkldnn_bf16_supported())",
    ]);
    let mut lines = out.lines();
    let capability = lines.next().unwrap_or_default().to_ascii_lowercase();
    let mkldnn_bf16 = lines.next() == Some("True");
    println!("{}; libtorch: {capability}, oneDNN bf16 {mkldnn_bf16}", cpu.describe());
    assert_eq!(capability, cpu.aten_capability, "ATen's dispatch");
    if cpu.native_bf16 {
        assert!(mkldnn_bf16, "bf16 taken as native where libtorch's oneDNN has no bf16");
    }
}
