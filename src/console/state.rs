//! What the console shows of a run, rebuilt from the run record as it is written: the plans
//! and their steps with each step's state (pending, grounding, awaiting confirmation, moving,
//! done, retried, skipped, failed), the grounding and grasp plan of each step (confidence,
//! overlay, chosen grasp points, solver verdict or infeasibility explanation), the frames
//! before and after a step when the world reports them, the stops, the score and the outcome.

use serde_json::{Map, Value, json};
use std::time::Instant;

/// Step states as the page names them.
pub const PENDING: &str = "pending";
pub const GROUNDING: &str = "grounding";
pub const AWAITING: &str = "awaiting_confirmation";
pub const MOVING: &str = "moving";
pub const DONE: &str = "done";
pub const RETRIED: &str = "retried";
pub const SKIPPED: &str = "skipped";
pub const FAILED: &str = "failed";

/// How the run was started, for the page's header (the command that runs it fills it in:
/// the console knows nothing of the commands).
#[derive(Debug, Clone, Default)]
pub struct RunInfo {
    pub category: String,
    pub plugin: String,
    pub robot: String,
    /// `frame directory <path>` or `camera key <key>`.
    pub source: String,
    pub confirm: bool,
    pub dry_run: bool,
}

/// One step of the view.
#[derive(Debug, Clone)]
struct StepView {
    id: String,
    plan: String,
    prompt: String,
    state: &'static str,
    attempts: u32,
    fields: Map<String, Value>,
}

/// The console's picture of the current run.
#[derive(Debug, Default)]
pub struct RunView {
    /// Increases with every run the console shows (`agdo demo` runs several).
    pub run: u64,
    info: RunInfo,
    plans: Value,
    plan_states: Vec<(String, &'static str)>,
    steps: Vec<StepView>,
    plan: Option<String>,
    state: &'static str,
    gate: Option<Value>,
    log: Vec<Value>,
    stops: Vec<Value>,
    scored: Option<Value>,
    outcome: Option<Value>,
    report: Option<String>,
    last_frame: Option<(u64, Instant)>,
    last_grounding: Option<(f64, Instant)>,
    failure: Option<String>,
}

const LOG_LINES: usize = 60;

fn one_line(e: &Value) -> String {
    let kind = e["event"].as_str().unwrap_or("?");
    let s = |k: &str| e[k].as_str().map(str::to_owned);
    match kind {
        "step" => format!(
            "{} ({}) attempt {}: confidence {} -> {}{}",
            e["step"].as_str().unwrap_or("?"),
            e["prompt"].as_str().unwrap_or("?"),
            e["attempt"],
            e["confidence"],
            e["decision"].as_str().unwrap_or("?"),
            s("reason").map(|r| format!(" ({r})")).unwrap_or_default()
        ),
        "step_executed" => format!(
            "{}: {}{}",
            e["step"].as_str().unwrap_or("?"),
            e["outcome"].as_str().unwrap_or("?"),
            s("reason").map(|r| format!(" ({r})")).unwrap_or_default()
        ),
        "plan_started" | "plan_completed" => format!("{kind} {}", e["plan"].as_str().unwrap_or("?")),
        "plan_abandoned" => format!("plan {} abandoned: {}", e["plan"].as_str().unwrap_or("?"), e["reason"]),
        "run_finished" => format!(
            "run {}{}",
            e["outcome"].as_str().unwrap_or("?"),
            s("reason").map(|r| format!(": {r}")).unwrap_or_default()
        ),
        "operator_stop" => format!("stop from the {}", e["source"].as_str().unwrap_or("?")),
        "arms_stopped" => format!(
            "arms stopped: {} (sent {} ms after the click)",
            e["arms"].as_str().unwrap_or("?"),
            e["timings_ms"]["sent_after_click"]
        ),
        _ => kind.to_owned(),
    }
}

impl RunView {
    /// Start showing a new run of `plans` (the strategy's plans, serialised).
    pub fn begin(&mut self, info: RunInfo, plans: Value) {
        let run = self.run + 1;
        *self = RunView { run, info, state: "starting", ..Default::default() };
        for plan in plans.as_array().into_iter().flatten() {
            let plan_id = plan["id"].as_str().unwrap_or_default().to_owned();
            self.plan_states.push((plan_id.clone(), PENDING));
            for step in plan["steps"].as_array().into_iter().flatten() {
                self.steps.push(StepView {
                    id: step["id"].as_str().unwrap_or_default().to_owned(),
                    plan: plan_id.clone(),
                    prompt: step["prompt"].as_str().unwrap_or_default().to_owned(),
                    state: PENDING,
                    attempts: 0,
                    fields: Map::new(),
                });
            }
        }
        self.plans = plans;
    }

    fn step_mut(&mut self, id: &str) -> Option<&mut StepView> {
        self.steps.iter_mut().find(|s| s.id == id)
    }

    fn set_plan_state(&mut self, plan: &str, state: &'static str) {
        if let Some(p) = self.plan_states.iter_mut().find(|(id, _)| id == plan) {
            p.1 = state;
        }
    }

    /// The next pending step of the current plan starts grounding.
    fn next_grounding(&mut self) {
        let Some(plan) = self.plan.clone() else { return };
        if let Some(s) = self.steps.iter_mut().find(|s| s.plan == plan && s.state == PENDING) {
            s.state = GROUNDING;
        }
    }

    /// Take in one recorded event.
    pub fn apply(&mut self, e: &Value) {
        let kind = e["event"].as_str().unwrap_or_default();
        let step_id = e["step"].as_str().unwrap_or_default().to_owned();
        match kind {
            "run_started" => self.state = "running",
            "plan_started" => {
                let plan = e["plan"].as_str().unwrap_or_default().to_owned();
                self.set_plan_state(&plan, "active");
                self.plan = Some(plan);
                self.next_grounding();
            }
            "step" => {
                if let Some(frame) = e["frame"].as_u64() {
                    self.last_frame = Some((frame, Instant::now()));
                }
                if let Some(c) = e["confidence"].as_f64() {
                    self.last_grounding = Some((c, Instant::now()));
                }
                let confirm = self.info.confirm;
                let dry = self.info.dry_run;
                let Some(s) = self.step_mut(&step_id) else { return };
                s.attempts = s.attempts.max(e["attempt"].as_u64().unwrap_or(0) as u32 + 1);
                for k in ["confidence", "min_confidence", "frame", "heatmap_file", "attempt", "decision"] {
                    s.fields.insert(k.into(), e[k].clone());
                }
                match e["decision"].as_str() {
                    // Before the motion the grasp is planned (and with --confirm, asked about).
                    Some("proceed") if !confirm && !dry => s.state = MOVING,
                    Some("proceed") => {}
                    Some("retry") => {
                        s.state = RETRIED;
                        s.fields.insert("reason".into(), e["reason"].clone());
                    }
                    Some("skip") => {
                        s.state = SKIPPED;
                        s.fields.insert("reason".into(), e["reason"].clone());
                        self.next_grounding();
                    }
                    Some("abandon_plan") => {
                        s.state = FAILED;
                        s.fields.insert("reason".into(), e["reason"].clone());
                    }
                    _ => {}
                }
            }
            "step_executed" => {
                self.gate = None;
                if self.state == AWAITING {
                    self.state = "running";
                }
                let outcome = e["outcome"].as_str().unwrap_or_default().to_owned();
                let Some(s) = self.step_mut(&step_id) else { return };
                let detail = &e["detail"];
                for k in ["overlay", "grasps", "candidates", "solver_status", "solution", "frames", "dry_run"] {
                    if !detail[k].is_null() {
                        s.fields.insert(k.into(), detail[k].clone());
                    }
                }
                if let Some(cmds) = detail["commands"].as_array() {
                    s.fields.insert("commands".into(), json!(cmds.len()));
                }
                s.fields.insert("outcome".into(), json!(outcome));
                s.fields.insert("reason".into(), e["reason"].clone());
                match outcome.as_str() {
                    "done" => {
                        s.state = DONE;
                        self.next_grounding();
                    }
                    "infeasible" => match e["decision"].as_str() {
                        Some("retry") => s.state = RETRIED,
                        Some("skip") => {
                            s.state = SKIPPED;
                            self.next_grounding();
                        }
                        _ => s.state = FAILED,
                    },
                    "reground" => s.state = GROUNDING,
                    "skipped" => {
                        s.state = SKIPPED;
                        self.next_grounding();
                    }
                    _ => s.state = FAILED,
                }
            }
            "plan_completed" => {
                let plan = e["plan"].as_str().unwrap_or_default().to_owned();
                self.set_plan_state(&plan, "completed");
            }
            "plan_abandoned" => {
                let plan = e["plan"].as_str().unwrap_or_default().to_owned();
                self.set_plan_state(&plan, "abandoned");
                for s in self.steps.iter_mut().filter(|s| s.plan == plan && s.state == GROUNDING) {
                    s.state = PENDING;
                }
            }
            "run_finished" => {
                self.gate = None;
                let outcome = e["outcome"].as_str().unwrap_or("failed");
                self.state = if outcome == "succeeded" { "succeeded" } else { "failed" };
                // A step still grounding or moving when the run failed failed with it.
                for s in self.steps.iter_mut().filter(|s| matches!(s.state, GROUNDING | MOVING | AWAITING)) {
                    s.state = FAILED;
                    s.fields.entry("reason").or_insert_with(|| e["reason"].clone());
                }
                if let Some(plan) = e["plan"].as_str()
                    && outcome != "succeeded"
                {
                    let plan = plan.to_owned();
                    self.set_plan_state(&plan, "failed");
                }
                self.failure = e["reason"].as_str().map(str::to_owned);
                self.outcome = Some(json!({"outcome": outcome, "plan": e["plan"], "reason": e["reason"]}));
            }
            "operator_stop" => self.stops.push(e.clone()),
            "scored" => self.scored = Some(e.clone()),
            _ => {}
        }
        self.log.push(json!({"seq": e["seq"], "event": kind, "text": one_line(e)}));
        if self.log.len() > LOG_LINES {
            self.log.remove(0);
        }
    }

    /// A step's motion awaits the operator; `summary` and `overlay` as the terminal shows them.
    pub fn open_gate(&mut self, step: &str, overlay: Option<String>, summary: &str) {
        let plan = self.plan.clone();
        if let Some(s) = self.step_mut(step) {
            s.state = AWAITING;
            if overlay.is_some() {
                s.fields.insert("overlay".into(), json!(overlay));
            }
        }
        self.state = AWAITING;
        self.gate = Some(json!({"step": step, "plan": plan, "overlay": overlay, "summary": summary}));
    }

    /// The operator answered the gate.
    pub fn close_gate(&mut self, step: &str, answer: &str, by: &str) {
        self.gate = None;
        self.state = "running";
        let dry = self.info.dry_run;
        if let Some(s) = self.step_mut(step) {
            s.fields.insert("answer".into(), json!({"choice": answer, "by": by}));
            if answer == "approve" && !dry {
                s.state = MOVING;
            }
        }
    }

    /// The run is over and its report written.
    pub fn finish(&mut self, report: &str) {
        self.report = Some(report.to_owned());
    }

    /// The step awaiting the operator, if any.
    pub fn gate_step(&self) -> Option<String> {
        self.gate.as_ref().and_then(|g| g["step"].as_str().map(str::to_owned))
    }

    /// A stop was asked for: shown at once, before the record has it.
    pub fn stopping(&mut self) {
        if !matches!(self.state, "succeeded" | "failed") {
            self.state = "stopping";
        }
    }

    /// The snapshot of `GET /api/run` (without the arms, which the server adds).
    pub fn snapshot(&self) -> Value {
        let age = |t: &Instant| (t.elapsed().as_secs_f64() * 10.0).round() / 10.0;
        let steps: Vec<Value> = self
            .steps
            .iter()
            .map(|s| {
                let mut m = s.fields.clone();
                m.insert("id".into(), json!(s.id));
                m.insert("plan".into(), json!(s.plan));
                m.insert("prompt".into(), json!(s.prompt));
                m.insert("state".into(), json!(s.state));
                m.insert("attempts".into(), json!(s.attempts));
                Value::Object(m)
            })
            .collect();
        let current = self
            .steps
            .iter()
            .rev()
            .find(|s| matches!(s.state, GROUNDING | AWAITING | MOVING | RETRIED))
            .or_else(|| self.steps.iter().rev().find(|s| s.fields.contains_key("overlay")))
            .map(|s| s.id.clone());
        let grounding_failed = self.failure.as_deref().is_some_and(|f| f.contains("grounding") || f.contains("plugin"));
        let camera_failed = self.failure.as_deref().is_some_and(|f| f.contains("frame source"));
        json!({
            "run": self.run,
            "category": self.info.category,
            "plugin": self.info.plugin,
            "robot": self.info.robot,
            "source": self.info.source,
            "confirm": self.info.confirm,
            "dry_run": self.info.dry_run,
            "plan": self.plan,
            "state": self.state,
            "plans": self.plans,
            "plan_states": self.plan_states.iter().map(|(id, st)| json!({"id": id, "state": st})).collect::<Vec<_>>(),
            "steps": steps,
            "current": current,
            "gate": self.gate,
            "stops": self.stops,
            "scored": self.scored,
            "outcome": self.outcome,
            "report": self.report,
            "log": self.log,
            "live": {
                "camera": {"source": self.info.source, "failed": camera_failed,
                           "last_frame": self.last_frame.as_ref().map(|(id, _)| id),
                           "age_s": self.last_frame.as_ref().map(|(_, t)| age(t))},
                "grounding": {"plugin": self.info.plugin, "failed": grounding_failed,
                              "last_confidence": self.last_grounding.as_ref().map(|(c, _)| c),
                              "age_s": self.last_grounding.as_ref().map(|(_, t)| age(t))},
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn view(confirm: bool) -> RunView {
        let plans = json!([
            {"id": "a", "steps": [{"id": "s1", "prompt": "pull_out"}, {"id": "s2", "prompt": "place"}]},
            {"id": "b", "steps": [{"id": "t1", "prompt": "pick"}]},
        ]);
        let mut v = RunView::default();
        v.begin(RunInfo { confirm, ..Default::default() }, plans);
        v
    }

    fn states(v: &RunView) -> Vec<&'static str> {
        v.steps.iter().map(|s| s.state).collect()
    }

    #[test]
    fn steps_move_through_their_states_from_the_record() {
        let mut v = view(true);
        v.apply(&json!({"event": "run_started"}));
        v.apply(&json!({"event": "plan_started", "plan": "a"}));
        assert_eq!(states(&v), [GROUNDING, PENDING, PENDING]);
        v.apply(&json!({"event": "step", "step": "s1", "attempt": 0, "decision": "retry", "confidence": 0.1}));
        assert_eq!(states(&v), [RETRIED, PENDING, PENDING]);
        v.apply(&json!({"event": "step", "step": "s1", "attempt": 1, "decision": "proceed", "confidence": 0.8}));
        v.open_gate("s1", Some("overlays/s1-1.png".into()), "step s1");
        assert_eq!(states(&v), [AWAITING, PENDING, PENDING]);
        assert_eq!(v.snapshot()["state"], AWAITING);
        v.close_gate("s1", "approve", "console");
        assert_eq!(states(&v), [MOVING, PENDING, PENDING]);
        v.apply(&json!({"event": "step_executed", "step": "s1", "outcome": "done",
                        "detail": {"overlay": "overlays/s1-1.png", "frames": {"before": 1, "after": 2}}}));
        assert_eq!(states(&v), [DONE, GROUNDING, PENDING]);
        v.apply(&json!({"event": "run_finished", "outcome": "failed", "plan": "a", "reason": "frame source: gone"}));
        assert_eq!(states(&v), [DONE, FAILED, PENDING]);
        let snap = v.snapshot();
        assert_eq!(snap["steps"][0]["frames"]["after"], 2);
        assert_eq!(snap["steps"][0]["attempts"], 2);
        assert_eq!(snap["live"]["camera"]["failed"], true);
        assert_eq!(snap["state"], "failed");
    }

    #[test]
    fn abandoned_plan_leaves_for_the_next_one() {
        let mut v = view(false);
        v.apply(&json!({"event": "plan_started", "plan": "a"}));
        v.apply(&json!({"event": "step", "step": "s1", "attempt": 0, "decision": "abandon_plan", "reason": "low"}));
        v.apply(&json!({"event": "plan_abandoned", "plan": "a", "reason": "low"}));
        v.apply(&json!({"event": "plan_started", "plan": "b"}));
        assert_eq!(states(&v), [FAILED, PENDING, GROUNDING]);
        v.apply(&json!({"event": "step", "step": "t1", "attempt": 0, "decision": "proceed"}));
        assert_eq!(states(&v), [FAILED, PENDING, MOVING], "without --confirm a proceeding step moves");
        let snap = v.snapshot();
        assert_eq!(snap["plan_states"][0]["state"], "abandoned");
        assert_eq!(snap["current"], "t1");
    }
}
