//! Turns a grounded step into arm motion: the grasp plan (Clarabel, in core), the command
//! sequence of the step's action (approach, descend, grasp or release, lift, move, place,
//! retreat; both arms in step for bimanual steps), its safety check, and its execution over
//! the command plane; every command carries the provenance of the decision behind it.

use super::link::RobotLink;
use agdo_core::geometry::{Calibration, PerArm};
use agdo_core::grasp::{self, ArmGrasp, GraspParams, GraspPlan, GraspRequest};
use agdo_core::overlay::{self, Marker, MarkerShape};
use agdo_core::planner::{ExecError, StepContext, StepExecutor, StepOutcome};
use agdo_core::strategy::{Action as StepAction, Arms};
use agdo_core::{Arm, StepId};
use agdo_robots::{Action, Command, CommandId, Dynamics, Pose, Reference, SafetyEnvelope};
use nalgebra::Point3;
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// What the operator chose at a `--confirm` pause.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Confirmation {
    Approve,
    Reground,
    Skip,
    Abort,
}

/// Asks the operator about a planned step: (step id, overlay path, summary) -> choice.
pub type ConfirmFn = Box<dyn FnMut(&str, &std::path::Path, &str) -> Confirmation>;

/// Gripper and motion constants of the organizing actions.
const OPEN_WIDTH: f64 = 0.08;
const GRIPPER_SPEED: f64 = 0.1;
const GRASP_FORCE: f64 = 20.0;
const DYNAMICS: f64 = 0.2;

/// The executor of `agdo organize`.
pub struct OrganizeExecutor<'a> {
    pub calibration: &'a Calibration,
    /// `{"file": .., "sha256": ..}` of the calibration, for provenance.
    pub calibration_ref: Value,
    pub params: GraspParams,
    pub envelope: SafetyEnvelope,
    /// `None` for a dry run: plan and check everything, send nothing.
    pub link: Option<&'a RobotLink>,
    pub run_dir: PathBuf,
    pub confirm: Option<ConfirmFn>,
    tcp: PerArm<[f64; 3]>,
    held: BTreeMap<StepId, Vec<Arm>>,
    next_id: u64,
    run_tag: String,
    /// Commands planned (and, unless dry, sent) so far.
    pub commands_planned: u64,
}

/// One planned command with its phase name.
struct Planned {
    arm: Arm,
    phase: &'static str,
    action: Action,
}

impl<'a> OrganizeExecutor<'a> {
    pub fn new(
        calibration: &'a Calibration,
        calibration_ref: Value,
        params: GraspParams,
        envelope: SafetyEnvelope,
        link: Option<&'a RobotLink>,
        run_dir: PathBuf,
        run_tag: String,
    ) -> Self {
        // Until a state stream says otherwise, the arms are at the FR3 start pose.
        let start = |arm: Arm| {
            link.and_then(|l| l.tcp_world(arm, calibration)).unwrap_or_else(|| {
                let p = calibration.world_from_base.get(arm) * Point3::new(0.307, 0.0, 0.487);
                [p.x, p.y, p.z]
            })
        };
        let tcp = PerArm { left: start(Arm::Left), right: start(Arm::Right) };
        Self {
            calibration,
            calibration_ref,
            params,
            envelope,
            link,
            run_dir,
            confirm: None,
            tcp,
            held: BTreeMap::new(),
            next_id: 1,
            run_tag,
            commands_planned: 0,
        }
    }

    /// The arms a step may use: those holding the cloth it continues, else its own.
    fn acting_arms(&self, ctx: &StepContext<'_>) -> Arms {
        if let Some(held) = ctx.step.continues.as_ref().and_then(|c| self.held.get(c)) {
            match held[..] {
                [Arm::Left] => return Arms::Left,
                [Arm::Right] => return Arms::Right,
                _ => {}
            }
        }
        ctx.step.arms
    }

    fn overlay(&self, ctx: &StepContext<'_>, plan: &GraspPlan) -> Option<String> {
        let mut img = overlay::heatmap_overlay(&ctx.frame.rgb, &ctx.grounding.heatmap, 0.55);
        let sx = f64::from(img.width()) / ctx.grounding.heatmap.width().max(1) as f64;
        let sy = f64::from(img.height()) / ctx.grounding.heatmap.height().max(1) as f64;
        let at = |p: [usize; 2]| [(p[0] as f64 + 0.5) * sx, (p[1] as f64 + 0.5) * sy];
        for c in &plan.candidates {
            let color = if c.dropped.is_some() { [120, 120, 120] } else { overlay::CANDIDATE_COLOR };
            overlay::draw_marker(&mut img, &Marker { pixel: at(c.pixel), color, shape: MarkerShape::Ring, size: 6 });
        }
        for (arm, g) in &plan.grasps {
            if let Some(c) = plan.candidates.get(g.candidate) {
                let color = if *arm == Arm::Left { overlay::LEFT_COLOR } else { overlay::RIGHT_COLOR };
                overlay::draw_marker(
                    &mut img,
                    &Marker { pixel: at(c.pixel), color, shape: MarkerShape::Cross, size: 8 },
                );
            }
        }
        let rel = format!("overlays/{}-{}.png", ctx.step.id, ctx.attempt);
        let path = self.run_dir.join(&rel);
        std::fs::create_dir_all(path.parent()?).ok()?;
        img.save(&path).ok()?;
        Some(rel)
    }

    fn command_id(&mut self, arm: Arm, step: &StepId, phase: &str) -> Result<CommandId, ExecError> {
        let id = format!("{}-{:04}-{arm}-{step}-{phase}", self.run_tag, self.next_id);
        self.next_id += 1;
        CommandId::new(id).map_err(|e| ExecError::new(format!("command id: {e}")))
    }

    /// The command phases of a step for the assigned arms, in order; each phase runs on all
    /// its arms at once.
    fn phases(&self, action: StepAction, grasps: &BTreeMap<Arm, ArmGrasp>) -> Vec<Vec<Planned>> {
        let dynamics = Dynamics::uniform(DYNAMICS);
        let pose = |p: [f64; 3], yaw: f64| Pose::top_down(p, yaw);
        let mv = |p: [f64; 3], yaw: f64| Action::MoveCartesian {
            pose: pose(p, yaw),
            reference: Reference::Absolute,
            dynamics,
            guards: Vec::new(),
        };
        let open = Action::GripperMove { width: OPEN_WIDTH, speed: GRIPPER_SPEED };
        let close = Action::GripperGrasp {
            width: 0.0,
            speed: GRIPPER_SPEED,
            force: GRASP_FORCE,
            epsilon_inner: 0.005,
            epsilon_outer: OPEN_WIDTH,
        };
        let each = |phase: &'static str, f: &dyn Fn(&ArmGrasp) -> Action| -> Vec<Planned> {
            grasps.iter().map(|(arm, g)| Planned { arm: *arm, phase, action: f(g) }).collect()
        };
        let approach = |g: &ArmGrasp| mv(g.approach, g.pose.yaw);
        let descend = |g: &ArmGrasp| mv(g.pose.position, g.pose.yaw);
        let retreat = |g: &ArmGrasp| mv(g.retreat, g.pose.yaw);
        let slide = |g: &ArmGrasp| {
            // Drag along the table towards the robot by 8 cm (base frame -x), at grasp height.
            let p = g.pose.position;
            mv([p[0] - 0.08, p[1], p[2]], g.pose.yaw)
        };
        match action {
            StepAction::Grasp => vec![
                each("open", &|_| open.clone()),
                each("approach", &approach),
                each("descend", &descend),
                each("grasp", &|_| close.clone()),
                each("lift", &retreat),
            ],
            StepAction::Place | StepAction::Hang | StepAction::Clip => vec![
                each("move", &approach),
                each("lower", &descend),
                each("release", &|_| open.clone()),
                each("retreat", &retreat),
            ],
            StepAction::Release => vec![each("release", &|_| open.clone()), each("retreat", &retreat)],
            StepAction::Pull => vec![
                each("open", &|_| open.clone()),
                each("approach", &approach),
                each("descend", &descend),
                each("grasp", &|_| close.clone()),
                each("pull", &slide),
                each("release", &|_| open.clone()),
                each("retreat", &retreat),
            ],
            StepAction::Roll => vec![
                each("open", &|_| open.clone()),
                each("approach", &approach),
                each("descend", &descend),
                each("grasp", &|_| close.clone()),
                each("roll", &slide),
                each("release", &|_| open.clone()),
                each("retreat", &retreat),
            ],
        }
    }
}

fn sha_ms(t: Instant) -> f64 {
    (t.elapsed().as_secs_f64() * 1e6).round() / 1e3
}

impl StepExecutor for OrganizeExecutor<'_> {
    fn name(&self) -> &str {
        match self.link {
            Some(l) => &l.description,
            None => "dry run (nothing sent)",
        }
    }

    fn execute(&mut self, ctx: &StepContext<'_>) -> Result<StepOutcome, ExecError> {
        let t_plan = Instant::now();
        let arms = self.acting_arms(ctx);
        let mut request = GraspRequest::for_step(
            ctx.step,
            &ctx.grounding.heatmap,
            ctx.frame,
            self.calibration,
            self.tcp,
            &self.params,
        );
        request.arms = arms;
        let plan = grasp::plan_step(&request).map_err(|e| ExecError::new(e.to_string()))?;
        let plan_ms = sha_ms(t_plan);
        let overlay = self.overlay(ctx, &plan);
        let candidates = serde_json::to_value(&plan.candidates).unwrap_or(Value::Null);
        if !plan.solution.is_solved() {
            let reason = format!("{:?}: {}", plan.status, plan.solution.explanation());
            return Ok(StepOutcome::Infeasible {
                reason,
                detail: json!({"overlay": overlay, "candidates": candidates, "solution": plan.solution,
                               "timings_ms": {"grasp_plan": plan_ms}}),
            });
        }
        // Per-arm provenance of the decision behind every command.
        let mut grasps_json = serde_json::Map::new();
        for (arm, g) in &plan.grasps {
            let c = plan.candidates.get(g.candidate);
            grasps_json.insert(
                arm.to_string(),
                json!({
                    "candidate": g.candidate,
                    "pixel": c.map(|c| c.pixel),
                    "depth_pixel": c.map(|c| c.depth_pixel),
                    "depth_m": c.and_then(|c| c.depth.as_ref().map(|d| d.metres)),
                    "point_camera": c.and_then(|c| c.point_camera),
                    "point_world": g.point_world,
                    "pose_base": g.pose,
                    "approach_base": g.approach,
                    "retreat_base": g.retreat,
                }),
            );
        }
        if let Some(confirm) = self.confirm.as_mut() {
            let summary = format!(
                "step {} ({}): {}",
                ctx.step.id,
                ctx.step.prompt,
                grasps_json
                    .iter()
                    .map(|(a, g)| format!("{a} arm at pixel {}", g["pixel"]))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            let path = overlay.as_ref().map(|o| self.run_dir.join(o)).unwrap_or_default();
            match confirm(ctx.step.id.as_str(), &path, &summary) {
                Confirmation::Approve => {}
                Confirmation::Reground => {
                    return Ok(StepOutcome::Reground { reason: "operator asked to re-ground".into() });
                }
                Confirmation::Skip => return Ok(StepOutcome::Skipped { reason: "operator skipped the step".into() }),
                Confirmation::Abort => return Err(ExecError::new("operator aborted the run")),
            }
        }
        // Every command of the step is built and checked against the safety envelope before
        // the first one is sent: a step the arms cannot do is infeasible, not half done.
        let mut commands = Vec::new();
        let mut batches: Vec<Vec<(Arm, Action)>> = Vec::new();
        for phase in self.phases(ctx.step.action, &plan.grasps) {
            let mut batch = Vec::new();
            for p in phase {
                let id = self.command_id(p.arm, &ctx.step.id, p.phase)?;
                let cmd = Command {
                    command_id: id.clone(),
                    arm: p.arm,
                    issued_at_ms: 0,
                    deadline_ms: u64::MAX,
                    action: p.action,
                    planner: None,
                };
                if let Err(refusal) = self.envelope.check(&cmd) {
                    return Ok(StepOutcome::Infeasible {
                        reason: format!("{} arm, {} motion: refused by the safety envelope: {refusal}", p.arm, p.phase),
                        detail: json!({"overlay": overlay, "grasps": grasps_json, "candidates": candidates,
                                       "solution": plan.solution, "refused": cmd, "timings_ms": {"grasp_plan": plan_ms}}),
                    });
                }
                let g = &grasps_json[p.arm.as_str()];
                commands.push(json!({
                    "command_id": id.to_string(), "arm": p.arm, "phase": p.phase, "kind": cmd.action.name(),
                    "action": cmd.action, "outcome": "not_sent",
                    "provenance": {
                        "step": ctx.step.id, "prompt": ctx.step.prompt, "plugin": ctx.plugin,
                        "weights_hash": ctx.weights_hash, "heatmap_file": ctx.heatmap_file,
                        "frame": ctx.frame.id, "peak_pixel": g["pixel"], "depth_m": g["depth_m"],
                        "point_world": g["point_world"], "calibration": self.calibration_ref,
                        "solver_status": plan.status, "solver": plan.solution.solver,
                        "timings_ms": plan.timings_ms,
                    },
                }));
                batch.push((p.arm, cmd.action));
            }
            batches.push(batch);
        }
        self.commands_planned += commands.len() as u64;
        let t_exec = Instant::now();
        if let Some(link) = self.link {
            let mut start = 0;
            for batch in batches {
                let n = batch.len();
                let results = link
                    .execute_parallel(batch, Duration::from_secs(30))
                    .map_err(|e| ExecError::new(format!("step `{}`: {e:#}", ctx.step.id)))?;
                // Every outcome of the batch is recorded before a failure ends the step.
                let mut failed = None;
                for (i, (arm, r)) in results.into_iter().enumerate() {
                    match r {
                        Ok(outcome) => {
                            commands[start + i]["outcome"] = json!(outcome.event.status);
                            commands[start + i]["elapsed_ms"] = json!(outcome.elapsed.as_secs_f64() * 1e3);
                        }
                        Err(e) => {
                            let status = e.status().map(|s| format!("{s:?}").to_lowercase());
                            commands[start + i]["outcome"] = json!(status.unwrap_or_else(|| "failed".into()));
                            failed.get_or_insert((arm, e));
                        }
                    }
                }
                if let Some((arm, e)) = failed {
                    return Err(ExecError::with_detail(
                        format!("step `{}`, {arm} arm: {e}", ctx.step.id),
                        json!({"overlay": overlay, "grasps": grasps_json, "commands": commands}),
                    ));
                }
                start += n;
            }
        }
        // Where the arms are now, and who holds what.
        for (arm, g) in &plan.grasps {
            let retreat = self.calibration.world_from_base.get(*arm) * Point3::from(g.retreat);
            let p = self
                .link
                .and_then(|l| l.tcp_world(*arm, self.calibration))
                .unwrap_or([retreat.x, retreat.y, retreat.z]);
            match arm {
                Arm::Left => self.tcp.left = p,
                Arm::Right => self.tcp.right = p,
            }
        }
        if let Some(c) = &ctx.step.continues {
            self.held.remove(c);
        }
        if matches!(ctx.step.action, StepAction::Grasp) {
            self.held.insert(ctx.step.id.clone(), plan.grasps.keys().copied().collect());
        }
        Ok(StepOutcome::Done {
            detail: json!({
                "overlay": overlay, "grasps": grasps_json, "candidates": candidates,
                "solver_status": plan.status, "solution": plan.solution,
                "commands": commands, "dry_run": self.link.is_none(),
                "timings_ms": {"grasp_plan": plan_ms, "motion": sha_ms(t_exec), "grasp": plan.timings_ms},
            }),
        })
    }

    fn plan_abandoned(&mut self, plan: &agdo_core::strategy::Plan, _reason: &str) -> Result<Value, ExecError> {
        // Arms still holding cloth of this plan open where they are and rise.
        let holding: Vec<Arm> = plan
            .steps
            .iter()
            .filter_map(|s| self.held.remove(&s.id))
            .flatten()
            .collect::<std::collections::BTreeSet<Arm>>()
            .into_iter()
            .collect();
        if holding.is_empty() {
            return Ok(Value::Null);
        }
        let open = Action::GripperMove { width: OPEN_WIDTH, speed: GRIPPER_SPEED };
        let up = Action::MoveCartesian {
            pose: Pose::translation([0.0, 0.0, self.params.retreat_height]),
            reference: Reference::Relative,
            dynamics: Dynamics::uniform(DYNAMICS),
            guards: Vec::new(),
        };
        let mut sent = Vec::new();
        for action in [open, up] {
            let batch: Vec<(Arm, Action)> = holding.iter().map(|a| (*a, action.clone())).collect();
            self.commands_planned += batch.len() as u64;
            sent.extend(batch.iter().map(|(a, act)| json!({"arm": a, "kind": act.name(), "phase": "put_down"})));
            if let Some(link) = self.link {
                for (arm, r) in link
                    .execute_parallel(batch, Duration::from_secs(30))
                    .map_err(|e| ExecError::new(format!("{e:#}")))?
                {
                    r.map_err(|e| ExecError::new(format!("{arm} arm: {e}")))?;
                }
            }
        }
        Ok(json!({"released": holding, "commands": sent}))
    }

    fn stop_all(&mut self, reason: &str) {
        if let Some(link) = self.link {
            tracing::warn!(%reason, "stopping both arms");
            link.stop_all();
        }
    }
}
