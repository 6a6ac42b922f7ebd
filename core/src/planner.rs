//! The planner: walks a strategy's plans in preference order and each plan's steps in
//! dependency order, asks the grounding plugin where each step's prompt applies, decides
//! (proceed, retry on a new frame, skip an optional step, or leave the plan for the next
//! one), hands proceeding steps to a [`StepExecutor`], and records every decision.

use crate::record::{RecordError, RunRecorder};
use crate::strategy::{Action, Plan, Step, Strategy, StrategyError, arms_name};
use crate::{Expectation, Frame, Grounding, GroundingError, GroundingPlugin, HeatmapSummary, StepId};
use serde::Serialize;
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

/// What the planner asks of the next frame. A step is grounded only on a frame taken after
/// the previous step's last motion ended (`not_before_ms`, Unix milliseconds of the planner's
/// clock, which the camera's is kept in sync with) and, where the source can tell, with the
/// scene at rest: the cloth settled and the arms still. On a real cell that is a camera frame
/// stamped after the motion ended plus a short dwell for the cloth; the simulated cell also
/// says whether its cloth has settled. A source that cannot give such a frame within
/// `timeout` fails with an error that says what it had.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FrameRequest {
    pub not_before_ms: Option<u64>,
    pub timeout: Option<std::time::Duration>,
}

/// When and in what state a frame was taken, where its source knows.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct Capture {
    /// Capture time, Unix milliseconds.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stamp_ms: Option<u64>,
    /// The cloth's fastest vertex was below the settling speed (simulated cells).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub settled: Option<bool>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub arms_still: Option<bool>,
    /// How long the source waited for a frame that met the request (ms).
    pub waited_ms: f64,
}

/// A source of frames; the planner takes a new one for every grounding.
pub trait FrameSource {
    fn next_frame(&mut self, request: &FrameRequest) -> Result<Frame, FrameError>;
    /// When and in what state the last frame was taken, if the source knows.
    fn last_capture(&self) -> Option<Capture> {
        None
    }
}

/// Why no frame could be had.
#[derive(Debug, thiserror::Error)]
#[error("frame source: {0}")]
pub struct FrameError(pub String);

/// The same image over and over, each time with a new frame id (a still scene).
pub struct StaticFrames {
    frame: Frame,
}

impl StaticFrames {
    pub fn new(frame: Frame) -> Self {
        Self { frame }
    }
}

impl FrameSource for StaticFrames {
    fn next_frame(&mut self, _request: &FrameRequest) -> Result<Frame, FrameError> {
        let out = self.frame.clone();
        self.frame.id += 1;
        Ok(out)
    }
}

/// What the executor is given for one step.
pub struct StepContext<'a> {
    pub strategy: &'a Strategy,
    pub plan: &'a Plan,
    pub step: &'a Step,
    pub frame: &'a Frame,
    pub grounding: &'a Grounding,
    pub attempt: u32,
    /// Provenance for records: the plugin, its weights hash and the saved heatmap file.
    pub plugin: &'a str,
    pub weights_hash: Option<&'a str>,
    pub heatmap_file: Option<&'a str>,
}

/// The result of executing a step that did not fail outright.
#[derive(Debug, Clone, PartialEq)]
pub enum StepOutcome {
    /// Done; `detail` goes into the record.
    Done { detail: Value },
    /// The step cannot be done from this grounding (e.g. no feasible grasp); the planner
    /// retries, skips or takes the next plan as for low confidence.
    Infeasible { reason: String, detail: Value },
    /// Ground the step again on a new frame (an operator asked for it); not a retry.
    Reground { reason: String },
    /// The executor moved the object and holds nothing (a recovery drag, within reach or
    /// away from beside the bases): ground the step again on a new frame, its retries
    /// counted afresh, since the tries before the move were of an object lying elsewhere.
    Moved { reason: String },
    /// Leave the step out (an operator asked for it); steps continuing it are left out too.
    Skipped { reason: String },
}

/// An execution failure: the run stops, after [`StepExecutor::stop_all`].
#[derive(Debug, thiserror::Error)]
#[error("{reason}")]
pub struct ExecError {
    pub reason: String,
    /// What was done before the failure (e.g. the commands sent), for the record.
    pub detail: Value,
}

impl ExecError {
    pub fn new(reason: impl Into<String>) -> Self {
        Self { reason: reason.into(), detail: Value::Null }
    }

    pub fn with_detail(reason: impl Into<String>, detail: Value) -> Self {
        Self { reason: reason.into(), detail }
    }
}

/// Turns a grounded step into action (grasp assignment, arm commands).
pub trait StepExecutor {
    /// Name for the record.
    fn name(&self) -> &str;
    fn execute(&mut self, ctx: &StepContext<'_>) -> Result<StepOutcome, ExecError>;
    /// Stop all motion; called before anything else when the run fails.
    fn stop_all(&mut self, _reason: &str) {}
    /// A plan was left for the next one: put down whatever it holds. An error fails the run.
    fn plan_abandoned(&mut self, _plan: &Plan, _reason: &str) -> Result<Value, ExecError> {
        Ok(Value::Null)
    }
    /// When the last motion ended (Unix ms), so the next grounding uses a later frame.
    fn motion_ended_ms(&self) -> Option<u64> {
        None
    }
    /// Whether [`Self::undo_misfold`] can act: only then does the planner check a completed
    /// plan's folds against the frame (an executor that moves nothing leaves the object as
    /// laid out, which no fold would match).
    fn undoes_misfolds(&self) -> bool {
        false
    }
    /// The share of the object's footprint on `start` that it covers on `now`, measured
    /// from the two images where the executor can (it knows the camera and the table).
    fn coverage(&self, start: &Frame, now: &Frame) -> Option<f64> {
        let _ = (start, now);
        None
    }
    /// A completed plan left the object unlike its folded state (`reason`): lay it flat again
    /// from `frame` (the object taken by two far-apart points of its outline, lifted, pulled
    /// apart and laid down), holding nothing after. Returns what was done, for the record.
    fn undo_misfold(&mut self, frame: &Frame, plan: &Plan, reason: &str) -> Result<Value, ExecError> {
        let _ = (frame, plan);
        Err(ExecError::new(format!("{reason}; this executor cannot lay the object flat again")))
    }
}

/// Executes nothing: grounding and decisions only.
pub struct GroundOnly;

impl StepExecutor for GroundOnly {
    fn name(&self) -> &str {
        "ground-only"
    }
    fn execute(&mut self, _ctx: &StepContext<'_>) -> Result<StepOutcome, ExecError> {
        Ok(StepOutcome::Done { detail: Value::Null })
    }
}

/// What the planner decided for one grounding.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Decision {
    Proceed,
    Retry,
    Skip,
    AbandonPlan,
}

/// Outcome of the whole run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RunOutcome {
    Succeeded,
    Failed,
}

/// One line of the run summary.
#[derive(Debug, Clone, Serialize)]
pub struct StepReport {
    pub plan: String,
    pub step: StepId,
    pub prompt: String,
    pub arms: String,
    pub confidence: Option<f64>,
    pub outcome: String,
    pub detail: Value,
    pub millis: f64,
}

/// The run as a whole, for the summary table.
#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    pub category: String,
    pub plugin: String,
    pub outcome: RunOutcome,
    pub plan: Option<String>,
    pub reason: Option<String>,
    pub steps: Vec<StepReport>,
}

/// Errors that prevent a run from being carried out or recorded.
#[derive(Debug, thiserror::Error)]
pub enum PlannerError {
    #[error(transparent)]
    Strategy(#[from] StrategyError),
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error("writing heatmap {path}: {source}")]
    Heatmap { path: PathBuf, source: std::io::Error },
}

/// Walks strategies with one plugin.
pub struct Planner<'a> {
    plugin: &'a dyn GroundingPlugin,
    /// When set, each grounding's heatmap is written here as `<step>-<attempt>.npy`.
    pub heatmap_dir: Option<PathBuf>,
    /// How long a frame source may wait for a frame after the last motion (its own default
    /// when `None`).
    pub frame_timeout: Option<std::time::Duration>,
    /// After each executed step, take the frame that shows its result (recorded as the step's
    /// `after` frame) and ground the next step on it.
    pub after_frames: bool,
}

#[derive(Serialize)]
struct StepEvent<'a> {
    plan: &'a str,
    step: &'a StepId,
    prompt: &'a str,
    arms: &'a str,
    regions: u8,
    action: crate::strategy::Action,
    attempt: u32,
    #[serde(skip_serializing_if = "Option::is_none")]
    frame: Option<u64>,
    plugin: &'a str,
    #[serde(skip_serializing_if = "Option::is_none")]
    heatmap: Option<HeatmapSummary>,
    #[serde(skip_serializing_if = "Option::is_none")]
    heatmap_file: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    confidence: Option<f64>,
    min_confidence: f64,
    decision: Decision,
    #[serde(skip_serializing_if = "Option::is_none")]
    reason: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    capture: Option<Capture>,
    /// `turned_cw` when the step was grounded on the view turned a quarter turn.
    #[serde(skip_serializing_if = "Option::is_none")]
    view: Option<&'static str>,
    /// Set when a step that puts held cloth down grounded on the frame its grasp grounded on:
    /// the confidence it had on the frame of now, where the hand and the lifted cloth hide
    /// the object, and that frame's id.
    #[serde(skip_serializing_if = "Option::is_none")]
    before_grasp: Option<Value>,
    timings_ms: Value,
}

fn round4(v: f32) -> f64 {
    (f64::from(v) * 1e4).round() / 1e4
}

fn ms(t: Instant) -> f64 {
    (t.elapsed().as_secs_f64() * 1e6).round() / 1e3
}

enum PlanEnd {
    /// Every step done; the frame that showed the last one's result, where one was taken.
    Completed(Option<(Frame, Option<Capture>)>),
    Abandoned(String),
    Failed(String),
}

/// What the check of a completed plan found.
enum Checked {
    /// The object is as the plan's folds leave it, or nothing was to be checked.
    Done,
    /// A misfold was undone: run the plan again on the object laid flat.
    Again,
    Failed(String),
}

/// How often a run undoes a misfold and runs its plan again.
pub const MISFOLD_RETRIES: u32 = 1;

/// How far above its goal's `coverage_max` a completed fold must measure to count as a
/// misfold: the footprint measured from the camera strays from the cloth's own by about 0.02
/// (one standard deviation over 127 folds of the simulated cell, 0.12 at worst), and a fold
/// that reached its goal is not undone on a measurement's error.
pub const MISFOLD_MARGIN: f64 = 0.05;

impl<'a> Planner<'a> {
    pub fn new(plugin: &'a dyn GroundingPlugin) -> Self {
        Self { plugin, heatmap_dir: None, frame_timeout: None, after_frames: false }
    }

    /// Run `strategy` to completion, a plan switch or a failure.
    #[tracing::instrument(skip_all, fields(category = %strategy.category, plugin = self.plugin.name()))]
    pub fn run(
        &self,
        strategy: &Strategy,
        frames: &mut dyn FrameSource,
        executor: &mut dyn StepExecutor,
        record: &mut RunRecorder,
    ) -> Result<RunSummary, PlannerError> {
        strategy.check_vocabulary(self.plugin.name(), self.plugin.vocabulary())?;
        record.emit(
            "run_started",
            json!({
                "category": strategy.category,
                "strategy": strategy.source.display().to_string(),
                "plugin": self.plugin.name(),
                "weights_hash": self.plugin.weights_hash(),
                "executor": executor.name(),
                "plans": strategy.plans.iter().map(|p| &p.id).collect::<Vec<_>>(),
            }),
        )?;
        let mut summary = RunSummary {
            category: strategy.category.to_string(),
            plugin: self.plugin.name().to_owned(),
            outcome: RunOutcome::Failed,
            plan: None,
            reason: None,
            steps: Vec::new(),
        };
        let mut reasons = Vec::new();
        // The folds the run's steps have made, whichever plan made them: what the object is
        // expected to look like now (a plan taken over from an abandoned one starts from it).
        let mut folds_done = Vec::new();
        // The first frame the run grounded on: the object as laid out, before any step.
        let mut start: Option<Frame> = None;
        let mut undone = 0;
        for plan in &strategy.plans {
            record.emit("plan_started", json!({"plan": plan.id, "preference": plan.preference}))?;
            let mut end =
                self.run_plan(strategy, plan, frames, executor, record, &mut summary, &mut folds_done, &mut start)?;
            // A completed plan is checked; a misfold undone runs it again.
            let end = loop {
                let last = match end {
                    PlanEnd::Completed(last) => last,
                    PlanEnd::Abandoned(reason) => break Ok(reason),
                    PlanEnd::Failed(reason) => break Err(reason),
                };
                match self.check_plan(plan, start.as_ref(), last, frames, executor, record, undone)? {
                    Checked::Done => {
                        record.emit("plan_completed", json!({"plan": plan.id}))?;
                        summary.outcome = RunOutcome::Succeeded;
                        summary.plan = Some(plan.id.clone());
                        record.emit("run_finished", json!({"outcome": "succeeded", "plan": plan.id}))?;
                        return Ok(summary);
                    }
                    Checked::Again => {
                        undone += 1;
                        // The object lies flat again: none of the plan's folds stands.
                        folds_done.clear();
                        record.emit(
                            "plan_started",
                            json!({"plan": plan.id, "preference": plan.preference, "after": "misfold_undone"}),
                        )?;
                        end = self.run_plan(
                            strategy,
                            plan,
                            frames,
                            executor,
                            record,
                            &mut summary,
                            &mut folds_done,
                            &mut start,
                        )?;
                    }
                    Checked::Failed(reason) => break Err(reason),
                }
            };
            match end {
                Ok(reason) => {
                    tracing::info!(plan = %plan.id, %reason, "plan abandoned");
                    match executor.plan_abandoned(plan, &reason) {
                        Ok(detail) => {
                            record
                                .emit("plan_abandoned", json!({"plan": plan.id, "reason": reason, "detail": detail}))?;
                            reasons.push(format!("plan {}: {reason}", plan.id));
                        }
                        Err(e) => {
                            executor.stop_all(&e.reason);
                            let reason = format!("plan {}: putting down held cloth: {e}", plan.id);
                            record.emit(
                                "run_finished",
                                json!({"outcome": "failed", "plan": plan.id, "reason": reason}),
                            )?;
                            summary.reason = Some(reason);
                            return Ok(summary);
                        }
                    }
                }
                Err(reason) => {
                    executor.stop_all(&reason);
                    tracing::warn!(plan = %plan.id, %reason, "run failed");
                    record.emit("run_finished", json!({"outcome": "failed", "plan": plan.id, "reason": reason}))?;
                    summary.reason = Some(reason);
                    return Ok(summary);
                }
            }
        }
        let reason = format!("no plan could be completed ({})", reasons.join("; "));
        executor.stop_all(&reason);
        record.emit("run_finished", json!({"outcome": "failed", "reason": reason}))?;
        summary.reason = Some(reason);
        Ok(summary)
    }

    #[allow(clippy::too_many_arguments)]
    fn run_plan(
        &self,
        strategy: &Strategy,
        plan: &Plan,
        frames: &mut dyn FrameSource,
        executor: &mut dyn StepExecutor,
        record: &mut RunRecorder,
        summary: &mut RunSummary,
        folds_done: &mut Vec<crate::score::FoldSpec>,
        start: &mut Option<Frame>,
    ) -> Result<PlanEnd, PlannerError> {
        let mut skipped: Vec<&StepId> = Vec::new();
        let plan_folds = plan.folds_by_step();
        // The frame that showed the previous step's result: the next step grounds on it.
        let mut carried: Option<(Frame, Option<Capture>)> = None;
        // By step, the frame each grasp a later step continues was grounded on, and whether it
        // only lifted the object where it was taken (a grasp; a pull draws the whole object away).
        let mut grasp_frames: BTreeMap<&StepId, (Frame, bool)> = BTreeMap::new();
        for step in &plan.steps {
            let base = |attempt, frame, decision, reason: Option<String>| StepEvent {
                plan: &plan.id,
                step: &step.id,
                prompt: step.prompt.as_str(),
                arms: arms_name(step.arms),
                regions: step.regions,
                action: step.action,
                attempt,
                frame,
                plugin: self.plugin.name(),
                heatmap: None,
                heatmap_file: None,
                confidence: None,
                min_confidence: round4(step.min_confidence),
                decision,
                reason,
                capture: None,
                view: turns_view(step).then_some("turned_cw"),
                before_grasp: None,
                timings_ms: json!({}),
            };
            if let Some(held) = step.continues.as_ref().filter(|c| skipped.contains(c)) {
                let reason = format!("continues skipped step `{held}`");
                record.emit("step", base(0, None, Decision::Skip, Some(reason.clone())))?;
                summary.steps.push(report(plan, step, None, "skipped", json!(reason), 0.0));
                skipped.push(&step.id);
                continue;
            }
            let mut attempt = 0;
            // Re-groundings an operator asked for: numbered like attempts, not counted as retries.
            let mut regrounds = 0;
            loop {
                let t_frame = Instant::now();
                let (frame, capture) = match carried.take() {
                    Some(c) => c,
                    None => {
                        let request =
                            FrameRequest { not_before_ms: executor.motion_ended_ms(), timeout: self.frame_timeout };
                        match frames.next_frame(&request) {
                            Ok(f) => (f, frames.last_capture()),
                            Err(e) => return Ok(PlanEnd::Failed(format!("step `{}`: {e}", step.id))),
                        }
                    }
                };
                let frame_ms = ms(t_frame);
                if start.is_none() {
                    *start = Some(frame.clone());
                }
                let t_ground = Instant::now();
                let expected = Expectation { folds: folds_done.clone(), min_confidence: step.min_confidence };
                let grounding = match self.ground_one(&frame, step, &expected) {
                    Ok(g) => g,
                    Err(e) => return Ok(PlanEnd::Failed(format!("step `{}`: {e}", step.id))),
                };
                let (frame, grounding, before_grasp) = match step.continues.as_ref().and_then(|c| grasp_frames.get(c)) {
                    Some((before, lifted_only)) if *lifted_only || grounding.confidence < step.min_confidence => {
                        self.ground_before_grasp(before, step, &expected, frame, grounding)
                    }
                    _ => (frame, grounding, None),
                };
                let ground_ms = ms(t_ground);
                let heatmap_file = self.save_heatmap(step, attempt, &grounding)?;
                let low = grounding.confidence < step.min_confidence;
                let can_retry = attempt < step.retries + regrounds;
                let (decision, reason) = if !low {
                    (Decision::Proceed, None)
                } else {
                    let why = format!("confidence {:.3} below {:.3}", grounding.confidence, step.min_confidence);
                    (fallback_decision(step, can_retry), Some(why))
                };
                let mut ev = base(attempt, Some(frame.id), decision, reason.clone());
                ev.heatmap = Some(grounding.heatmap.summary());
                let ev_heatmap_file = heatmap_file.clone();
                ev.heatmap_file = heatmap_file;
                ev.confidence = Some(round4(grounding.confidence));
                ev.timings_ms = json!({"frame": frame_ms, "ground": ground_ms});
                ev.capture = capture;
                ev.before_grasp = before_grasp;
                record.emit("step", ev)?;
                let conf = Some(round4(grounding.confidence));
                let (decision, reason) = if decision == Decision::Proceed {
                    let weights_hash = self.plugin.weights_hash();
                    let ctx = StepContext {
                        strategy,
                        plan,
                        step,
                        frame: &frame,
                        grounding: &grounding,
                        attempt,
                        plugin: self.plugin.name(),
                        weights_hash: weights_hash.as_deref(),
                        heatmap_file: ev_heatmap_file.as_deref(),
                    };
                    let t_exec = Instant::now();
                    let outcome = executor.execute(&ctx);
                    let exec_ms = ms(t_exec);
                    match outcome {
                        Ok(StepOutcome::Done { mut detail }) => {
                            if self.after_frames {
                                let request = FrameRequest {
                                    not_before_ms: executor.motion_ended_ms(),
                                    timeout: self.frame_timeout,
                                };
                                match frames.next_frame(&request) {
                                    Ok(after) => {
                                        if let Value::Object(map) = &mut detail {
                                            map.insert("frames".into(), json!({"before": frame.id, "after": after.id}));
                                        }
                                        carried = Some((after, frames.last_capture()));
                                    }
                                    Err(e) => {
                                        record.emit(
                                            "step_executed",
                                            json!({"plan": plan.id, "step": step.id, "outcome": "done", "detail": detail,
                                                   "timings_ms": {"execute": exec_ms}}),
                                        )?;
                                        summary.steps.push(report(
                                            plan,
                                            step,
                                            conf,
                                            "done",
                                            Value::Null,
                                            ground_ms + exec_ms,
                                        ));
                                        return Ok(PlanEnd::Failed(format!("after step `{}`: {e}", step.id)));
                                    }
                                }
                            }
                            record.emit(
                                "step_executed",
                                json!({"plan": plan.id, "step": step.id, "outcome": "done", "detail": detail,
                                       "timings_ms": {"execute": exec_ms}}),
                            )?;
                            summary.steps.push(report(plan, step, conf, "done", detail, ground_ms + exec_ms));
                            folds_done.extend(plan_folds.get(&step.id).into_iter().flatten().cloned());
                            if plan.steps.iter().any(|s| s.continues.as_ref() == Some(&step.id)) {
                                grasp_frames.insert(&step.id, (frame, step.action == Action::Grasp));
                            }
                            break;
                        }
                        Ok(StepOutcome::Infeasible { reason, detail }) => {
                            let decision = fallback_decision(step, can_retry);
                            record.emit(
                                "step_executed",
                                json!({"plan": plan.id, "step": step.id, "outcome": "infeasible", "reason": reason,
                                       "decision": decision, "detail": detail, "timings_ms": {"execute": exec_ms}}),
                            )?;
                            (decision, format!("infeasible: {reason}"))
                        }
                        Ok(StepOutcome::Reground { reason }) => {
                            record.emit(
                                "step_executed",
                                json!({"plan": plan.id, "step": step.id, "outcome": "reground", "reason": reason,
                                       "timings_ms": {"execute": exec_ms}}),
                            )?;
                            attempt += 1;
                            regrounds += 1;
                            continue;
                        }
                        Ok(StepOutcome::Moved { reason }) => {
                            record.emit(
                                "step_executed",
                                json!({"plan": plan.id, "step": step.id, "outcome": "reground", "reason": reason,
                                       "retries": "afresh", "timings_ms": {"execute": exec_ms}}),
                            )?;
                            attempt += 1;
                            // Every attempt so far was of the object where it lay before.
                            regrounds = attempt;
                            continue;
                        }
                        Ok(StepOutcome::Skipped { reason }) => {
                            record.emit(
                                "step_executed",
                                json!({"plan": plan.id, "step": step.id, "outcome": "skipped", "reason": reason,
                                       "timings_ms": {"execute": exec_ms}}),
                            )?;
                            (Decision::Skip, reason)
                        }
                        Err(e) => {
                            record.emit(
                                "step_executed",
                                json!({"plan": plan.id, "step": step.id, "outcome": "failed", "reason": e.reason,
                                       "detail": e.detail, "timings_ms": {"execute": exec_ms}}),
                            )?;
                            summary.steps.push(report(
                                plan,
                                step,
                                conf,
                                "failed",
                                json!(e.reason),
                                ground_ms + exec_ms,
                            ));
                            return Ok(PlanEnd::Failed(format!("step `{}`: {e}", step.id)));
                        }
                    }
                } else {
                    (decision, reason.unwrap_or_default())
                };
                match decision {
                    Decision::Retry => attempt += 1,
                    Decision::Skip => {
                        summary.steps.push(report(plan, step, conf, "skipped", json!(reason), ground_ms));
                        skipped.push(&step.id);
                        break;
                    }
                    Decision::AbandonPlan | Decision::Proceed => {
                        summary.steps.push(report(plan, step, conf, "abandoned", json!(reason), ground_ms));
                        return Ok(PlanEnd::Abandoned(format!("step `{}`: {reason}", step.id)));
                    }
                }
            }
        }
        Ok(PlanEnd::Completed(carried))
    }

    /// Check a completed plan whose goal bounds the object's footprint (a fold): the share of
    /// the footprint at the run's start that the object covers on the frame showing the last
    /// step's result (or a new one), measured from the image as a real cell would, must be
    /// within the goal's `coverage_max` (and [`MISFOLD_MARGIN`]). Above it the fold did not come out (a half slid back
    /// or left open, the cloth dragged along): the executor lays the object flat again and
    /// the plan runs once more, [`MISFOLD_RETRIES`] times at most; a misfold after that fails
    /// the run. Nothing is checked where the goal bounds no footprint, the frame is the first
    /// to the pixel (a still picture shows nothing the arms did), or the executor cannot undo
    /// a fold or measure a footprint.
    #[allow(clippy::too_many_arguments)]
    fn check_plan(
        &self,
        plan: &Plan,
        start: Option<&Frame>,
        last: Option<(Frame, Option<Capture>)>,
        frames: &mut dyn FrameSource,
        executor: &mut dyn StepExecutor,
        record: &mut RunRecorder,
        undone: u32,
    ) -> Result<Checked, PlannerError> {
        let Some(max) = plan.goal.as_ref().and_then(|g| g.success.coverage_max) else { return Ok(Checked::Done) };
        let Some(start) = start.filter(|_| executor.undoes_misfolds()) else { return Ok(Checked::Done) };
        let (frame, capture) = match last {
            Some(c) => c,
            None => {
                let request = FrameRequest { not_before_ms: executor.motion_ended_ms(), timeout: self.frame_timeout };
                match frames.next_frame(&request) {
                    Ok(f) => (f, frames.last_capture()),
                    Err(e) => return Ok(Checked::Failed(format!("checking plan `{}`: {e}", plan.id))),
                }
            }
        };
        // A picture the same to the pixel as the first is a still one (a file, a scene without
        // a cell): it shows nothing the arms did. A camera's own noise never repeats a frame.
        if frame.rgb.as_raw() == start.rgb.as_raw() {
            return Ok(Checked::Done);
        }
        let Some(coverage) = executor.coverage(start, &frame) else {
            record.emit(
                "plan_checked",
                json!({"plan": plan.id, "frame": frame.id, "start_frame": start.id, "outcome": "not_checked",
                       "reason": "no footprint measured on the frames"}),
            )?;
            return Ok(Checked::Done);
        };
        let misfolded = coverage > max + MISFOLD_MARGIN;
        let outcome = match (misfolded, undone < MISFOLD_RETRIES) {
            (false, _) => "as_folded",
            (true, true) => "misfolded",
            (true, false) => "misfolded_again",
        };
        let round = |v: f64| (v * 1e4).round() / 1e4;
        record.emit(
            "plan_checked",
            json!({"plan": plan.id, "frame": frame.id, "start_frame": start.id, "capture": capture,
                   "coverage": round(coverage),
                   "coverage_max": max, "margin": MISFOLD_MARGIN, "outcome": outcome}),
        )?;
        if !misfolded {
            return Ok(Checked::Done);
        }
        let reason = format!(
            "misfold: after plan `{}` the object covers {coverage:.3} of its footprint at the start, above {:.3}",
            plan.id,
            max + MISFOLD_MARGIN
        );
        if undone >= MISFOLD_RETRIES {
            tracing::warn!(plan = %plan.id, coverage, "misfolded again after laying the object flat");
            return Ok(Checked::Failed(format!("{reason}, after {undone} undone")));
        }
        tracing::info!(plan = %plan.id, coverage, "misfold: laying the object flat and running the plan again");
        match executor.undo_misfold(&frame, plan, &reason) {
            Ok(detail) => {
                record.emit("misfold_undone", json!({"plan": plan.id, "reason": reason, "detail": detail}))?;
                Ok(Checked::Again)
            }
            Err(e) => {
                record.emit(
                    "misfold_undone",
                    json!({"plan": plan.id, "reason": reason, "failed": e.reason, "detail": e.detail}),
                )?;
                Ok(Checked::Failed(format!("{reason}; laying it flat: {e}")))
            }
        }
    }

    /// A step that puts held cloth down grounds on `before` too, the frame its grasp was
    /// grounded on: where the object lay, and the table around it, before it was taken, as a
    /// pick and its place are planned from one view. In the frame of now the hands and the
    /// lifted cloth hide part of the object, and a fit that takes the hands for cloth puts
    /// the place off. This is asked where the grasp only lifted the object where it was taken
    /// (the rest lies as it did), or where the frame of now grounds below the step's
    /// confidence. The frame of now is kept where `before` grounds no better, or below the
    /// step's confidence. Returns the frame and grounding the step goes on with, and what the
    /// record says of the switch.
    fn ground_before_grasp(
        &self,
        before: &Frame,
        step: &Step,
        expected: &Expectation,
        now: Frame,
        grounding: Grounding,
    ) -> (Frame, Grounding, Option<Value>) {
        match self.ground_one(before, step, expected) {
            Ok(g) if g.confidence >= step.min_confidence && g.confidence > grounding.confidence => {
                tracing::info!(
                    step = %step.id,
                    now = grounding.confidence,
                    before = g.confidence,
                    "the held cloth hides the object: grounded on the frame before the grasp"
                );
                let why = json!({"frame": now.id, "confidence": round4(grounding.confidence)});
                (before.clone(), g, Some(why))
            }
            Ok(_) => (now, grounding, None),
            Err(e) => {
                tracing::warn!(step = %step.id, error = %e, "grounding on the frame before the grasp failed");
                (now, grounding, None)
            }
        }
    }

    fn ground_one(&self, frame: &Frame, step: &Step, expected: &Expectation) -> Result<Grounding, GroundingError> {
        let turned = turns_view(step);
        let view;
        let input = if turned {
            // Frame ids key the plugins' caches: the turned view is another picture.
            view = Frame { id: frame.id | TURNED_VIEW_ID, ..frame.rotated_cw() };
            &view
        } else {
            frame
        };
        let mut out = self.plugin.ground_expecting(input, std::slice::from_ref(&step.prompt), expected)?;
        if out.len() != 1 {
            return Err(GroundingError::Backend {
                plugin: self.plugin.name().to_owned(),
                reason: format!("asked 1 prompt, got {} answers", out.len()),
            });
        }
        let mut g = out.remove(0);
        if turned {
            g.heatmap = g.heatmap.rotated_ccw();
        }
        Ok(g)
    }

    fn save_heatmap(&self, step: &Step, attempt: u32, g: &Grounding) -> Result<Option<String>, PlannerError> {
        let Some(dir) = &self.heatmap_dir else { return Ok(None) };
        let name = format!("{}-{attempt}.npy", step.id);
        let path = dir.join(&name);
        g.heatmap.write_npy(&path).map_err(|source| PlannerError::Heatmap { path, source })?;
        Ok(Some(name))
    }
}

/// Bit set in the id of a frame turned for grounding.
const TURNED_VIEW_ID: u64 = 1 << 62;

/// Whether a step is grounded on the view turned a quarter turn clockwise: `pick` and `place`
/// name the object's right and left side ("pick on the right, place on the left"), so a pick
/// from the top or a place at the bottom (a top-to-bottom fold) is a right-to-left fold of
/// the turned view. The heatmap is turned back before the grasp is planned.
pub fn turns_view(step: &Step) -> bool {
    use crate::strategy::Side;
    matches!((step.prompt.as_str(), step.side), ("pick", Some(Side::Top)) | ("place", Some(Side::Bottom)))
}

fn fallback_decision(step: &Step, can_retry: bool) -> Decision {
    if can_retry {
        Decision::Retry
    } else if step.optional {
        Decision::Skip
    } else {
        Decision::AbandonPlan
    }
}

fn report(plan: &Plan, step: &Step, confidence: Option<f64>, outcome: &str, detail: Value, millis: f64) -> StepReport {
    StepReport {
        plan: plan.id.clone(),
        step: step.id.clone(),
        prompt: step.prompt.to_string(),
        arms: arms_name(step.arms).to_owned(),
        confidence,
        outcome: outcome.to_owned(),
        detail,
        millis,
    }
}
