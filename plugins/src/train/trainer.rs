//! The training loop of the one-shot recipe (see the module above): one augmented one-shot
//! example per iteration, BCE on all K maps, a Nesterov SGD step at the cosine learning rate
//! ([`train_step`], also what the train-step parity test against the PyTorch reference
//! trainer of `tools/reference/train_step.py` runs),
//! and at every evaluation point a checkpoint (`last.safetensors`) that is loaded back through
//! the grounding plugin and scored on the test split, the best by KLD copied to
//! `best.safetensors`. Every evaluation is appended to `train_log.jsonl` and written in full to
//! `eval/iter_<n>.json`.

use super::augment::{CropFlip, PreparedExample, example_for_iteration};
use super::checkpoint::{self, TrainState};
use super::optim::{LEARNING_RATE, NesterovSgd, cosine_lr};
use super::{
    BEST_CHECKPOINT, DEFAULT_ITERATIONS, EvalPoint, Init, LAST_CHECKPOINT, LOG_FILE, LOSS_CURVE, LOSS_FILE, Recipe,
    TrainError, TrainEvent, TrainOptions, TrainSummary,
};
use crate::learned::LearnedPlugin;
use crate::models::{Ablation, GroundingModel, OekfmInput, oekfm};
use agdo_core::dataset::{CHANNELS, Dataset};
use agdo_core::eval::{self, EvalReport};
use agdo_core::vocab::AGDDO15_AFFORDANCES;
use agdo_core::{PluginConfig, Precision, PrecisionChoice};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use tch::{Device, Reduction, Tensor};

fn io_err(path: &Path, e: impl ToString) -> TrainError {
    TrainError::Io { path: path.to_owned(), reason: e.to_string() }
}

fn device_name(device: Device) -> String {
    match device {
        Device::Cuda(i) => format!("cuda:{i}"),
        _ => "cpu".to_owned(),
    }
}

/// The starting model, the run state and the momentum buffers.
fn start(opts: &TrainOptions) -> Result<(GroundingModel, TrainState, BTreeMap<String, Tensor>), TrainError> {
    let fresh = |iterations: Option<u64>| -> Result<TrainState, TrainError> {
        let total = iterations.unwrap_or(DEFAULT_ITERATIONS);
        if total == 0 {
            return Err(TrainError::Options("--iters must be at least 1".into()));
        }
        Ok(TrainState {
            iter: 0,
            total,
            recipe: opts.recipe.unwrap_or_default(),
            seed: opts.seed.unwrap_or(0),
            best: None,
        })
    };
    let without = opts.without.unwrap_or_default();
    let (model, state, momentum) = match &opts.init {
        Init::Weights(path) => (
            GroundingModel::load_without(path, opts.device, Precision::Fp32, without)?,
            fresh(opts.iterations)?,
            BTreeMap::new(),
        ),
        Init::Random(cfg) => {
            let state = fresh(opts.iterations)?;
            let names: Vec<String> = AGDDO15_AFFORDANCES.iter().map(|s| (*s).to_owned()).collect();
            let cfg = crate::models::ModelConfig { kind: opts.kind, without, ..cfg.clone() };
            (GroundingModel::random(&cfg, &names, opts.device, state.seed as i64)?, state, BTreeMap::new())
        }
        Init::Resume(path) => {
            let loaded = checkpoint::load(path, opts.device)?;
            let mut state = loaded.state;
            let conflict = |what: &str, ours: String, theirs: String| {
                TrainError::Options(format!(
                    "{} was trained with {what} {theirs}; a resumed run keeps it (asked for {ours})",
                    path.display()
                ))
            };
            if let Some(r) = opts.recipe.filter(|r| *r != state.recipe) {
                return Err(conflict("recipe", r.name().into(), state.recipe.name().into()));
            }
            if let Some(s) = opts.seed.filter(|s| *s != state.seed) {
                return Err(conflict("seed", s.to_string(), state.seed.to_string()));
            }
            let kept = loaded.model.config().without;
            if let Some(w) = opts.without.filter(|w| *w != kept) {
                let list = |a: Ablation| if a.is_full() { "nothing".to_owned() } else { a.to_list() };
                return Err(conflict("these parts left out:", list(w), list(kept)));
            }
            if let Some(total) = opts.iterations
                && total != state.total
            {
                tracing::warn!(
                    was = state.total,
                    now = total,
                    "resumed run changes its length: the cosine schedule moves"
                );
                state.total = total;
            }
            if state.iter >= state.total {
                return Err(TrainError::Options(format!(
                    "{} is at iteration {} of {}: nothing left to train (pass a larger --iters)",
                    path.display(),
                    state.iter,
                    state.total
                )));
            }
            (loaded.model, state, loaded.momentum)
        }
    };
    if model.kind() != opts.kind {
        return Err(TrainError::Options(format!(
            "the starting weights are a `{}` model, not `{}`",
            model.kind().name(),
            opts.kind.name()
        )));
    }
    if model.affordances().len() != CHANNELS {
        return Err(TrainError::Options(format!(
            "the model has {} affordance channels; AGDDO15 training data has {CHANNELS}",
            model.affordances().len()
        )));
    }
    Ok((model, state, momentum))
}

/// One training input: a normalised image (1, 3, 224, 224), its label maps (1, K, 224, 224)
/// in [0, 1], and OEKFM's keypoints (OS-AGDO).
#[derive(Debug)]
pub struct Batch {
    pub image: Tensor,
    pub labels: Tensor,
    pub keypoints: Vec<[f32; 2]>,
}

/// The batch of one augmented example: its crop and flip, ORB on the picture `oekfm_input`
/// names (OS-AGDO only).
fn batch_of(
    model: &GroundingModel,
    example: &PreparedExample,
    cf: CropFlip,
    opts: &TrainOptions,
) -> Result<Batch, TrainError> {
    let aug = example.augment(cf)?;
    let keypoints = match (model.config().uses_oekfm(), opts.oekfm_input) {
        (false, _) => Vec::new(),
        (true, OekfmInput::Photo) => oekfm::orb_keypoints(&aug.rgb, &opts.orb)?,
        (true, OekfmInput::Released) => oekfm::orb_keypoints(&oekfm::released_image(&aug.image)?, &opts.orb)?,
    };
    Ok(Batch { image: aug.image, labels: aug.labels, keypoints })
}

/// BCE between all K maps (after OEKFM for OS-AGDO) and the labels; DefoSEM is fed the labels
/// when the recipe says so.
pub fn batch_loss(model: &GroundingModel, batch: &Batch, recipe: Recipe) -> Result<Tensor, TrainError> {
    let channels: Vec<i64> = (0..model.config().n_affordances).collect();
    let label = recipe.feeds_ground_truth().then_some(&batch.labels);
    let heat = model.network().forward(&batch.image, &channels, label)?;
    let pred = if model.config().uses_oekfm() { oekfm::refine(&heat, &batch.keypoints)? } else { heat };
    Ok(pred.f_binary_cross_entropy(&batch.labels, None::<Tensor>, Reduction::Mean)?)
}

/// One training step at learning rate `lr`: the loss of `batch`, its gradients for `params`
/// (the trainable variables), one optimizer update. Returns the loss before the update.
pub fn train_step(
    model: &GroundingModel,
    opt: &mut NesterovSgd,
    params: &[(String, Tensor)],
    batch: &Batch,
    recipe: Recipe,
    lr: f64,
) -> Result<f64, TrainError> {
    let loss = batch_loss(model, batch, recipe)?;
    NesterovSgd::zero_grad(params)?;
    loss.f_backward()?;
    opt.step(params, lr)?;
    Ok(loss.f_double_value(&[])?)
}

/// The variables that train under `recipe`, sorted by name, with gradients switched on for
/// them and off for every other.
pub fn trainable_params(model: &GroundingModel, recipe: Recipe) -> Result<Vec<(String, Tensor)>, TrainError> {
    let prefixes = recipe.trainable_prefixes();
    model.set_trainable(&prefixes)?;
    Ok(model.variables_with_prefix(&prefixes).into_iter().filter(|(_, t)| t.requires_grad()).collect())
}

/// Load a checkpoint through the plugin, as `agdo ground` would, and score the test split.
fn evaluate(path: &Path, dataset: &Dataset, opts: &TrainOptions) -> Result<EvalReport, TrainError> {
    // Scored in the precision it trains in, so that `agdo eval --precision fp32` repeats it.
    let mut cfg = PluginConfig {
        weights: Some(path.to_owned()),
        device: Some(device_name(opts.device)),
        precision: PrecisionChoice::Fp32,
        ..Default::default()
    };
    cfg.options.insert("orb_features".into(), opts.orb.features.to_string());
    cfg.options.insert("oekfm_input".into(), opts.oekfm_input.name().to_owned());
    let plugin = LearnedPlugin::from_config(opts.kind, &cfg)?;
    Ok(eval::evaluate_plugin(&plugin, dataset, |_| {})?)
}

struct Run<'a> {
    opts: &'a TrainOptions,
    dataset: Dataset,
    log: std::fs::File,
    losses: std::fs::File,
    last: PathBuf,
    best_path: PathBuf,
    best_written: bool,
}

impl Run<'_> {
    /// Save, evaluate, keep the best; returns the evaluation point.
    fn checkpoint_and_evaluate(
        &mut self,
        model: &GroundingModel,
        state: &mut TrainState,
        opt: &NesterovSgd,
        train_loss: Option<f64>,
        on_event: &mut dyn FnMut(TrainEvent<'_>),
    ) -> Result<EvalPoint, TrainError> {
        checkpoint::save(model, state, &opt.buffers, &self.last)?;
        on_event(TrainEvent::Evaluating { iter: state.iter, images: self.dataset.test.len() });
        let report = evaluate(&self.last, &self.dataset, self.opts)?;
        let improved = state.iter > 0 && state.best.is_none_or(|(kld, _)| report.mean.kld < kld);
        if improved {
            state.best = Some((report.mean.kld, state.iter));
            checkpoint::save(model, state, &opt.buffers, &self.last)?;
            // Copied beside and renamed into place: a weight file may be memory-mapped by a
            // process grounding with it, and must never be rewritten in place.
            let partial = self.best_path.with_extension("safetensors.partial");
            std::fs::copy(&self.last, &partial).map_err(|e| io_err(&partial, e))?;
            std::fs::rename(&partial, &self.best_path).map_err(|e| io_err(&self.best_path, e))?;
            self.best_written = true;
        }
        on_event(TrainEvent::Evaluated { iter: state.iter, report: &report, best: improved });
        let point = EvalPoint {
            iter: state.iter,
            lr: cosine_lr(LEARNING_RATE, state.iter.max(1), state.total),
            train_loss,
            mean: report.mean,
            best: improved,
        };
        let line = serde_json::to_string(&point).map_err(|e| io_err(&self.opts.out.join(LOG_FILE), e))?;
        writeln!(self.log, "{line}").map_err(|e| io_err(&self.opts.out.join(LOG_FILE), e))?;
        let eval_dir = self.opts.out.join("eval");
        std::fs::create_dir_all(&eval_dir).map_err(|e| io_err(&eval_dir, e))?;
        let full = eval_dir.join(format!("iter_{:06}.json", state.iter));
        let text = serde_json::to_string_pretty(&report).map_err(|e| io_err(&full, e))?;
        std::fs::write(&full, text).map_err(|e| io_err(&full, e))?;
        self.draw_loss_curve(state)?;
        Ok(point)
    }

    /// Redraw `loss.svg` from `loss.csv`: every iteration's loss, and its running mean over a
    /// tenth of the iterations so far (the last value of an iteration run twice counts).
    fn draw_loss_curve(&self, state: &TrainState) -> Result<(), TrainError> {
        let csv = self.opts.out.join(LOSS_FILE);
        let text = std::fs::read_to_string(&csv).map_err(|e| io_err(&csv, e))?;
        let mut by_iter: BTreeMap<u64, f64> = BTreeMap::new();
        for line in text.lines() {
            if let Some((i, l)) = line.split_once(',')
                && let (Ok(i), Ok(l)) = (i.parse::<u64>(), l.parse::<f64>())
            {
                by_iter.insert(i, l);
            }
        }
        let points: Vec<(f64, f64)> = by_iter.into_iter().map(|(i, l)| (i as f64, l)).collect();
        let window = (points.len() / 10).max(1);
        let mean: Vec<(f64, f64)> = points
            .windows(window)
            .map(|w| (w[w.len() - 1].0, w.iter().map(|p| p.1).sum::<f64>() / w.len() as f64))
            .collect();
        let mean_name = format!("mean of {window}");
        let title = format!(
            "{} training loss, {} recipe, {} of {} iterations",
            self.opts.kind.name(),
            state.recipe.name(),
            state.iter,
            state.total
        );
        let svg = agdo_core::plot::line_chart_svg(
            &title,
            "iteration",
            "BCE loss",
            &[
                agdo_core::plot::Series { name: "each iteration", colour: "#9bb", points: &points },
                agdo_core::plot::Series { name: &mean_name, colour: "#036", points: &mean },
            ],
            true,
        );
        let path = self.opts.out.join(LOSS_CURVE);
        std::fs::write(&path, svg).map_err(|e| io_err(&path, e))
    }
}

/// Train as `opts` says, reporting progress through `on_event`.
#[tracing::instrument(skip_all, fields(model = opts.kind.name(), out = %opts.out.display()))]
pub fn train(opts: &TrainOptions, mut on_event: impl FnMut(TrainEvent<'_>)) -> Result<TrainSummary, TrainError> {
    std::fs::create_dir_all(&opts.out).map_err(|e| io_err(&opts.out, e))?;
    let dataset = Dataset::open(&opts.data)?;
    let (model, mut state, momentum) = start(opts)?;
    let (entries, split) = if state.recipe.many_shot() {
        (&dataset.many_shot, "many-shot (many-shot-seen/, e.g. from `agdo synth --world`)")
    } else {
        (&dataset.one_shot, "one-shot (one-shot-seen/)")
    };
    if entries.is_empty() {
        return Err(TrainError::Options(format!(
            "{}: no {split} training examples for the {} recipe",
            opts.data.display(),
            state.recipe.name()
        )));
    }
    let params = trainable_params(&model, state.recipe)?;
    let parameters: i64 = params.iter().map(|(_, t)| t.numel() as i64).sum();
    let examples = entries
        .iter()
        .map(|entry| {
            let ex = entry.load()?;
            Ok(PreparedExample::new(ex.category.as_str(), &ex.rgb, &ex.heatmaps, opts.device)?)
        })
        .collect::<Result<Vec<_>, TrainError>>()?;
    let mut opt = NesterovSgd { buffers: momentum, ..NesterovSgd::default() };
    let log_path = opts.out.join(LOG_FILE);
    let log =
        std::fs::OpenOptions::new().create(true).append(true).open(&log_path).map_err(|e| io_err(&log_path, e))?;
    let loss_path = opts.out.join(LOSS_FILE);
    let losses =
        std::fs::OpenOptions::new().create(true).append(true).open(&loss_path).map_err(|e| io_err(&loss_path, e))?;
    let mut run = Run {
        opts,
        dataset,
        log,
        losses,
        last: opts.out.join(LAST_CHECKPOINT),
        best_path: opts.out.join(BEST_CHECKPOINT),
        best_written: false,
    };
    let start_iter = state.iter;
    on_event(TrainEvent::Started {
        start: start_iter,
        total: state.total,
        trainable: params.len(),
        parameters,
        examples: examples.len(),
    });
    tracing::info!(start = start_iter, total = state.total, trainable = params.len(), parameters, "training");

    let mut evaluations = Vec::new();
    if start_iter == 0 && opts.eval_at_start {
        evaluations.push(run.checkpoint_and_evaluate(&model, &mut state, &opt, None, &mut on_event)?);
    }
    let mut losses = Vec::new();
    let mut since_eval = Vec::new();
    let end = opts.stop_at.map_or(state.total, |s| s.clamp(start_iter, state.total));
    for iter in start_iter + 1..=end {
        let lr = cosine_lr(LEARNING_RATE, iter, state.total);
        let example = &examples[example_for_iteration(state.seed, iter, examples.len())];
        let batch = batch_of(&model, example, CropFlip::for_iteration(state.seed, iter), opts)?;
        let value = train_step(&model, &mut opt, &params, &batch, state.recipe, lr)?;
        if !value.is_finite() {
            return Err(TrainError::NonFiniteLoss { iter, loss: value });
        }
        state.iter = iter;
        writeln!(run.losses, "{iter},{value}").map_err(|e| io_err(&loss_path, e))?;
        losses.push(value);
        since_eval.push(value);
        on_event(TrainEvent::Step { iter, total: state.total, loss: value, lr });
        let due = opts.eval_every > 0 && iter % opts.eval_every == 0;
        if due || iter == end {
            let mean = since_eval.iter().sum::<f64>() / since_eval.len().max(1) as f64;
            since_eval.clear();
            evaluations.push(run.checkpoint_and_evaluate(&model, &mut state, &opt, Some(mean), &mut on_event)?);
        }
    }
    let best_checkpoint = (run.best_written || run.best_path.is_file()).then(|| run.best_path.clone());
    Ok(TrainSummary {
        run_dir: opts.out.clone(),
        start: start_iter,
        total: state.total,
        losses,
        evaluations,
        best: state.best,
        last_checkpoint: run.last,
        best_checkpoint,
    })
}
