//! Training, evaluation and comparison tests: a short `agdo train` of a tiny OS-AGDO on a
//! small synthetic data set lowers its loss and writes checkpoints that `agdo ground` and
//! `agdo eval` load; a paused run resumed from its checkpoint ends with the same weights as an
//! uninterrupted one; `--recipe fixed` trains DefoSEM and the Meta-Net while `published`
//! leaves them alone, and `scratch` trains the backbones too on the many-shot split; an
//! ablation (`--without defosem,meta-net,oekfm`) trains and grounds without those parts;
//! `agdo eval` JSON agrees with the metrics computed directly;
//! `agdo compare` of the heuristic against the trained model writes its report; and three
//! training steps match the PyTorch reference trainer (`tools/reference/train_step.py`) on the
//! same tiny weights and batch: the same losses and the same updated trainable weights.
#![allow(clippy::unwrap_used)]

use crate::common::{agdo, python, repo, text};
use agdo_core::dataset::{Dataset, DatasetWriter};
use agdo_core::synth::{SynthConfig, write_dataset};
use agdo_core::vocab::AGDDO15_AFFORDANCES;
use agdo_core::{Frame, GroundingPlugin, Heatmap, PluginConfig, Precision, PrecisionChoice, metrics};
use agdo_plugins::learned::LearnedPlugin;
use agdo_plugins::models::weights::WeightFile;
use agdo_plugins::models::{Ablation, GroundingModel, ModelConfig, ModelKind};
use agdo_plugins::tch::{Device, Kind, Tensor};
use agdo_plugins::train::optim::{LEARNING_RATE, NesterovSgd, cosine_lr};
use agdo_plugins::train::{self, Batch, Init, Recipe, TrainOptions, checkpoint};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// Iterations of the shared short run, and its evaluation period.
const SHORT_ITERS: u64 = 24;
const SHORT_EVAL_EVERY: u64 = 12;

struct Fixture {
    _dir: tempfile::TempDir,
    root: PathBuf,
}

impl Fixture {
    fn data(&self) -> PathBuf {
        self.root.join("data")
    }
    fn run_dir(&self) -> PathBuf {
        self.root.join("run")
    }
    fn best(&self) -> PathBuf {
        self.run_dir().join(train::BEST_CHECKPOINT)
    }
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A small synthetic data set (3 categories, 2 test views each, 160x120) and one short
/// `agdo train` run of a tiny OS-AGDO on it, made once.
fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().to_owned();
        let config = SynthConfig {
            seed: 5,
            per_category: 2,
            width: 160,
            height: 120,
            categories: ["short_T-shirt", "towel", "pants"].iter().map(|c| (*c).to_owned()).collect(),
        };
        write_dataset(&root.join("data"), &config, |_| {}).unwrap();
        let f = Fixture { _dir: dir, root };
        let iters = SHORT_ITERS.to_string();
        let every = SHORT_EVAL_EVERY.to_string();
        let out = agdo(&[
            "train",
            "--plugin",
            "os-agdo",
            "--init",
            "random:tiny",
            "--data",
            s(&f.data()),
            "--out",
            s(&f.run_dir()),
            "--iters",
            &iters,
            "--eval-every",
            &every,
            "--seed",
            "3",
        ]);
        let (stdout, stderr) = text(&out);
        assert!(out.status.success(), "agdo train failed:\n{stdout}\n{stderr}");
        assert!(stdout.contains("best: KLD"), "{stdout}");
        f
    })
}

fn log_lines(run_dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run_dir.join(train::LOG_FILE))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// A tiny random OS-AGDO saved as `init.safetensors` in `dir`.
fn tiny_os_agdo_saved(dir: &Path, seed: i64) -> PathBuf {
    let names: Vec<String> = AGDDO15_AFFORDANCES.iter().map(|a| (*a).to_owned()).collect();
    let model = GroundingModel::random(&ModelConfig::tiny(ModelKind::OsAgdo), &names, Device::Cpu, seed).unwrap();
    let path = dir.join("init.safetensors");
    model.save(&path).unwrap();
    path
}

fn tensor_of(file: &WeightFile, name: &str) -> Tensor {
    file.tensor(name).unwrap().to_kind(Kind::Float)
}

fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).abs().max().double_value(&[])
}

#[test]
fn short_run_lowers_the_loss_and_its_checkpoint_grounds() {
    let f = fixture();
    let log = log_lines(&f.run_dir());
    // The starting weights, then iterations 12 and 24.
    let iters: Vec<u64> = log.iter().map(|l| l["iter"].as_u64().unwrap()).collect();
    assert_eq!(iters, vec![0, SHORT_EVAL_EVERY, SHORT_ITERS]);
    let first = log[1]["train_loss"].as_f64().unwrap();
    let second = log[2]["train_loss"].as_f64().unwrap();
    assert!(second < 0.7 * first, "mean BCE of iterations 13..24 ({second}) not well below 1..12 ({first})");
    let best_iter = log.iter().filter(|l| l["best"] == true).map(|l| l["iter"].as_u64().unwrap()).max().unwrap();
    assert!(best_iter > 0, "the starting weights never count as best");
    // Every iteration's loss, and the curve drawn from them.
    let csv = std::fs::read_to_string(f.run_dir().join(train::LOSS_FILE)).unwrap();
    let its: Vec<u64> = csv.lines().map(|l| l.split(',').next().unwrap().parse().unwrap()).collect();
    assert_eq!(its, (1..=SHORT_ITERS).collect::<Vec<_>>());
    let svg = std::fs::read_to_string(f.run_dir().join(train::LOSS_CURVE)).unwrap();
    let curve = svg.lines().find(|l| l.starts_with("<polyline")).unwrap();
    assert_eq!(curve.matches(',').count(), SHORT_ITERS as usize, "{curve}");
    assert!(svg.contains("24 of 24 iterations"), "{svg}");

    // The best checkpoint is a training checkpoint at the best iteration, and grounds.
    let state = checkpoint::read_state(&f.best()).unwrap().unwrap();
    assert_eq!((state.iter, state.total, state.recipe, state.seed), (best_iter, SHORT_ITERS, Recipe::Published, 3));
    let photo = Dataset::open(&f.data()).unwrap().test[0].image.clone();
    let raw = f.root.join("ground.npy");
    let out = agdo(&[
        "ground",
        "--plugin",
        "os-agdo",
        "--weights",
        s(&f.best()),
        "--image",
        s(&photo),
        "--prompt",
        "grasp_sleeve",
        "--raw-out",
        s(&raw),
    ]);
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "agdo ground failed:\n{stdout}\n{stderr}");
    let map = agdo_core::Heatmap::read_npy(&raw).unwrap();
    assert_eq!((map.width(), map.height()), (224, 224));

    // The CLI resumes the last checkpoint from its iteration.
    let resumed = f.root.join("resumed");
    let last = f.run_dir().join(train::LAST_CHECKPOINT);
    let out = agdo(&[
        "train",
        "--plugin",
        "os-agdo",
        "--resume",
        s(&last),
        "--iters",
        "28",
        "--data",
        s(&f.data()),
        "--out",
        s(&resumed),
        "--eval-every",
        "0",
    ]);
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "agdo train --resume failed:\n{stdout}\n{stderr}");
    assert!(stdout.contains(&format!("from iteration {SHORT_ITERS} of 28")), "{stdout}");
    assert!(stdout.contains("trained iterations 25..28 of 28"), "{stdout}");
    let state = checkpoint::read_state(&resumed.join(train::LAST_CHECKPOINT)).unwrap().unwrap();
    assert_eq!(state.iter, 28);
    // A conflicting recipe is refused with the reason.
    let out = agdo(&[
        "train",
        "--plugin",
        "os-agdo",
        "--resume",
        s(&last),
        "--iters",
        "28",
        "--recipe",
        "fixed",
        "--data",
        s(&f.data()),
        "--out",
        s(&resumed),
    ]);
    let (_, stderr) = text(&out);
    assert!(!out.status.success() && stderr.contains("recipe published"), "{stderr}");
}

fn options(f: &Fixture, kind: ModelKind, init: Init, out: PathBuf, iters: u64, recipe: Option<Recipe>) -> TrainOptions {
    let mut o = TrainOptions::new(kind, init, f.data(), out);
    o.iterations = Some(iters);
    o.eval_every = 0;
    o.eval_at_start = false;
    o.recipe = recipe;
    o.seed = Some(11);
    o
}

#[test]
fn resumed_run_matches_an_uninterrupted_one() {
    let f = fixture();
    let dir = tempfile::tempdir().unwrap();
    // One saved random model for both runs: the libtorch generator is shared by every test
    // thread, so two random initialisations need not match.
    let names: Vec<String> = AGDDO15_AFFORDANCES.iter().map(|a| (*a).to_owned()).collect();
    let init_path = dir.path().join("init.safetensors");
    GroundingModel::random(&ModelConfig::tiny(ModelKind::Ooal), &names, Device::Cpu, 17)
        .unwrap()
        .save(&init_path)
        .unwrap();
    let init = || Init::Weights(init_path.clone());
    let straight = train::train(&options(f, ModelKind::Ooal, init(), dir.path().join("a"), 12, None), |_| {}).unwrap();
    assert_eq!((straight.start, straight.losses.len()), (0, 12));

    let mut paused = options(f, ModelKind::Ooal, init(), dir.path().join("b"), 12, None);
    paused.stop_at = Some(6);
    let first_leg = train::train(&paused, |_| {}).unwrap();
    assert_eq!(first_leg.losses.len(), 6);
    let ckpt = dir.path().join("b").join(train::LAST_CHECKPOINT);
    assert_eq!(checkpoint::read_state(&ckpt).unwrap().unwrap().iter, 6);
    let mut resume = options(f, ModelKind::Ooal, Init::Resume(ckpt), dir.path().join("b"), 12, None);
    resume.seed = None;
    resume.iterations = None;
    let second_leg = train::train(&resume, |_| {}).unwrap();
    assert_eq!((second_leg.start, second_leg.total, second_leg.losses.len()), (6, 12, 6));
    for (i, (a, b)) in first_leg.losses.iter().chain(&second_leg.losses).zip(&straight.losses).enumerate() {
        assert!((a - b).abs() < 1e-5, "loss of iteration {} differs: {a} vs {b}", i + 1);
    }
    let a = WeightFile::open(&straight.last_checkpoint).unwrap();
    let b = WeightFile::open(&second_leg.last_checkpoint).unwrap();
    for name in ["embedder.fc1.weight", "prompt_learner.ctx", "seg_decoder.decoder.layers.1.linear2.weight"] {
        let d = max_diff(&tensor_of(&a, name), &tensor_of(&b, name));
        assert!(d < 1e-5, "{name} differs by {d} after resuming");
        let m = format!("{}{name}", checkpoint::MOMENTUM_PREFIX);
        assert!(max_diff(&tensor_of(&a, &m), &tensor_of(&b, &m)) < 1e-5, "{m} differs after resuming");
    }
}

#[test]
fn fixed_recipe_trains_defosem_and_meta_net_and_published_does_not() {
    let f = fixture();
    let dir = tempfile::tempdir().unwrap();
    let init_path = tiny_os_agdo_saved(dir.path(), 21);
    let before = WeightFile::open(&init_path).unwrap();
    let frozen_upstream =
        ["sem.channel_att.0.weight", "sem.spatial_att.0.weight", "prompt_learner.meta_net.linear1.weight"];
    let trained_always = ["embedder.fc1.weight", "prompt_learner.ctx", "merge_weight", "linear_cls.weight"];
    let never = ["dino_model.blocks.0.attn.qkv.weight", "aff_text_encoder.transformer.resblocks.0.mlp.c_fc.weight"];
    for recipe in [Recipe::Published, Recipe::Fixed] {
        let out = dir.path().join(recipe.name());
        let opts = options(f, ModelKind::OsAgdo, Init::Weights(init_path.clone()), out, 3, Some(recipe));
        let summary = train::train(&opts, |_| {}).unwrap();
        let after = WeightFile::open(&summary.last_checkpoint).unwrap();
        let moved = |name: &str| max_diff(&tensor_of(&before, name), &tensor_of(&after, name));
        for name in trained_always {
            assert!(moved(name) > 0.0, "{}: {name} did not train", recipe.name());
        }
        for name in never {
            assert_eq!(moved(name), 0.0, "{}: frozen {name} moved", recipe.name());
        }
        for name in frozen_upstream {
            match recipe {
                Recipe::Published => assert_eq!(moved(name), 0.0, "published: {name} moved"),
                Recipe::Fixed | Recipe::Scratch => {
                    assert!(moved(name) > 0.0, "{}: {name} did not train", recipe.name())
                }
            }
        }
    }
}

/// The scratch recipe (random weights): every variable trains, backbones included, on the
/// many-shot split; a data set without one is refused naming the split.
#[test]
fn the_scratch_recipe_trains_the_backbones_on_the_many_shot_split() {
    let f = fixture();
    let dir = tempfile::tempdir().unwrap();
    let init_path = tiny_os_agdo_saved(dir.path(), 23);
    let opts = options(
        f,
        ModelKind::OsAgdo,
        Init::Weights(init_path.clone()),
        dir.path().join("none"),
        2,
        Some(Recipe::Scratch),
    );
    let err = train::train(&opts, |_| {}).unwrap_err().to_string();
    assert!(err.contains("no many-shot") && err.contains("scratch"), "{err}");
    // A copy of the data set whose one-shot examples are also its many-shot split.
    let data = dir.path().join("data");
    let source = Dataset::open(&f.data()).unwrap();
    let writer = DatasetWriter::create(&data).unwrap();
    for e in &source.one_shot {
        let ex = e.load().unwrap();
        writer.write_one_shot(&ex.category, &ex.rgb, &ex.heatmaps).unwrap();
        writer.write_many_shot(&ex.category, "view_a", &ex.rgb, &ex.heatmaps).unwrap();
    }
    for t in &source.test {
        let gt = t.load().unwrap();
        let map = Heatmap::from_fn(gt.gt.width() as usize, gt.gt.height() as usize, |x, y| {
            f32::from(gt.gt.get_pixel(x as u32, y as u32)[0]) / 255.0
        });
        writer.write_test(&t.affordance, &t.category, &t.name, &gt.rgb, &map).unwrap();
    }
    assert_eq!(Dataset::open(&data).unwrap().many_shot.len(), source.one_shot.len());
    let mut opts = opts;
    opts.data = data;
    opts.out = dir.path().join("scratch");
    let mut examples = 0;
    let summary = train::train(&opts, |e| {
        if let train::TrainEvent::Started { examples: n, .. } = e {
            examples = n;
        }
    })
    .unwrap();
    assert_eq!(examples, source.one_shot.len());
    let before = WeightFile::open(&init_path).unwrap();
    let after = WeightFile::open(&summary.last_checkpoint).unwrap();
    let moved = |name: &str| max_diff(&tensor_of(&before, name), &tensor_of(&after, name));
    for name in [
        "dino_model.blocks.0.attn.qkv.weight",
        "aff_text_encoder.transformer.resblocks.0.mlp.c_fc.weight",
        "sem.channel_att.0.weight",
        "linear_cls.weight",
    ] {
        assert!(moved(name) > 0.0, "scratch: {name} did not train");
    }
}

/// The paper's ablation: OS-AGDO trained without DefoSEM, the Meta-Net and OEKFM stores none
/// of their tensors, says so in its metadata and grounds without them wherever it is loaded: the
/// dense features are the merge's as they are, the prompts no longer depend on the image, the
/// maps are the raw ones. A resumed run keeps what its checkpoint left out, and OOAL, which has
/// none of these parts, refuses to leave them out.
#[test]
fn an_ablation_trains_without_its_parts_and_loads_without_them() {
    let f = fixture();
    let dir = tempfile::tempdir().unwrap();
    let init_path = tiny_os_agdo_saved(dir.path(), 29);
    let without: Ablation = "defosem,meta-net,oekfm".parse().unwrap();
    let mut opts = options(
        f,
        ModelKind::OsAgdo,
        Init::Weights(init_path.clone()),
        dir.path().join("ablation"),
        3,
        Some(Recipe::Fixed),
    );
    opts.without = Some(without);
    opts.stop_at = Some(2);
    let summary = train::train(&opts, |_| {}).unwrap();
    let file = WeightFile::open(&summary.last_checkpoint).unwrap();
    assert_eq!(file.metadata().get("without").map(String::as_str), Some("defosem,meta-net,oekfm"));
    let stored = file.shapes();
    assert!(
        !stored.keys().any(|k| k.contains("sem.") || k.contains("meta_net")),
        "an ablation stores no DefoSEM or Meta-Net tensors (nor their momentum)"
    );
    let before = WeightFile::open(&init_path).unwrap();
    let moved = max_diff(&tensor_of(&before, "prompt_learner.ctx"), &tensor_of(&file, "prompt_learner.ctx"));
    assert!(moved > 0.0, "the ablation did not train");

    // Loaded back as a checkpoint, its network matches the full model with those parts skipped.
    let ablated = GroundingModel::load(&summary.last_checkpoint, Device::Cpu, Precision::Fp32).unwrap();
    assert_eq!(ablated.config().without, without);
    assert_eq!(ablated.kind(), ModelKind::OsAgdo);
    let no_grad = agdo_plugins::tch::no_grad_guard();
    let images = Tensor::randn([2, 3, 224, 224], (Kind::Float, Device::Cpu));
    let net = ablated.network();
    assert!(net.sem.is_none());
    let visual = net.visual(&images, None).unwrap();
    let (merged, _) = net.merge.forward(&net.dino.last_blocks(&images, net.config.merge_layers).unwrap()).unwrap();
    assert_eq!(max_diff(&visual.dense, &merged), 0.0, "without DefoSEM the dense features are the merge's");
    let prompts = net.text(&[0, 4], &visual).unwrap();
    assert!(max_diff(&prompts.get(0), &prompts.get(1)) < 1e-6, "without the Meta-Net the prompts ignore the image");
    let full = GroundingModel::load(&init_path, Device::Cpu, Precision::Fp32).unwrap();
    let full_visual = full.network().visual(&images, None).unwrap();
    let full_text = full.network().text(&[0, 4], &full_visual).unwrap();
    assert!(max_diff(&full_text.get(0), &full_text.get(1)) > 1e-4, "the full model's prompts follow the image");
    // Leaving parts out of full weights at load time gives the same network.
    let from_full = GroundingModel::load_without(&init_path, Device::Cpu, Precision::Fp32, without).unwrap();
    assert!(from_full.network().sem.is_none() && from_full.config().without == without);

    let plugin = LearnedPlugin::from_config(
        ModelKind::OsAgdo,
        &PluginConfig { weights: Some(summary.last_checkpoint.clone()), ..Default::default() },
    )
    .unwrap();
    assert!(!plugin.uses_oekfm(), "an ablation without OEKFM never refines");
    let sample = Dataset::open(&f.data()).unwrap().test[0].load().unwrap();
    let staged = plugin
        .ground_stages(&Frame::rgb_only(1, sample.rgb.clone()), &[agdo_core::Affordance::new("grasp_sleeve").unwrap()])
        .unwrap();
    assert!(staged[0].refined.is_none());
    drop(no_grad);

    // A resumed run keeps what was left out.
    let mut resume = options(f, ModelKind::OsAgdo, Init::Resume(summary.last_checkpoint.clone()), opts.out, 3, None);
    resume.seed = None;
    resume.without = Some(Ablation::default());
    let err = train::train(&resume, |_| {}).unwrap_err().to_string();
    assert!(err.contains("left out: defosem,meta-net,oekfm") && err.contains("asked for nothing"), "{err}");
    resume.without = None;
    let resumed = train::train(&resume, |_| {}).unwrap();
    assert_eq!((resumed.start, resumed.losses.len()), (2, 1));

    let out = agdo(&[
        "train",
        "--plugin",
        "ooal",
        "--init",
        "random:tiny",
        "--without",
        "oekfm",
        "--data",
        s(&f.data()),
        "--out",
        s(&dir.path().join("ooal")),
        "--iters",
        "1",
    ]);
    let (_, stderr) = text(&out);
    assert!(!out.status.success() && stderr.contains("OOAL has no oekfm to leave out"), "{stderr}");
    let out = agdo(&["train", "--plugin", "os-agdo", "--init", "random:tiny", "--without", "defosem,sem"]);
    let (_, stderr) = text(&out);
    assert!(!out.status.success() && stderr.contains("unknown part `sem`"), "{stderr}");
}

/// `agdo grid` scores every plugin it is given on the same images, as `agdo eval` would, and
/// draws a row per picked frame: photo, ground truth, then one panel per plugin.
#[test]
fn grid_scores_each_plugin_and_draws_a_row_per_stage() {
    let f = fixture();
    let out_dir = f.root.join("grid");
    let trained = format!("trained=os-agdo:{}", s(&f.best()));
    let data = f.data();
    let args = ["grid", "--plugin", "heuristic:", "--plugin", &trained, "--data", s(&data), "--out", s(&out_dir)];
    let out = agdo(&[&args[..], &["--stages", "2", "--precision", "fp32"]].concat());
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "agdo grid failed:\n{stdout}\n{stderr}");
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out_dir.join("metrics.json")).unwrap()).unwrap();
    let labels: Vec<&str> = json["plugins"].as_array().unwrap().iter().map(|p| p["label"].as_str().unwrap()).collect();
    assert_eq!(labels, ["heuristic", "trained"]);
    let dataset = Dataset::open(&f.data()).unwrap();
    let cfg = PluginConfig { weights: Some(f.best()), precision: PrecisionChoice::Fp32, ..Default::default() };
    let plugin = LearnedPlugin::from_config(ModelKind::OsAgdo, &cfg).unwrap();
    let direct = agdo_core::eval::evaluate_plugin(&plugin, &dataset, |_| {}).unwrap();
    let grid_kld = json["plugins"][1]["report"]["mean"]["kld"].as_f64().unwrap();
    assert!((grid_kld - direct.mean.kld).abs() < 1e-9, "grid {grid_kld}, direct {}", direct.mean.kld);
    let md = std::fs::read_to_string(out_dir.join("metrics.md")).unwrap();
    assert!(md.contains("| trained |") && md.contains("| towel |"), "{md}");
    // Three categories of two test views each: two stages each, photo + truth + 2 plugins.
    let rows = json["grid_rows"].as_array().unwrap();
    assert_eq!(rows.len(), 6, "{rows:?}");
    let grid = image::open(out_dir.join("grid.jpg")).unwrap();
    let panel = image::open(&dataset.test[0].image).unwrap();
    // Panels are shrunk to 200 pixels on their longest side, never enlarged.
    let side = |w: u32, h: u32| w.min((f64::from(w) * 200.0 / f64::from(w.max(h))).round() as u32);
    assert_eq!(grid.width(), 4 * side(panel.width(), panel.height()) + 3 * 4);
    assert!(
        std::fs::read_to_string(out_dir.join("grid.html"))
            .unwrap()
            .contains("photo | ground truth | heuristic | trained")
    );
    let out = agdo(&["grid", "--plugin", "=heuristic:", "--data", s(&f.data()), "--out", s(&out_dir)]);
    let (_, stderr) = text(&out);
    assert!(!out.status.success() && stderr.contains("empty label"), "{stderr}");
}

#[test]
fn eval_json_matches_metrics_computed_directly() {
    let f = fixture();
    let out_dir = f.root.join("eval");
    // In fp32, the precision training scores its checkpoints in.
    let out = agdo(&[
        "eval",
        "--plugin",
        "os-agdo",
        "--weights",
        s(&f.best()),
        "--data",
        s(&f.data()),
        "--out",
        s(&out_dir),
        "--precision",
        "fp32",
    ]);
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "agdo eval failed:\n{stdout}\n{stderr}");
    assert!(stdout.contains("-- per affordance") && stdout.contains("-- per object"), "{stdout}");
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out_dir.join("eval.json")).unwrap()).unwrap();

    let dataset = Dataset::open(&f.data()).unwrap();
    let cfg = PluginConfig { weights: Some(f.best()), precision: PrecisionChoice::Fp32, ..Default::default() };
    let plugin = LearnedPlugin::from_config(ModelKind::OsAgdo, &cfg).unwrap();
    let samples = report["samples"].as_array().unwrap();
    assert_eq!(samples.len(), dataset.test.len());
    let mut klds = Vec::new();
    for (i, entry) in dataset.test.iter().enumerate() {
        let sample = entry.load().unwrap();
        let map = plugin
            .ground(&Frame::rgb_only(i as u64, sample.rgb.clone()), std::slice::from_ref(&entry.affordance))
            .unwrap();
        let want = metrics::evaluate(&map[0].heatmap, &sample.gt).unwrap();
        let got = samples
            .iter()
            .find(|s| s["image"].as_str() == entry.image.to_str() && s["affordance"] == entry.affordance.as_str())
            .unwrap_or_else(|| panic!("{} missing from eval.json", entry.image.display()));
        for (key, v) in [("kld", want.kld), ("sim", want.sim), ("nss", want.nss)] {
            let g = got[key].as_f64().unwrap();
            assert!((g - v).abs() < 1e-9, "{} {key}: eval.json {g}, direct {v}", entry.image.display());
        }
        klds.push(want.kld);
    }
    let mean = klds.iter().sum::<f64>() / klds.len() as f64;
    assert!((report["mean"]["kld"].as_f64().unwrap() - mean).abs() < 1e-9);
    let per_object_total: u64 =
        report["per_object"].as_object().unwrap().values().map(|g| g["count"].as_u64().unwrap()).sum();
    assert_eq!(per_object_total as usize, klds.len());
    // The training log scored the same checkpoint the same way.
    let best_kld = checkpoint::read_state(&f.best()).unwrap().unwrap().best.unwrap().0;
    assert!((best_kld - mean).abs() < 1e-9, "training recorded {best_kld}, eval {mean}");
    for sub in ["best", "worst"] {
        let n = std::fs::read_dir(out_dir.join(sub)).unwrap().count();
        assert_eq!(n, 4, "{sub} overlays");
    }
}

#[test]
fn compare_writes_a_self_contained_report() {
    let f = fixture();
    let out_dir = f.root.join("compare");
    let b = format!("os-agdo:{}", s(&f.best()));
    let out = agdo(&[
        "compare",
        "--a",
        "heuristic:",
        "--b",
        &b,
        "--data",
        s(&f.data()),
        "--out",
        s(&out_dir),
        "--precision",
        "fp32",
    ]);
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "agdo compare failed:\n{stdout}\n{stderr}");
    let dataset = Dataset::open(&f.data()).unwrap();
    let pairs = std::fs::read_dir(out_dir.join("pairs")).unwrap().count();
    assert_eq!(pairs, dataset.test.len());
    let md = std::fs::read_to_string(out_dir.join("report.md")).unwrap();
    let html = std::fs::read_to_string(out_dir.join("report.html")).unwrap();
    for category in ["short_T-shirt", "towel", "pants"] {
        assert!(md.contains(&format!("| {category} |")), "report.md lacks the {category} row");
        assert!(html.contains(&format!("<td>{category}</td>")), "report.html lacks the {category} row");
    }
    assert!(md.contains("ΔKLD") && md.contains("## Per object category"));
    assert_eq!(html.matches("src=\"data:image/jpeg;base64,").count(), dataset.test.len());
    assert!(!html.contains("src=\"pairs/") && !html.contains("src=\"http"), "report.html must be self-contained");
    // B's side equals a plain `agdo eval` of the same checkpoint; the delta row is B - A.
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out_dir.join("compare.json")).unwrap()).unwrap();
    let (ka, kb) =
        (json["a"]["report"]["mean"]["kld"].as_f64().unwrap(), json["b"]["report"]["mean"]["kld"].as_f64().unwrap());
    let best_kld = checkpoint::read_state(&f.best()).unwrap().unwrap().best.unwrap().0;
    assert!((kb - best_kld).abs() < 1e-9, "compare B {kb} vs training eval {best_kld}");
    assert_eq!(json["a"]["report"]["plugin"], "heuristic");
    assert!(md.contains(&format!("{:+.4}", kb - ka)), "report.md lacks the KLD delta {:+.4}", kb - ka);
}

#[test]
fn three_training_steps_match_the_pytorch_reference_trainer() {
    let dir = tempfile::tempdir().unwrap();
    let out = std::process::Command::new(python())
        .args(["tools/reference/train_step.py", "make", s(dir.path()), "--steps", "3"])
        .current_dir(repo(""))
        .output()
        .unwrap();
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "reference trainer failed:\n{stdout}\n{stderr}");
    print!("{stdout}");
    let expected = WeightFile::open(&dir.path().join("expected.safetensors")).unwrap();
    let steps: u64 = expected.metadata()["steps"].parse().unwrap();
    let recipes: Vec<String> = serde_json::from_str(&expected.metadata()["recipes"]).unwrap();
    let flat = tensor_of(&expected, "keypoints");
    let n = flat.numel();
    let mut values = vec![0f32; n];
    flat.copy_data(&mut values, n);
    let batch = Batch {
        image: tensor_of(&expected, "image"),
        labels: tensor_of(&expected, "labels"),
        keypoints: values.chunks(2).map(|c| [c[0], c[1]]).collect(),
    };
    for name in &recipes {
        let recipe: Recipe = name.parse().unwrap();
        let model =
            GroundingModel::load(&dir.path().join("os-agdo.safetensors"), Device::Cpu, Precision::Fp32).unwrap();
        let params = train::trainable_params(&model, recipe).unwrap();
        let before: Vec<Tensor> = params.iter().map(|(_, t)| t.detach().copy()).collect();
        let mut opt = NesterovSgd::default();
        let want = tensor_of(&expected, &format!("{name}.loss"));
        let mut worst_loss = 0.0f64;
        for iter in 1..=steps {
            let lr = cosine_lr(LEARNING_RATE, iter, steps);
            let loss = train::train_step(&model, &mut opt, &params, &batch, recipe, lr).unwrap();
            let reference = want.double_value(&[iter as i64 - 1]);
            let rel = (loss - reference).abs() / reference.abs();
            assert!(rel < 1e-5, "{name} step {iter}: loss {loss} vs reference {reference} (relative {rel:e})");
            worst_loss = worst_loss.max(rel);
        }
        // The reference also lists the stored-but-unused decoder `self_attn` / `norm1`: they
        // get no gradient there, so they must have come through the steps unchanged.
        let prefix = format!("{name}.");
        let initial = WeightFile::open(&dir.path().join("os-agdo.safetensors")).unwrap();
        let ours: std::collections::BTreeMap<&str, (&Tensor, &Tensor)> =
            params.iter().zip(&before).map(|((n, t), b)| (n.as_str(), (t, b))).collect();
        let (mut worst, mut moved, mut compared) = (0.0f64, 0.0f64, 0);
        for key in expected.shapes().keys().filter(|k| k.starts_with(&prefix) && !k.ends_with(".loss")) {
            let var = &key[prefix.len()..];
            let reference = tensor_of(&expected, key);
            match ours.get(var) {
                Some((t, start)) => {
                    let d = max_diff(&t.detach(), &reference);
                    assert!(d < 1e-5, "{name}: {var} differs from the reference by {d:e} after {steps} steps");
                    worst = worst.max(d);
                    moved = moved.max(max_diff(&t.detach(), start));
                    compared += 1;
                }
                None => {
                    assert!(
                        var.contains(".self_attn.") || var.contains(".norm1."),
                        "{name}: {var} does not train here"
                    );
                    assert_eq!(max_diff(&reference, &tensor_of(&initial, var)), 0.0, "{name}: unused {var} moved");
                }
            }
        }
        assert_eq!(compared, params.len(), "{name}: every trainable tensor here is in the reference");
        assert!(moved > 1e-3, "{name}: the weights barely moved ({moved:e}), the check proves little");
        println!(
            "train-step parity {name}: {steps} steps, loss max relative diff {worst_loss:.2e}, \
             {} trainable tensors max abs diff {worst:.2e} (largest update {moved:.2e})",
            params.len()
        );
    }
}
