//! Scripted replays of several strategies, compared with golden run records checked in
//! under `tests/golden/`. Set `AGDO_BLESS=1` to rewrite the golden files after a deliberate
//! change, then review the diff.

use crate::common::{agdo_in, repo, text};
use agdo_core::planner::{
    ExecError, FrameError, FrameRequest, FrameSource, GroundOnly, Planner, RunOutcome, RunSummary, StaticFrames,
    StepContext, StepExecutor, StepOutcome,
};
use agdo_core::record::{self, RunRecorder};
use agdo_core::scripted::ScriptedPlugin;
use agdo_core::strategy::StrategySource;
use agdo_core::{Frame, GroundingPlugin};
use serde_json::Value;

fn replay(category: &str, script: &str) -> (RunSummary, Vec<Value>) {
    replay_from(StrategySource::Embedded, category, script)
}

/// The same with the strategies of `source`.
fn replay_from(source: StrategySource, category: &str, script: &str) -> (RunSummary, Vec<Value>) {
    let plugin = ScriptedPlugin::from_file(&repo(&format!("tests/scripts/{script}.yaml"))).unwrap();
    run_from(&source, &plugin, category, 64)
}

/// The embedded strategy of `category` grounded by `plugin` on a still black frame of `side`
/// pixels, nothing executed.
fn run_with(plugin: &dyn GroundingPlugin, category: &str, side: u32) -> (RunSummary, Vec<Value>) {
    run_from(&StrategySource::Embedded, plugin, category, side)
}

fn run_from(
    source: &StrategySource,
    plugin: &dyn GroundingPlugin,
    category: &str,
    side: u32,
) -> (RunSummary, Vec<Value>) {
    let strategy = source.load(category).unwrap();
    let mut frames = StaticFrames::new(Frame::rgb_only(0, image::RgbImage::new(side, side)));
    let mut rec = RunRecorder::in_memory();
    let summary = Planner::new(plugin).run(&strategy, &mut frames, &mut GroundOnly, &mut rec).unwrap();
    (summary, rec.events().to_vec())
}

fn check_golden(name: &str, events: &[Value]) {
    let path = repo(&format!("tests/golden/{name}.jsonl"));
    if std::env::var_os("AGDO_BLESS").is_some() {
        let lines: Vec<String> = events.iter().map(|e| record::comparable(e).to_string()).collect();
        std::fs::write(&path, lines.join("\n") + "\n").unwrap();
    }
    let golden = record::read_jsonl(&path).unwrap();
    let diff = record::diff(&golden, events);
    assert!(diff.is_empty(), "run differs from {}:\n{}", path.display(), diff.join("\n"));
}

fn decisions(events: &[Value]) -> Vec<(String, String)> {
    events
        .iter()
        .filter(|e| e["event"] == "step")
        .map(|e| (e["step"].as_str().unwrap().to_owned(), e["decision"].as_str().unwrap().to_owned()))
        .collect()
}

fn pairs(v: &[(&str, &str)]) -> Vec<(String, String)> {
    v.iter().map(|(a, b)| (a.to_string(), b.to_string())).collect()
}

#[test]
fn short_tshirt_runs_its_plan_in_order() {
    let (summary, events) = replay("short_T-shirt", "short_T-shirt");
    assert_eq!(summary.outcome, RunOutcome::Succeeded);
    assert_eq!(
        decisions(&events),
        pairs(&[
            ("grasp_sleeves", "proceed"),
            ("sleeves_to_center", "proceed"),
            ("grasp_shoulders", "proceed"),
            ("shoulders_to_hem", "proceed")
        ])
    );
    // The heatmap summary of the first step sees the scripted left sleeve blob as the peak.
    assert_eq!(events[2]["heatmap"]["peak"], serde_json::json!([8, 20]));
    check_golden("short_T-shirt", &events);
}

#[test]
fn shorts_fall_back_to_plan_b_when_plan_a_is_not_confident() {
    let (summary, events) = replay("shorts", "shorts_fallback");
    assert_eq!(summary.outcome, RunOutcome::Succeeded);
    assert_eq!(summary.plan.as_deref(), Some("B"));
    assert_eq!(
        decisions(&events),
        pairs(&[("pick_right", "abandon_plan"), ("grasp_waist", "proceed"), ("waist_to_legs", "proceed")])
    );
    let abandoned = events.iter().find(|e| e["event"] == "plan_abandoned").unwrap();
    assert_eq!(abandoned["plan"], "A");
    assert!(abandoned["reason"].as_str().unwrap().contains("confidence 0.300 below 0.500"));
    check_golden("shorts_fallback", &events);
}

#[test]
fn dress_is_folded_in_half_first_and_keeps_its_sleeves_for_the_fallback() {
    let (summary, events) = replay("dress", "dress_optional");
    assert_eq!(summary.outcome, RunOutcome::Succeeded);
    assert_eq!(summary.plan.as_deref(), Some("half"));
    assert_eq!(
        decisions(&events),
        pairs(&[("grasp_shoulders", "retry"), ("grasp_shoulders", "proceed"), ("shoulders_to_hem", "proceed")])
    );
    let started = events.iter().find(|e| e["event"] == "run_started").unwrap();
    assert_eq!(started["plans"], serde_json::json!(["half", "sleeves_then_half"]));
}

#[test]
fn dress_skips_optional_sleeves_and_retries_shoulders() {
    // The dress's strategy of sleeves first (the shipped one tries it second), by the path
    // from the package's root that the record keeps.
    let sleeves_first = StrategySource::Dir("tests/strategies/sleeves-first".into());
    let (summary, events) = replay_from(sleeves_first, "dress", "dress_optional");
    assert_eq!(summary.outcome, RunOutcome::Succeeded);
    assert_eq!(
        decisions(&events),
        pairs(&[
            ("grasp_sleeves", "skip"),
            ("sleeves_to_center", "skip"),
            ("grasp_shoulders", "retry"),
            ("grasp_shoulders", "proceed"),
            ("shoulders_to_hem", "proceed")
        ])
    );
    // The retry grounds a new frame.
    let frames: Vec<u64> = events
        .iter()
        .filter(|e| e["event"] == "step" && e["step"] == "grasp_shoulders")
        .map(|e| e["frame"].as_u64().unwrap())
        .collect();
    assert_eq!(frames.len(), 2);
    assert!(frames[1] > frames[0]);
    check_golden("dress_optional", &events);
}

#[test]
fn tissue_fails_with_the_reason_after_its_retries() {
    let (summary, events) = replay("tissue", "tissue_fail");
    assert_eq!(summary.outcome, RunOutcome::Failed);
    assert_eq!(
        decisions(&events),
        pairs(&[("pull_sheet", "retry"), ("pull_sheet", "retry"), ("pull_sheet", "abandon_plan")])
    );
    let reason = summary.reason.unwrap();
    assert!(reason.contains("no plan could be completed"), "{reason}");
    assert!(reason.contains("step `pull_sheet`: confidence 0.050 below 0.300"), "{reason}");
    check_golden("tissue_fail", &events);
}

#[test]
fn prompts_outside_the_plugin_vocabulary_are_refused_before_grounding() {
    let dir = tempfile::tempdir().unwrap();
    let script = dir.path().join("s.yaml");
    std::fs::write(&script, "size: [8, 8]\nvocabulary: [pick, place]\nprompts: {}\n").unwrap();
    let plugin = ScriptedPlugin::from_file(&script).unwrap();
    assert_eq!(plugin.vocabulary().len(), 2);
    let strategy = StrategySource::Embedded.load("short_T-shirt").unwrap();
    let mut frames = StaticFrames::new(Frame::rgb_only(0, image::RgbImage::new(8, 8)));
    let mut rec = RunRecorder::in_memory();
    let err = Planner::new(&plugin).run(&strategy, &mut frames, &mut GroundOnly, &mut rec).unwrap_err();
    assert!(err.to_string().contains("prompt `grasp_sleeve` is not in the vocabulary of plugin `scripted`"), "{err}");
    assert!(rec.events().is_empty(), "nothing is recorded for a refused run");
}

#[test]
fn plan_command_writes_record_and_heatmaps() {
    let dir = tempfile::tempdir().unwrap();
    let out = agdo_in(&repo("."), &["plan", "--category", "towel", "--out", dir.path().to_str().unwrap()]);
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "{stdout}{stderr}");
    assert!(stdout.contains("outcome: succeeded with plan quarter_fold"), "{stdout}");
    let events = record::read_jsonl(&dir.path().join("record.jsonl")).unwrap();
    assert_eq!(events.first().unwrap()["event"], "run_started");
    assert_eq!(events.last().unwrap()["outcome"], "succeeded");
    let heatmaps = std::fs::read_dir(dir.path().join("heatmaps")).unwrap().count();
    assert_eq!(heatmaps, 4, "one heatmap per grounding");
    let h = agdo_core::Heatmap::read_npy(&dir.path().join("heatmaps/pick_right-0.npy")).unwrap();
    assert_eq!((h.width(), h.height()), (224, 224));
}

/// Answers every prompt confidently except `place`, which it grounds at `place_before` on the
/// frame the last grasp (`pick`, or the tissue's `pull_out`) was grounded on, and at
/// `place_now` on later frames (they show the hand and the lifted cloth over the object).
struct HiddenWhileHeld {
    vocabulary: Vec<agdo_core::Affordance>,
    grasp_frame: std::sync::Mutex<Option<u64>>,
    place_before: f32,
    place_now: f32,
}

impl HiddenWhileHeld {
    fn new(place_before: f32, place_now: f32) -> Self {
        Self {
            vocabulary: agdo_core::vocab::agddo15_affordances(),
            grasp_frame: std::sync::Mutex::new(None),
            place_before,
            place_now,
        }
    }
}

impl GroundingPlugin for HiddenWhileHeld {
    fn name(&self) -> &str {
        "hidden-while-held"
    }
    fn vocabulary(&self) -> &[agdo_core::Affordance] {
        &self.vocabulary
    }
    fn ground(
        &self,
        frame: &Frame,
        prompts: &[agdo_core::Affordance],
    ) -> Result<Vec<agdo_core::Grounding>, agdo_core::GroundingError> {
        let mut grasp_frame = self.grasp_frame.lock().unwrap();
        Ok(prompts
            .iter()
            .map(|p| {
                let confidence = match p.as_str() {
                    "pick" | "pull_out" => {
                        *grasp_frame = Some(frame.id);
                        0.9
                    }
                    "place" if *grasp_frame == Some(frame.id) => self.place_before,
                    "place" => self.place_now,
                    _ => 0.9,
                };
                let heatmap = agdo_core::Heatmap::from_fn(16, 16, |x, y| if (x, y) == (4, 8) { 1.0 } else { 0.0 });
                agdo_core::Grounding { prompt: p.clone(), heatmap, confidence }
            })
            .collect())
    }
}

/// The `step` events of a run, and the one of `prompt` (the last).
fn step_of<'e>(events: &'e [Value], prompt: &str) -> (Vec<&'e Value>, &'e Value) {
    let steps: Vec<&Value> = events.iter().filter(|e| e["event"] == "step").collect();
    let last = *steps.iter().rfind(|e| e["prompt"] == prompt).unwrap();
    (steps, last)
}

#[test]
fn a_place_hidden_by_the_held_cloth_grounds_on_the_frame_of_its_grasp() {
    let (summary, events) = run_with(&HiddenWhileHeld::new(0.8, 0.05), "cloth_hat", 16);
    assert_eq!(summary.outcome, RunOutcome::Succeeded);
    assert_eq!(summary.plan.as_deref(), Some("fold_half"), "no plan is abandoned: {:?}", decisions(&events));
    let steps: Vec<&Value> = events.iter().filter(|e| e["event"] == "step").collect();
    assert_eq!(steps.len(), 2, "{steps:?}");
    let (pick, place) = (steps[0], steps[1]);
    assert!(pick["before_grasp"].is_null(), "a grasp grounds on the frame of now: {pick}");
    // The place was asked on a later frame, where it grounded low, then on the grasp's frame.
    assert_eq!(place["decision"], "proceed");
    assert_eq!(place["frame"], pick["frame"], "{place}");
    assert_eq!(place["confidence"], 0.8);
    assert_eq!(place["before_grasp"]["confidence"], 0.05);
    assert!(place["before_grasp"]["frame"].as_u64().unwrap() > pick["frame"].as_u64().unwrap(), "{place}");
}

#[test]
fn a_place_after_a_grasp_takes_the_clearer_view_even_where_the_frame_of_now_would_do() {
    // The grasp lifted the hat where it was taken; the rest lies as in the grasp's frame,
    // which shows it without the hand.
    let (summary, events) = run_with(&HiddenWhileHeld::new(0.8, 0.5), "cloth_hat", 16);
    assert_eq!(summary.outcome, RunOutcome::Succeeded);
    let (steps, place) = step_of(&events, "place");
    assert_eq!(place["frame"], steps[0]["frame"], "{place}");
    assert_eq!(place["confidence"], 0.8);
    assert_eq!(place["before_grasp"]["confidence"], 0.5);
    // And where the frame of now grounds better, it stays.
    let (_, events) = run_with(&HiddenWhileHeld::new(0.5, 0.8), "cloth_hat", 16);
    let (steps, place) = step_of(&events, "place");
    assert_ne!(place["frame"], steps[0]["frame"], "{place}");
    assert_eq!(place["confidence"], 0.8);
    assert!(place["before_grasp"].is_null(), "{place}");
}

#[test]
fn a_place_after_a_pull_grounds_on_the_frame_of_now_where_it_can() {
    // The pull drew the sheet out of its box: the frame before it shows the sheet in the box.
    let (summary, events) = run_with(&HiddenWhileHeld::new(0.8, 0.5), "tissue", 16);
    assert_eq!(summary.outcome, RunOutcome::Succeeded);
    let (steps, place) = step_of(&events, "place");
    assert_eq!(steps[0]["prompt"], "pull_out");
    assert_ne!(place["frame"], steps[0]["frame"], "{place}");
    assert_eq!(place["confidence"], 0.5);
    assert!(place["before_grasp"].is_null(), "{place}");
}

#[test]
fn a_place_found_nowhere_is_still_abandoned() {
    let (summary, events) = run_with(&HiddenWhileHeld::new(0.0, 0.0), "cloth_hat", 16);
    assert_eq!(summary.outcome, RunOutcome::Failed);
    let places: Vec<&Value> = events.iter().filter(|e| e["event"] == "step" && e["prompt"] == "place").collect();
    assert!(!places.is_empty());
    for p in places {
        assert_eq!(p["decision"], "abandon_plan", "{p}");
        assert!(p["before_grasp"].is_null(), "no better grounding, no switch: {p}");
        assert_ne!(p["frame"], 0, "grounded on the frame of now: {p}");
    }
}

/// An executor whose first calls answer `outcomes` in turn, and every later one done: the
/// recoveries of the simulated cell's executor (a missed grasp, a drag) without a cell.
struct Answers(std::collections::VecDeque<StepOutcome>);

impl StepExecutor for Answers {
    fn name(&self) -> &str {
        "answers"
    }
    fn execute(&mut self, _ctx: &StepContext<'_>) -> Result<StepOutcome, ExecError> {
        Ok(self.0.pop_front().unwrap_or(StepOutcome::Done { detail: Value::Null }))
    }
}

/// The pants' strategy (its waist grasp retried once) run with the executor answering
/// `outcomes` first, every grounding confident.
fn pants_answered(outcomes: Vec<StepOutcome>) -> (RunSummary, Vec<Value>) {
    let strategy = StrategySource::Embedded.load("pants").unwrap();
    let plugin = HiddenWhileHeld::new(0.9, 0.9);
    let mut frames = StaticFrames::new(Frame::rgb_only(0, image::RgbImage::new(16, 16)));
    let mut rec = RunRecorder::in_memory();
    let summary = Planner::new(&plugin).run(&strategy, &mut frames, &mut Answers(outcomes.into()), &mut rec).unwrap();
    (summary, rec.events().to_vec())
}

#[test]
fn a_step_whose_object_was_moved_has_its_retries_again() {
    let missed = || StepOutcome::Infeasible { reason: "grasp missed".into(), detail: Value::Null };
    let moved = || StepOutcome::Moved { reason: "recovery: dragged it 0.08 m towards the arms".into() };
    let executed = |events: &[Value]| -> Vec<String> {
        events
            .iter()
            .filter(|e| e["event"] == "step_executed" && e["step"] == "grasp_waist")
            .map(|e| e["decision"].as_str().unwrap_or(e["outcome"].as_str().unwrap()).to_owned())
            .collect()
    };
    // Missed, then out of reach and dragged once the retry was spent: the grasp of the moved
    // object is tried twice again, as on the object where it first lay.
    let (summary, events) = pants_answered(vec![missed(), moved(), missed()]);
    assert_eq!(summary.outcome, RunOutcome::Succeeded, "{:?}", summary.reason);
    assert_eq!(executed(&events), ["retry", "reground", "retry", "done"]);
    let drag = events.iter().find(|e| e["outcome"] == "reground").unwrap();
    assert_eq!(drag["retries"], "afresh", "{drag}");
    // Afresh, not without end: two misses after the move spend the step's tries again.
    let (summary, events) = pants_answered(vec![missed(), moved(), missed(), missed()]);
    assert_eq!(summary.outcome, RunOutcome::Failed);
    assert_eq!(executed(&events), ["retry", "reground", "retry", "abandon_plan"]);
    // A re-grounding an operator asked for is not a retry, but gives no tries back either.
    let operator = StepOutcome::Reground { reason: "operator asked to re-ground".into() };
    let (summary, events) = pants_answered(vec![missed(), operator, missed()]);
    assert_eq!(summary.outcome, RunOutcome::Failed);
    assert_eq!(executed(&events), ["retry", "reground", "abandon_plan"]);
}

/// An executor that does every step and measures the object covering `after` in turn of its
/// footprint at the start on each frame a completed plan is checked on. It counts how often
/// it laid the object flat.
struct Folding {
    after: std::cell::RefCell<std::collections::VecDeque<f64>>,
    flattened: u32,
    can_undo: bool,
}

impl Folding {
    fn new(after: &[f64]) -> Self {
        Self { after: std::cell::RefCell::new(after.iter().copied().collect()), flattened: 0, can_undo: true }
    }
}

impl StepExecutor for Folding {
    fn name(&self) -> &str {
        "folding"
    }
    fn execute(&mut self, _ctx: &StepContext<'_>) -> Result<StepOutcome, ExecError> {
        Ok(StepOutcome::Done { detail: Value::Null })
    }
    fn undoes_misfolds(&self) -> bool {
        self.can_undo
    }
    fn coverage(&self, start: &Frame, _now: &Frame) -> Option<f64> {
        assert_eq!(start.id, 0, "measured against the first frame of the run");
        self.after.borrow_mut().pop_front()
    }
    fn undo_misfold(&mut self, _frame: &Frame, _plan: &agdo_core::strategy::Plan, _: &str) -> Result<Value, ExecError> {
        self.flattened += 1;
        Ok(serde_json::json!({"laid": "flat"}))
    }
}

/// Frames of a camera whose noise makes every frame differ from the others, or of a still
/// picture (the same image every time).
struct Camera {
    frames: StaticFrames,
    live: bool,
}

impl Camera {
    fn new(live: bool) -> Self {
        Self { frames: StaticFrames::new(Frame::rgb_only(0, image::RgbImage::new(16, 16))), live }
    }
}

impl FrameSource for Camera {
    fn next_frame(&mut self, request: &FrameRequest) -> Result<Frame, FrameError> {
        let mut frame = self.frames.next_frame(request)?;
        if self.live {
            frame.rgb.put_pixel(0, 0, image::Rgb([(frame.id % 251) as u8 + 1, 0, 0]));
        }
        Ok(frame)
    }
}

/// The pants (goal: at most 0.4 of the footprint at the start) with the executor `ex`, on
/// frames of a live camera.
fn pants_folded(ex: &mut Folding) -> (RunSummary, Vec<Value>) {
    pants_folded_on(ex, Camera::new(true))
}

fn pants_folded_on(ex: &mut Folding, mut frames: Camera) -> (RunSummary, Vec<Value>) {
    let strategy = StrategySource::Embedded.load("pants").unwrap();
    let plugin = HiddenWhileHeld::new(0.9, 0.9);
    let mut rec = RunRecorder::in_memory();
    let summary = Planner::new(&plugin).run(&strategy, &mut frames, ex, &mut rec).unwrap();
    (summary, rec.events().to_vec())
}

fn checks(events: &[Value]) -> Vec<(String, f64)> {
    events
        .iter()
        .filter(|e| e["event"] == "plan_checked")
        .map(|e| (e["outcome"].as_str().unwrap().to_owned(), e["coverage"].as_f64().unwrap()))
        .collect()
}

#[test]
fn a_misfold_is_laid_flat_and_its_plan_run_once_more() {
    // Folded as planned: checked once, nothing undone.
    let mut ex = Folding::new(&[0.26]);
    let (summary, events) = pants_folded(&mut ex);
    assert_eq!(summary.outcome, RunOutcome::Succeeded, "{:?}", summary.reason);
    assert_eq!(checks(&events), [("as_folded".to_owned(), 0.26)]);
    assert_eq!(ex.flattened, 0);
    // Just above the goal's 0.4, within what the camera's measure strays by: not undone.
    let mut ex = Folding::new(&[0.43]);
    let (summary, _) = pants_folded(&mut ex);
    assert_eq!((summary.outcome, ex.flattened), (RunOutcome::Succeeded, 0));
    // A fold that slid back covers 0.55 of the start: laid flat, the plan runs again from its
    // first step, and the second fold comes out.
    let mut ex = Folding::new(&[0.55, 0.27]);
    let (summary, events) = pants_folded(&mut ex);
    assert_eq!(summary.outcome, RunOutcome::Succeeded, "{:?}", summary.reason);
    assert_eq!(checks(&events), [("misfolded".to_owned(), 0.55), ("as_folded".to_owned(), 0.27)]);
    assert_eq!(ex.flattened, 1);
    let undone = events.iter().position(|e| e["event"] == "misfold_undone").unwrap();
    let again = &events[undone + 1];
    assert_eq!((&again["event"], &again["after"]), (&Value::from("plan_started"), &Value::from("misfold_undone")));
    let grasps = events.iter().filter(|e| e["event"] == "step_executed" && e["step"] == "grasp_waist").count();
    assert_eq!(grasps, 2, "the plan ran from its first step again");
    // Misfolded twice: undone once only, then the run fails and says why.
    let mut ex = Folding::new(&[0.55, 0.6]);
    let (summary, events) = pants_folded(&mut ex);
    assert_eq!(summary.outcome, RunOutcome::Failed);
    assert_eq!(ex.flattened, 1);
    assert_eq!(checks(&events)[1].0, "misfolded_again");
    let reason = summary.reason.unwrap();
    assert!(reason.starts_with("misfold: after plan `waist_then_legs`"), "{reason}");
    assert!(
        reason.contains("0.600") && reason.contains("above 0.450") && reason.contains("after 1 undone"),
        "{reason}"
    );
}

#[test]
fn a_plan_is_not_checked_where_nothing_could_undo_a_misfold() {
    // An executor that cannot lay the object flat, or measures no footprint, leaves the plan
    // as done: the run's goal measures judge it.
    let mut ex = Folding { can_undo: false, ..Folding::new(&[0.9]) };
    let (summary, events) = pants_folded(&mut ex);
    assert_eq!(summary.outcome, RunOutcome::Succeeded);
    assert!(checks(&events).is_empty());
    // A still picture (each frame the first to the pixel) shows nothing the arms did.
    let mut ex = Folding::new(&[0.9]);
    let (summary, events) = pants_folded_on(&mut ex, Camera::new(false));
    assert_eq!((summary.outcome, ex.flattened), (RunOutcome::Succeeded, 0));
    assert!(checks(&events).is_empty());
    let mut ex = Folding::new(&[]);
    let (summary, events) = pants_folded(&mut ex);
    assert_eq!(summary.outcome, RunOutcome::Succeeded);
    let check = events.iter().find(|e| e["event"] == "plan_checked").unwrap();
    assert_eq!(check["outcome"], "not_checked", "{check}");
    // A strategy whose goal bounds no footprint (the hat is hung) is not checked.
    let strategy = StrategySource::Embedded.load("hat").unwrap();
    let plugin = HiddenWhileHeld::new(0.9, 0.9);
    let mut frames = Camera::new(true);
    let mut rec = RunRecorder::in_memory();
    let mut ex = Folding::new(&[0.9]);
    let summary = Planner::new(&plugin).run(&strategy, &mut frames, &mut ex, &mut rec).unwrap();
    assert_eq!(summary.outcome, RunOutcome::Succeeded, "{:?}", summary.reason);
    assert!(rec.events().iter().all(|e| e["event"] != "plan_checked"));
}
