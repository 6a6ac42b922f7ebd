//! Turns a grounded step into arm motion: the grasp plan (Clarabel, in core), the command
//! stages of the step's action (`motions`: a guarded descent to contact and a grasp check for
//! every grasp, a fold along a half circle for a place of held cloth, a drape over a rail for a
//! hang, a pull, a roll, letting go and parking out of the camera's view), their safety check,
//! and their execution over the command plane; every command carries the provenance of the
//! decision behind it.
//!
//! Grasp verification: after the fingers close, each arm's reported gripper width must be at
//! least `grasp_min_width` (cloth is 1 to 3 mm thick per layer; fingers closed on nothing read
//! about 0). A miss is recorded, the arms open and park, and the step is infeasible: the
//! planner retries it on a new frame while retries remain, else takes the plan's alternative.
//! A step that continues held cloth first checks that the cloth is still held, so no place
//! motion ever runs with an empty gripper.

use super::link::RobotLink;
use super::motions::{Frames, MotionParams, RETREAT_WAYS, Stage, nearest_hook, nearest_rail, thread_yaw};
use agdo_core::geometry::{Calibration, PerArm};
use agdo_core::grasp::{self, ArmGrasp, GraspParams, GraspPlan, GraspRequest};
use agdo_core::overlay::{self, Marker, MarkerShape};
use agdo_core::planner::{ExecError, StepContext, StepExecutor, StepOutcome};
use agdo_core::strategy::{Action as StepAction, Arms};
use agdo_core::{Arm, Frame, StepId};
use agdo_plugins::heuristic::segment::Segmentation;
use agdo_robots::{Command, CommandId, SafetyEnvelope};
use nalgebra::Point3;
use serde_json::{Value, json};
use std::collections::{BTreeMap, BTreeSet};
use std::f64::consts::{FRAC_PI_2, PI, TAU};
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

/// The margin a drag towards the arms adds to how far the object lay out of reach, and the
/// longest drag (m).
const DRAG_MARGIN: f64 = 0.06;
const MAX_DRAG: f64 = 0.15;
/// Where a drag takes the object, in from its near edge (m): the edge itself first, then
/// farther in, where the edge lies too close to the arms' bases for the wrist.
const DRAG_INSETS: [f64; 3] = [0.02, 0.08, 0.15];
/// Within this distance of an arm's base (m, across the table), a top-down hand is beside
/// the base: the elbow folds to its limit before the wrist comes down there. A candidate the
/// arms cannot move to that lies so near is drawn away from the arms, not towards them,
/// until the object's near edge lies this far out from the bases.
const NEAR_BASE: f64 = 0.3;
/// Within this distance of an arm's base (m), a grasp is not taken for a fold across the
/// table that would lay it there. The place is grounded anew once the cloth is held, up to
/// several centimetres nearer the base than the mirror the grasp is checked against, and
/// there the elbow is at its limit: once holding, the arm could neither lay the cloth nor
/// let the object be drawn away. Refused up front, the recovery draws the object away first.
const NEAR_BASE_ACROSS: f64 = 0.27;
/// How far a fold may end short of its target, towards where the cloth was taken (m): within
/// the shift the assignment allows a region.
const PLACE_INSET: f64 = 0.03;
/// How far short a fold may end where its target lies too near the arm's base for a top-down
/// hand (m): a long garment's hem beside the bases is folded onto a little above it, as a
/// person folds a shirt in half short of its hem.
const NEAR_BASE_PLACE_INSET: f64 = 0.08;
/// How much further in on the object (towards its centre) a grasp tried again after a miss
/// comes down (m).
const MISS_SHIFT: f64 = 0.03;
/// How far from its grounded target a place may lay the cloth (m): the assignment may shift
/// a place's region this far to keep it within the arm's reach sphere, as the place's
/// motion may end up to [`NEAR_BASE_PLACE_INSET`] short of it.
const PLACE_REGION: f64 = 0.06;
/// The share of the way from a rolled tip to the object's far end that the tip travels.
const ROLL_SHARE: f64 = 0.6;

/// Table points of an object's cloth and of its holes.
type ClothAndHoles = (Vec<[f64; 2]>, Vec<[f64; 2]>);

/// How near a grasp a hole of the object must begin for the grasp to hold a loop's strand,
/// and how far round it the hole is looked at (m).
const LOOP_NEAR: f64 = 0.05;
const LOOP_REACH: f64 = 0.10;
/// The least share of the table points near a grasp that must be hole for a loop: a bag's
/// strap encloses 100 cm^2 and more, a mask's ear loop 10 to 20 cm^2; a speck of table seen
/// between two layers is no loop.
const LOOP_SHARE: f64 = 0.04;

/// Whether a grasp at `grasp` takes the strand of a loop, from where the object's cloth and
/// its holes lie on the table (the same sampling of the image): the direction the strand
/// runs there (a world angle), tangent to the hole it closes, across the way to its middle.
fn loop_strand(cloth: &[[f64; 2]], holes: &[[f64; 2]], grasp: [f64; 2]) -> Option<f64> {
    let dist = |q: &[f64; 2]| (q[0] - grasp[0]).hypot(q[1] - grasp[1]);
    let near: Vec<&[f64; 2]> = holes.iter().filter(|q| dist(q) <= LOOP_REACH).collect();
    let cloth_near = cloth.iter().filter(|q| dist(q) <= LOOP_REACH).count();
    let closest = near.iter().map(|q| dist(q)).fold(f64::INFINITY, f64::min);
    if closest > LOOP_NEAR || (near.len() as f64) < LOOP_SHARE * (near.len() + cloth_near) as f64 {
        return None;
    }
    let n = near.len() as f64;
    let (cx, cy) = near.iter().fold((0.0, 0.0), |(x, y), q| (x + q[0] / n, y + q[1] / n));
    Some((cy - grasp[1]).atan2(cx - grasp[0]) + std::f64::consts::FRAC_PI_2)
}

/// How far the table point `p` (world) lies from `arm`'s base, across the table.
fn from_base(calibration: &Calibration, arm: Arm, p: [f64; 2]) -> f64 {
    let b = calibration.world_from_base.get(arm).translation.vector;
    (p[0] - b.x).hypot(p[1] - b.y)
}

/// How far a drag recovery draws the object away from the arms, when it does so rather than
/// drag it towards them: no candidate lay out of reach (every violation is of a motion),
/// every candidate an arm could not move to lies beside the base of such an arm (within
/// [`NEAR_BASE`]), and so does the object's near edge (`near_edge`, world x; the arms face
/// +x). The answer is how far that edge lies short of `NEAR_BASE` out from the bases.
fn drags_away(
    calibration: &Calibration,
    candidates: &[grasp::CandidateRecord],
    violations: &[grasp::Violation],
    near_edge: f64,
) -> Option<f64> {
    let beside_base = |c: &grasp::CandidateRecord| {
        c.point_world
            .is_some_and(|p| c.unreachable.keys().any(|a| from_base(calibration, *a, [p[0], p[1]]) < NEAR_BASE))
    };
    let bases_x = [Arm::Left, Arm::Right].map(|a| calibration.world_from_base.get(a).translation.vector.x);
    let short = NEAR_BASE - (near_edge - bases_x[0].max(bases_x[1]));
    let mut blocked = candidates.iter().filter(|c| !c.unreachable.is_empty()).peekable();
    let away = blocked.peek().is_some()
        && blocked.all(beside_base)
        && short > 0.0
        && violations.iter().all(|v| v.constraint == "motion");
    away.then_some(short)
}

/// Where a roll lays the tip it took at `tip`. A roll is approximated by folding the tip over
/// onto the body, towards the object's far end: the tip travels `ROLL_SHARE` of its distance
/// to the point of the object (`outline`, on the table) farthest from it, a fold at 0.3 of the
/// length from the tip. On a straight object that is past its middle; on a bent one (a sock's
/// foot) it rolls the tip towards the cuff, where a fold towards the middle would lay the foot
/// back onto itself. Without an outline the far end is taken as far beyond `centre` as the
/// tip lies before it.
fn roll_target(outline: Option<&[[f64; 2]]>, tip: [f64; 2], centre: [f64; 2]) -> [f64; 2] {
    let d = |q: &[f64; 2]| (q[0] - tip[0]).hypot(q[1] - tip[1]);
    let end = outline
        .and_then(|o| o.iter().copied().max_by(|a, b| d(a).total_cmp(&d(b))))
        .unwrap_or([2.0 * centre[0] - tip[0], 2.0 * centre[1] - tip[1]]);
    [tip[0] + ROLL_SHARE * (end[0] - tip[0]), tip[1] + ROLL_SHARE * (end[1] - tip[1])]
}

/// A Franka Hand's fingertip: half its thickness along the closing line, with a margin (m).
const FINGERTIP_HALF: f64 = 0.005;
/// Half the width of the strip the pads sweep as they close, across the closing line (m).
const PAD_STRIP: f64 = 0.01;
/// How far from the grounded point a tip's pinch may move, and its grid step (m).
const PINCH_SEARCH: f64 = 0.03;
const PINCH_STEP: f64 = 0.005;

/// Where and at which closing direction (a world angle on the table) a hand opened to
/// `half_open` either side pinches the tip of the cloth `outline` (table points) nearest to
/// `grasp`: both fingertips come down on the table beside the cloth, so that the pads close
/// on every layer of a stack from the table up. A fingertip that lands on a stack stops the
/// guarded descent on its top, and the pads close on its upper layers only. `None` where no
/// such pinch lies within [`PINCH_SEARCH`] (the cloth is wider than the hand opens there).
fn tip_pinch(outline: &[[f64; 2]], grasp: [f64; 2], half_open: f64) -> Option<([f64; 2], f64)> {
    let dist = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).hypot(a[1] - b[1]);
    let near: Vec<[f64; 2]> =
        outline.iter().copied().filter(|q| dist(*q, grasp) <= PINCH_SEARCH + half_open + PAD_STRIP).collect();
    let reach = half_open + FINGERTIP_HALF;
    let clears = |p: [f64; 2], angle: f64| {
        let d = [angle.cos(), angle.sin()];
        near.iter().all(|q| {
            let r = [q[0] - p[0], q[1] - p[1]];
            let (along, across) = (r[0] * d[0] + r[1] * d[1], r[1] * d[0] - r[0] * d[1]);
            across.abs() > PAD_STRIP || along.abs() < half_open - FINGERTIP_HALF || along.abs() > reach
        })
    };
    let steps = (PINCH_SEARCH / PINCH_STEP).round() as i32;
    let mut offsets: Vec<(f64, [f64; 2])> = (-steps..=steps)
        .flat_map(|i| (-steps..=steps).map(move |j| [f64::from(i) * PINCH_STEP, f64::from(j) * PINCH_STEP]))
        .map(|o| (o[0].hypot(o[1]), o))
        .filter(|(r, _)| *r <= PINCH_SEARCH + 1e-9)
        .collect();
    offsets.sort_by(|a, b| a.0.total_cmp(&b.0));
    offsets.into_iter().find_map(|(_, o)| {
        let p = [grasp[0] + o[0], grasp[1] + o[1]];
        // The pads close on cloth: the point lies on it.
        if !near.iter().any(|q| dist(*q, p) <= PINCH_STEP) {
            return None;
        }
        (0..12).map(|k| PI * f64::from(k) / 12.0).find(|&a| clears(p, a)).map(|a| (p, a))
    })
}

/// The base-frame yaw at which `arm`'s fingers close along the world angle `closing` (at
/// yaw 0 they close along the base's y axis), within a half turn.
fn yaw_closing_along(calibration: &Calibration, arm: Arm, closing: f64) -> f64 {
    let d = calibration.world_dir_to_base(arm, nalgebra::Vector3::new(closing.cos(), closing.sin(), 0.0));
    agdo_core::grasp::lift::wrap_half_turn((-d.x).atan2(d.y))
}

/// How far past the object's trailing edge a pull draws it, and the longest pull (m).
const PULL_MARGIN: f64 = 0.03;
const MAX_PULL: f64 = 0.3;
/// Recovery drags (towards the arms or away from them) one step may make, and one run.
const MAX_STEP_DRAGS: u32 = 2;
const MAX_DRAGS: u32 = 4;

/// Laying a misfolded object flat: each hand takes one of two far-apart points of the
/// outline this far in from it (the first that the arms reach), ...
const FLATTEN_INSETS: [f64; 3] = [0.02, 0.05, 0.09];
/// ... lifts it this high above the table, so that the folded cloth hangs open under the
/// hands, each hand drawn this far outwards along the line between them to open it, ...
const FLATTEN_LIFT: f64 = 0.22;
const FLATTEN_STRETCH: f64 = 0.03;
/// ... and lays it down moving this far across that line as it lowers, so the cloth hanging
/// under the hands comes down beside them instead of in a heap.
const FLATTEN_LAY: f64 = 0.15;
/// The least share of a piece of the object on the frame a completed plan is checked on that
/// lies on the object's footprint at the start, for the piece to count as the object.
const FOOTPRINT_OVERLAP: f64 = 0.3;
/// Outline points the farthest pair is sought among (the outline is thinned to about this).
const FLATTEN_POINTS: usize = 600;

/// How long one command may take.
const COMMAND_TIMEOUT: Duration = Duration::from_secs(90);

/// Cloth an arm holds: where it took it (world), the yaw it closed at (base frame), and how
/// far the cloth reached from there as it lay on the table (metres; what hangs from the hand
/// when it is lifted, 0 where it was not measured).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Held {
    grasped_world: [f64; 3],
    yaw: f64,
    hanging: f64,
    /// Where the grasp took a loop's strand (the object has a hole next to it, on the frame
    /// it was taken on): the strand's direction there, a world angle on the table.
    strand: Option<f64>,
}

/// Where one arm takes (or puts) cloth in a step: the grasp point and the measured surface
/// under it (world), and the yaw it closes at (base frame).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Grip {
    point_world: [f64; 3],
    surface: f64,
    yaw: f64,
}

/// What a step's stages depend on besides the grips.
struct StepSetting<'s> {
    ctx: &'s StepContext<'s>,
    held: Option<&'s BTreeMap<Arm, Held>>,
    keeps_holding: bool,
    /// Where the object lies on the table (for a pull or a roll).
    outline: Option<Vec<[f64; 2]>>,
}

impl StepSetting<'_> {
    /// The object's centre: the mean of its outline.
    fn centre(&self) -> Option<[f64; 2]> {
        self.outline.as_deref().map(mean)
    }
}

/// The executor of `agdo organize`.
pub struct OrganizeExecutor<'a> {
    pub calibration: &'a Calibration,
    /// `{"file": .., "sha256": ..}` of the calibration, for provenance.
    pub calibration_ref: Value,
    pub params: GraspParams,
    pub envelope: SafetyEnvelope,
    pub motion: MotionParams,
    /// `None` for a dry run: plan and check everything, send nothing.
    pub link: Option<&'a RobotLink>,
    pub run_dir: PathBuf,
    pub confirm: Option<ConfirmFn>,
    tcp: PerArm<[f64; 3]>,
    held: BTreeMap<StepId, BTreeMap<Arm, Held>>,
    next_id: u64,
    run_tag: String,
    motion_ended_ms: Option<u64>,
    /// When the first motion of a step began, on the rig's clock (the parking before the
    /// first step is set-up, not task time).
    first_motion_ms: Option<u64>,
    /// Commands planned (and, unless dry, sent) so far.
    pub commands_planned: u64,
    /// The recovery drags of each step that made any (their sum is the run's).
    dragged: BTreeMap<StepId, StepDrags>,
    /// Steps whose last grasps missed, and how many times in a row: their next attempt turns
    /// the hand a quarter turn first, and after two misses also comes down further in.
    missed: BTreeMap<StepId, u32>,
}

/// The recovery drags one step made.
#[derive(Debug, Clone, Copy, Default)]
struct StepDrags {
    /// How many.
    count: u32,
    /// The attempt after the last drag that moved the object: the planner counts the step's
    /// retries afresh from there, and so does the next drag.
    tries_from: u32,
    /// Whether the last one's grasp missed: the next one closes the hands a quarter turn
    /// from where that one did.
    missed: bool,
}

/// How a recovery drag ended, short of an error.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum DragEnd {
    /// The object was dragged.
    Moved,
    /// A hand closed on no cloth; the object lies where it lay.
    Missed,
    /// A motion was refused before it was sent; the object lies where it lay.
    Refused,
}

/// One planned command with its phase name.
struct Planned {
    arm: Arm,
    phase: &'static str,
    action: agdo_robots::Action,
}

fn sha_ms(t: Instant) -> f64 {
    (t.elapsed().as_secs_f64() * 1e6).round() / 1e3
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
        // The fingers press a little into the cloth, but never below the envelope's floor.
        let base_z = calibration.highest_base_z();
        let floor_world_z = (calibration.cell.table_z - 0.01).max(envelope.table_floor_z + base_z);
        let motion = MotionParams { floor_world_z, ..MotionParams::default() };
        Self {
            calibration,
            calibration_ref,
            params,
            envelope,
            motion,
            link,
            run_dir,
            confirm: None,
            tcp,
            held: BTreeMap::new(),
            next_id: 1,
            run_tag,
            motion_ended_ms: None,
            first_motion_ms: None,
            commands_planned: 0,
            dragged: BTreeMap::new(),
            missed: BTreeMap::new(),
        }
    }

    /// Before the first frame: move the arms out of the camera's view (when the cell has park
    /// poses), so the first grounding sees the object unoccluded.
    pub fn prepare(&mut self) -> Result<Value, ExecError> {
        let stages = self.motion.park(&Arm::BOTH);
        if stages.is_empty() {
            return Ok(Value::Null);
        }
        let id = StepId::new("park").map_err(|e| ExecError::new(e.to_string()))?;
        let (commands, batches) = self.build(&id, stages, None).map_err(ExecError::new)?;
        self.run_batches(&id, commands, batches, &BTreeMap::new()).map(|(c, _)| json!({"commands": c}))
    }

    /// The arms a step may use: those holding the cloth it continues, else its own.
    fn acting_arms(&self, ctx: &StepContext<'_>) -> Arms {
        if let Some(held) = ctx.step.continues.as_ref().and_then(|c| self.held.get(c)) {
            let arms: Vec<Arm> = held.keys().copied().collect();
            match arms[..] {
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

    fn command_id(&mut self, arm: Arm, step: &StepId, phase: &str) -> Result<CommandId, String> {
        let id = format!("{}-{:04}-{arm}-{step}-{phase}", self.run_tag, self.next_id);
        let id: String = id.chars().take(64).collect();
        self.next_id += 1;
        CommandId::new(id).map_err(|e| format!("command id: {e}"))
    }

    /// Build and check every command of the stages: the records and the batches to send
    /// (`None` marks a grasp check). A command outside the envelope refuses the whole step.
    #[allow(clippy::type_complexity)]
    fn build(
        &mut self,
        step: &StepId,
        stages: Vec<Stage>,
        provenance: Option<&dyn Fn(Arm) -> Value>,
    ) -> Result<(Vec<Value>, Vec<Option<Vec<Command>>>), String> {
        let mut records = Vec::new();
        let mut batches = Vec::new();
        let envelope = self.envelope.clone();
        let mut seeds = SeededCheck::new(&envelope, self.link);
        for stage in stages {
            let phase = match stage {
                Stage::CheckGrasp => {
                    batches.push(None);
                    continue;
                }
                Stage::Motion(p) => p,
            };
            let mut batch = Vec::new();
            for p in phase.moves.into_iter().map(|(arm, action)| Planned { arm, phase: phase.name, action }) {
                let id = self.command_id(p.arm, step, p.phase)?;
                let cmd = Command {
                    command_id: id.clone(),
                    arm: p.arm,
                    issued_at_ms: 0,
                    deadline_ms: u64::MAX,
                    action: p.action,
                    planner: None,
                };
                seeds.check(&cmd, p.phase)?;
                records.push(json!({
                    "command_id": id.to_string(), "arm": p.arm, "phase": p.phase, "kind": cmd.action.name(),
                    "action": cmd.action, "outcome": "not_sent",
                    "provenance": provenance.map(|f| f(p.arm)).unwrap_or(Value::Null),
                }));
                batch.push(cmd);
            }
            batches.push(Some(batch));
        }
        self.commands_planned += records.len() as u64;
        Ok((records, batches))
    }

    /// Where each arm stands (arm, yaw, world position): the yaw its state stream reports (0
    /// without a link), at the position last refreshed.
    fn standing(&self, arms: impl Iterator<Item = Arm>) -> Vec<(Arm, f64, [f64; 3])> {
        arms.map(|a| (a, self.link.and_then(|l| l.tcp_yaw(a)).unwrap_or(0.0), *self.tcp.get(a))).collect()
    }

    /// Build a let-go where the arms stand (arm, yaw, world position), for a hand that must
    /// open wherever a motion left it: the retreat straight up, or, where the envelope refuses
    /// that (an arm at the edge of its reach, or folded close to its base), the first of the
    /// other [`RETREAT_WAYS`] it takes.
    #[allow(clippy::type_complexity)]
    fn build_let_go(
        &mut self,
        step: &StepId,
        arms: &[(Arm, f64, [f64; 3])],
    ) -> Result<(Vec<Value>, Vec<Option<Vec<Command>>>), String> {
        let f = Frames { calibration: self.calibration };
        let mut first = None;
        for way in RETREAT_WAYS {
            let stages = self.motion.let_go_by(&f, arms, way);
            match self.build(step, stages, None) {
                Ok(built) => {
                    if first.is_some() {
                        tracing::info!(%step, out_m = way.0, rise = way.1, refused = ?first, "retreat taken another way");
                    }
                    return Ok(built);
                }
                Err(e) => {
                    first.get_or_insert(e);
                }
            }
        }
        Err(first.unwrap_or_default())
    }

    /// Robot time of the run so far (s): from the first motion of a step to the end of the
    /// last motion, on the rig's clock (simulated time in the simulated cell).
    pub fn robot_time_s(&self) -> Option<f64> {
        match (self.first_motion_ms, self.motion_ended_ms) {
            (Some(a), Some(b)) if b >= a => Some((b - a) as f64 / 1000.0),
            _ => None,
        }
    }

    /// Send the batches in order; at a grasp check, the gripper widths of `checked` arms must
    /// show cloth. Returns the command records and the check (`Err` detail on a miss).
    fn run_batches(
        &mut self,
        step: &StepId,
        mut records: Vec<Value>,
        batches: Vec<Option<Vec<Command>>>,
        checked: &BTreeMap<Arm, ()>,
    ) -> Result<(Vec<Value>, Option<Value>), ExecError> {
        let Some(link) = self.link else { return Ok((records, None)) };
        if step.as_str() != "park" && self.first_motion_ms.is_none() {
            self.first_motion_ms = Some(link.now_ms());
        }
        let mut index = 0;
        let mut check = None;
        for batch in batches {
            let Some(batch) = batch else {
                let widths = self.gripper_widths(checked.keys().copied());
                let missed: Vec<(Arm, f64)> =
                    widths.iter().filter(|(_, w)| *w < self.motion.grasp_min_width).map(|(a, w)| (*a, *w)).collect();
                let detail = json!({
                    "widths_m": widths.iter().map(|(a, w)| (a.to_string(), *w)).collect::<BTreeMap<_, _>>(),
                    "min_width_m": self.motion.grasp_min_width,
                    "held": missed.is_empty(),
                });
                if !missed.is_empty() {
                    return Err(ExecError::with_detail(
                        missed
                            .iter()
                            .map(|(a, w)| {
                                format!(
                                    "{a} arm closed at {w:.4} m: no cloth between the fingers (at least {:.4} m expected)",
                                    self.motion.grasp_min_width
                                )
                            })
                            .collect::<Vec<_>>()
                            .join("; "),
                        json!({"grasp_check": detail, "commands": records}),
                    ));
                }
                check = Some(detail);
                continue;
            };
            let n = batch.len();
            let results = link
                .execute_commands(batch, COMMAND_TIMEOUT)
                .map_err(|e| ExecError::new(format!("step `{step}`: {e:#}")))?;
            // Every outcome of the batch is recorded before a failure ends the step.
            let mut failed = None;
            for (i, (arm, r)) in results.into_iter().enumerate() {
                match r {
                    Ok(outcome) => {
                        records[index + i]["outcome"] = json!(outcome.event.status);
                        records[index + i]["elapsed_ms"] = json!(outcome.elapsed.as_secs_f64() * 1e3);
                        if let Some(reason) = &outcome.event.reason {
                            records[index + i]["reason"] = json!(reason);
                        }
                    }
                    Err(e) => {
                        let status = e.status().map(|s| format!("{s:?}").to_lowercase());
                        records[index + i]["outcome"] = json!(status.unwrap_or_else(|| "failed".into()));
                        failed.get_or_insert((arm, e));
                    }
                }
            }
            if let Some((arm, e)) = failed {
                self.motion_ended_ms = Some(link.now_ms());
                // A refusal before sending left the arm where the batch before it ended.
                let refused = matches!(e, agdo_robots::ClientError::Refused(..));
                return Err(ExecError::with_detail(
                    format!("step `{step}`, {arm} arm: {e}"),
                    json!({"commands": records, "fatal": true, "refused_before_sending": refused}),
                ));
            }
            index += n;
        }
        self.motion_ended_ms = Some(link.now_ms());
        Ok((records, check))
    }

    fn gripper_widths(&self, arms: impl Iterator<Item = Arm>) -> Vec<(Arm, f64)> {
        arms.map(|a| (a, self.link.and_then(|l| l.gripper(a)).map(|g| g.width).unwrap_or(0.0))).collect()
    }

    /// The measured cloth surface (world z) under an arm's grasp.
    fn surface(plan: &GraspPlan, g: &ArmGrasp) -> f64 {
        plan.candidates.get(g.candidate).and_then(|c| c.point_world).map(|p| p[2]).unwrap_or(g.point_world[2])
    }

    /// Every third pixel the heuristic segmentation takes for the object (colour against the
    /// table, and depth above it where that stands out of the camera's noise, which a flat
    /// cloth 2 mm thick does not at a D435's 5 mm), its ray met with the table plane (world x,
    /// y); `None` when nothing stands out. Its mean is the object's centre: depth alone,
    /// thresholded at a few millimetres, would take the noise of the bare table for cloth.
    fn object_on_table(&self, frame: &Frame) -> Option<Vec<[f64; 2]>> {
        let (intrinsics, seg) = Self::segmented(frame)?;
        self.outline_of(intrinsics, &seg)
    }

    /// The object segmented on `frame`, with the frame's intrinsics.
    fn segmented(frame: &Frame) -> Option<(&agdo_core::Intrinsics, Segmentation)> {
        let intrinsics = frame.intrinsics.as_ref()?;
        Some((intrinsics, agdo_plugins::heuristic::segment::segment(frame).ok().flatten()?))
    }

    /// [`Self::object_on_table`] of a segmentation already made.
    fn outline_of(&self, intrinsics: &agdo_core::Intrinsics, seg: &Segmentation) -> Option<Vec<[f64; 2]>> {
        let out: Vec<[f64; 2]> = seg
            .mask
            .iter()
            .enumerate()
            .filter(|&(i, &m)| m != 0 && i % 3 == 0)
            .filter_map(|(i, _)| self.on_table(intrinsics, (i % seg.width) as f64, (i / seg.width) as f64))
            .collect();
        (!out.is_empty()).then_some(out)
    }

    /// Where the object's cloth and its holes lie on the table (world x, y; every second
    /// pixel of each).
    fn cloth_and_holes(&self, intrinsics: &agdo_core::Intrinsics, seg: &Segmentation) -> ClothAndHoles {
        let on_table = |keep: &dyn Fn(usize) -> bool| -> Vec<[f64; 2]> {
            (0..seg.mask.len())
                .filter(|&i| (i % seg.width).is_multiple_of(2) && (i / seg.width).is_multiple_of(2) && keep(i))
                .filter_map(|i| self.on_table(intrinsics, (i % seg.width) as f64, (i / seg.width) as f64))
                .collect()
        };
        let cloth = on_table(&|i| seg.mask[i] != 0 && seg.holes[i] == 0);
        let holes = on_table(&|i| seg.holes[i] != 0);
        (cloth, holes)
    }

    /// Where the camera's ray through pixel (u, v) meets the table (world x, y).
    fn on_table(&self, intrinsics: &agdo_core::Intrinsics, u: f64, v: f64) -> Option<[f64; 2]> {
        let table = self.calibration.cell.table_z;
        let near = self.calibration.deproject_to_world(intrinsics, u, v, 1.0);
        let far = self.calibration.deproject_to_world(intrinsics, u, v, 2.0);
        let t = (table - near.z) / (far.z - near.z);
        t.is_finite().then(|| [near.x + t * (far.x - near.x), near.y + t * (far.y - near.y)])
    }

    /// For a grasp a place to one side of the object continues: that place, with the
    /// object's centre on the table and the direction across it towards that side (the side
    /// of the camera's image the step names, turned as the object lies).
    fn place_ahead(&self, ctx: &StepContext<'_>) -> Option<PlaceAhead> {
        use agdo_core::strategy::Side;
        if ctx.step.action != StepAction::Grasp {
            return None;
        }
        let place = ctx
            .plan
            .steps
            .iter()
            .find(|s| s.continues.as_ref() == Some(&ctx.step.id) && s.action == StepAction::Place)?;
        // Image direction towards the side the cloth is laid on.
        let (du, dv) = match place.side? {
            Side::Left => (-1.0, 0.0),
            Side::Right => (1.0, 0.0),
            Side::Top => (0.0, -1.0),
            Side::Bottom => (0.0, 1.0),
            Side::Center => return None,
        };
        // The object's own side nearest that direction, where it lies turned by no more than
        // objects are laid out (a turned curtain is folded across its own middle; beyond that,
        // the rectangle round an object that is none, a pair of socks, says nothing of it).
        let (intrinsics, seg) = Self::segmented(ctx.frame)?;
        let sides = agdo_plugins::heuristic::segment::object_sides(&seg).ok().flatten();
        let (du, dv) = sides
            .into_iter()
            .flatten()
            .map(|s| if s[0] * du + s[1] * dv < 0.0 { [-s[0], -s[1]] } else { s })
            .find(|s| s[0] * du + s[1] * dv > f64::from(agdo_plugins::heuristic::fit::MAX_ANGLE_DEG).to_radians().cos())
            .map_or((du, dv), |s| (s[0], s[1]));
        let (cu, cv) = (intrinsics.ppx, intrinsics.ppy);
        let (a, b) = (self.on_table(intrinsics, cu, cv)?, self.on_table(intrinsics, cu + 100.0 * du, cv + 100.0 * dv)?);
        let n = (b[0] - a[0]).hypot(b[1] - a[1]);
        if !(n.is_finite() && n > 1e-9) {
            return None;
        }
        let pts = self.outline_of(intrinsics, &seg)?;
        let centre = mean(&pts);
        let across = [(b[0] - a[0]) / n, (b[1] - a[1]) / n];
        let extent =
            pts.iter().map(|p| (p[0] - centre[0]) * across[0] + (p[1] - centre[1]) * across[1]).fold(0.0, f64::max);
        Some(PlaceAhead { step: place.id.clone(), centre, across, extent })
    }

    /// Recovery when nothing on the object is within the arms' motions: both arms take the
    /// object's edge nearest to them, each at its own side, and drag it towards their bases by
    /// how far the step's candidates lay out of reach (plus a margin, at most `MAX_DRAG`),
    /// then let go. Where every candidate the arms could not move to lay beside the base of
    /// an arm that could not (within [`NEAR_BASE`]), they take the object's far edge instead
    /// and draw it away from them, until its near edge lies `NEAR_BASE` out. `None` when no
    /// drag is possible either (the record keeps the reason). Otherwise the note for the
    /// record, and how the drag ended. After a drag of the step whose grasp missed, the hands
    /// close a quarter turn from where they closed then, as a grasp tried again does.
    fn drag_within_reach(
        &mut self,
        ctx: &StepContext<'_>,
        plan: &GraspPlan,
    ) -> Option<Result<(String, DragEnd), ExecError>> {
        let pts = self.object_on_table(ctx.frame)?;
        let (min_x, max_x) =
            pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p[0]), b.max(p[0])));
        let drawn_out = drags_away(self.calibration, &plan.candidates, &plan.solution.violations, min_x);
        let away = drawn_out.is_some();
        // How far beyond the reachable the candidates lie, from the closest assignment.
        let beyond = plan.solution.violations.iter().map(|v| v.amount).filter(|a| *a < 1.0).fold(0.0, f64::max);
        let distance = drawn_out.unwrap_or(beyond + DRAG_MARGIN).clamp(DRAG_MARGIN, MAX_DRAG);
        // Towards the arms (-x) from the near edge, or away from them from the far edge.
        let (edge, dir) = if away { (max_x, 1.0) } else { (min_x, -1.0) };
        let table = self.calibration.cell.table_z;
        let mid = pts.iter().map(|p| p[1]).sum::<f64>() / pts.len() as f64;
        // The edge taken: points within 3 cm of it, split at the object's middle.
        let along: Vec<[f64; 2]> = pts.iter().copied().filter(|p| (p[0] - edge).abs() < 0.03).collect();
        // Each hand at its own side of the object: the mean y of that half of the edge.
        let side_y = |left: bool| {
            let side: Vec<f64> = along.iter().filter(|p| (p[1] >= mid) == left).map(|p| p[1]).collect();
            (!side.is_empty()).then(|| side.iter().sum::<f64>() / side.len() as f64)
        };
        let sides: Vec<(Arm, f64)> = [(Arm::Left, side_y(true)), (Arm::Right, side_y(false))]
            .into_iter()
            .filter_map(|(a, y)| Some((a, y?)))
            .collect();
        if sides.is_empty() || max_x - min_x < 0.05 {
            return None;
        }
        // Each hand `inset` in from the edge.
        let grips_at = |inset: f64| -> BTreeMap<Arm, [f64; 3]> {
            sides.iter().map(|&(a, y)| (a, [edge - dir * inset, y, table])).collect()
        };
        let f = Frames { calibration: self.calibration };
        let m = self.motion.clone();
        // The hand closes across the drag or along it, whichever the wrist reaches.
        let drag = |grips: &BTreeMap<Arm, [f64; 3]>, yaw: f64| {
            let takes: Vec<(Arm, [f64; 3], f64, f64)> =
                grips.iter().map(|(a, p)| (*a, *p, table + 0.002, yaw)).collect();
            let mut stages = m.take(&f, &takes);
            let ends: Vec<(Arm, f64, [f64; 3])> =
                grips.iter().map(|(a, p)| (*a, yaw, [p[0] + dir * distance, p[1], table + m.lift])).collect();
            stages.push(Stage::Motion(super::motions::Phase {
                name: "drag",
                moves: ends.iter().map(|&(a, y, p)| (a, m.to(&f, a, p, y))).collect(),
            }));
            stages.extend(m.let_go(&f, &ends));
            stages
        };
        let mut refused = String::new();
        let turned = self.dragged.get(&ctx.step.id).is_some_and(|d| d.missed);
        let yaws = if turned { [FRAC_PI_2, -FRAC_PI_2, 0.0, PI] } else { [0.0, FRAC_PI_2, -FRAC_PI_2, PI] };
        // 2 cm in from the near edge, so that the fingers close on cloth; farther in where the
        // near edge lies too close to the arms' bases for the wrist (within the object).
        let tries = DRAG_INSETS
            .iter()
            .filter(|&&inset| inset == DRAG_INSETS[0] || inset < max_x - min_x - 0.03)
            .flat_map(|&inset| yaws.iter().map(move |&yaw| (inset, yaw)));
        let mut found = None;
        for (inset, yaw) in tries {
            let grips = grips_at(inset);
            let stages = drag(&grips, yaw);
            match check_stages(&self.envelope, stages.clone(), self.link) {
                Ok(()) => {
                    found = Some((grips, stages, inset, yaw));
                    break;
                }
                Err(e) if refused.is_empty() => refused = e,
                Err(_) => {}
            }
        }
        let (way, from) = if away { ("away from", "far") } else { ("towards", "near") };
        let Some((grips, stages, inset, yaw)) = found else {
            tracing::info!(reason = %refused, "no drag {way} the arms is possible either");
            return None;
        };
        tracing::info!(?grips, inset, yaw, distance, "drag {way} the arms");
        let id = StepId::new(&format!("{}_drag", ctx.step.id)).ok()?;
        let (records, batches) = match self.build(&id, stages, None) {
            Ok(b) => b,
            Err(e) => return Some(Err(ExecError::new(e))),
        };
        let checked: BTreeMap<Arm, ()> = grips.keys().map(|a| (*a, ())).collect();
        let arms = grips.keys().map(|a| a.as_str()).collect::<Vec<_>>().join(" and ");
        let note = match self.run_batches(&id, records, batches, &checked) {
            Ok(_) => (
                format!(
                    "recovery: nothing on the object was within the arms' motions; dragged it {distance:.2} m {way} \
                     the arms, taken {inset:.2} m in from its {from} edge ({arms})"
                ),
                DragEnd::Moved,
            ),
            Err(e)
                if e.detail.get("grasp_check").is_some()
                    || e.detail.get("refused_before_sending") == Some(&Value::Bool(true)) =>
            {
                // The drag's grasp missed, or a motion of it was refused before it was sent
                // (the arms stand where the motion before it ended): open, lift and park, and
                // look again.
                self.refresh_tcp(plan);
                // Each hand rises at the yaw it stands at: the drag may have taken the cloth
                // turned, and a wrist turned back as it rises may be out of its limits there.
                let now = self.standing(grips.keys().copied());
                let done = self
                    .build_let_go(&id, &now)
                    .map_err(ExecError::new)
                    .and_then(|(r, b)| self.run_batches(&id, r, b, &BTreeMap::new()));
                if let Err(e) = done {
                    return Some(Err(e));
                }
                let (what, end) = if e.detail.get("grasp_check").is_some() {
                    ("missed its grasp", DragEnd::Missed)
                } else {
                    ("was refused", DragEnd::Refused)
                };
                (format!("recovery: a drag {way} the arms {what} ({})", e.reason), end)
            }
            Err(e) => return Some(Err(e)),
        };
        self.refresh_tcp(plan);
        Some(Ok(note))
    }

    /// The stages of a step's action, for the arms of `grips`.
    fn stages(&self, s: &StepSetting<'_>, m: &MotionParams, grips: &BTreeMap<Arm, Grip>) -> Result<Vec<Stage>, String> {
        let f = Frames { calibration: self.calibration };
        let (ctx, held) = (s.ctx, s.held);
        let arms: Vec<(Arm, f64)> = grips.iter().map(|(a, g)| (*a, g.yaw)).collect();
        let takes: Vec<(Arm, [f64; 3], f64, f64)> =
            grips.iter().map(|(a, g)| (*a, g.point_world, g.surface, g.yaw)).collect();
        let held_yaw = |a: Arm, fallback: f64| held.and_then(|h| h.get(&a)).map(|h| h.yaw).unwrap_or(fallback);
        let centre = || s.centre().unwrap_or([self.tcp.left[0], 0.0]);
        let mut out = Vec::new();
        match (ctx.step.action, held) {
            (StepAction::Grasp, _) => out.extend(m.take(&f, &takes)),
            (StepAction::Place, Some(held)) => {
                let folds: Vec<_> = grips
                    .iter()
                    .filter_map(|(a, g)| {
                        let h = held.get(a)?;
                        let target =
                            drawn_back([g.point_world[0], g.point_world[1], g.surface], h.grasped_world, m.place_inset);
                        Some((*a, *self.tcp.get(*a), h.grasped_world, target, h.yaw))
                    })
                    .collect();
                out.extend(m.fold(&f, &folds));
                out.extend(m.let_go(&f, &fold_ends(m, &folds)));
            }
            (StepAction::Hang | StepAction::Clip, Some(held)) => {
                let mut ends = Vec::new();
                for &(a, y) in &arms {
                    let now = *self.tcp.get(a);
                    let h = held.get(&a);
                    let hanging = h.map_or(0.0, |h| h.hanging);
                    let (yaw, strand) = (held_yaw(a, y), h.and_then(|h| h.strand));
                    let hook = nearest_hook(&self.calibration.cell.hooks, self.calibration, a, now);
                    match (ctx.step.action, strand, hook) {
                        // A loop is hung on a hook.
                        (StepAction::Hang, Some(strand), Some(hook)) => {
                            let turned = thread_yaw(yaw, strand);
                            let (stages, end) = m.thread(&f, a, now, &hook, turned, hanging);
                            out.extend(stages);
                            ends.push((a, turned, end));
                        }
                        _ => {
                            let rail = nearest_rail(&self.calibration.cell.rails, self.calibration, a, now)
                                .ok_or("the cell has no rail to hang on (calibration `cell.rails`)")?;
                            let (stages, end) = m.drape(&f, a, now, &rail, yaw, hanging);
                            out.extend(stages);
                            ends.push((a, yaw, end));
                        }
                    }
                }
                out.extend(m.let_go(&f, &ends));
            }
            (StepAction::Pull, _) => {
                let centre = centre();
                out.extend(m.take(&f, &takes));
                let pulls: Vec<_> = takes
                    .iter()
                    .map(|&(a, p, z, y)| {
                        let outline = s.outline.as_deref().filter(|_| s.keeps_holding);
                        let distance = pull_distance(outline, [p[0], p[1]], centre, m.pull_distance);
                        (a, [p[0], p[1], z + m.lift], centre, y, distance)
                    })
                    .collect();
                let (stages, ends) = m.pull(&f, &pulls, if s.keeps_holding { 0.08 } else { 0.0 });
                out.extend(stages);
                if !s.keeps_holding {
                    out.extend(m.let_go(&f, &ends));
                }
            }
            (StepAction::Roll, _) => {
                let centre = centre();
                out.extend(m.take(&f, &takes));
                let folds: Vec<_> = takes
                    .iter()
                    .map(|&(a, p, z, y)| {
                        let t = roll_target(s.outline.as_deref(), [p[0], p[1]], centre);
                        (a, [p[0], p[1], z + m.lift], [p[0], p[1], z], [t[0], t[1], z], y)
                    })
                    .collect();
                out.extend(m.fold(&f, &folds));
                out.extend(m.let_go(&f, &fold_ends(m, &folds)));
            }
            (StepAction::Release, _) => {
                let ends: Vec<_> = arms.iter().map(|&(a, y)| (a, y, *self.tcp.get(a))).collect();
                out.extend(m.let_go(&f, &ends));
            }
            (StepAction::Place | StepAction::Hang | StepAction::Clip, None) => {
                // Nothing held: there is nothing to place.
                return Err(format!(
                    "step `{}` ({:?}) continues no held cloth; a {:?} needs cloth in the grippers",
                    ctx.step.id, ctx.step.action, ctx.step.action
                ));
            }
        }
        Ok(out)
    }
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
        // A place's region may reach [`PLACE_REGION`] from its peak: a fold that ends a few
        // centimetres short of a target beyond the arm's reach still lays the cloth there.
        let place_params = (ctx.step.action == StepAction::Place).then(|| {
            let widen = (PLACE_REGION / self.params.max_region_radius).max(1.0);
            GraspParams {
                region_radius_px: self.params.region_radius_px * widen,
                max_region_radius: self.params.max_region_radius * widen,
                ..self.params.clone()
            }
        });
        let mut request = GraspRequest::for_step(
            ctx.step,
            &ctx.grounding.heatmap,
            ctx.frame,
            self.calibration,
            self.tcp,
            place_params.as_ref().unwrap_or(&self.params),
        );
        request.arms = arms;
        let held = ctx.step.continues.as_ref().and_then(|c| self.held.get(c)).cloned();
        let keeps_holding = ctx.plan.steps.iter().any(|s| s.continues.as_ref() == Some(&ctx.step.id));
        let outline = matches!(ctx.step.action, StepAction::Pull | StepAction::Roll)
            .then(|| self.object_on_table(ctx.frame))
            .flatten();
        let setting = StepSetting { ctx, held: held.as_ref(), keeps_holding, outline };
        // Each candidate's whole motion per arm is checked before the solver picks. A place of
        // cloth both hands hold may not turn it end for end: an assignment that would is ruled
        // out, pair by pair, and the solver asked again.
        let ahead = self.place_ahead(ctx);
        let mut swapping = BTreeSet::new();
        let plan = loop {
            let check = StepMotionCheck { exec: self, setting: &setting, swapping: &swapping, ahead: ahead.as_ref() };
            let request = GraspRequest { motion_check: Some(&check), ..request };
            let plan = grasp::plan_step(&request).map_err(|e| ExecError::new(e.to_string()))?;
            match &held {
                Some(h) if plan.solution.is_solved() && swaps_held_ends(h, &plan.grasps) && swapping.len() < 8 => {
                    tracing::info!(step = %ctx.step.id, "the assignment would turn the held cloth end for end");
                    swapping.extend(plan.grasps.iter().map(|(a, g)| (*a, g.candidate)));
                }
                _ => break plan,
            }
        };
        let plan_ms = sha_ms(t_plan);
        let overlay = self.overlay(ctx, &plan);
        let candidates = serde_json::to_value(&plan.candidates).unwrap_or(Value::Null);
        if !plan.solution.is_solved() {
            let reason = format!("{:?}: {}", plan.status, plan.solution.explanation());
            // Out of reach, empty-handed: drag the object within reach (closer, or away from beside
            // the bases), then ground again.
            let out_of_reach = !plan.solution.violations.is_empty()
                && plan
                    .solution
                    .violations
                    .iter()
                    .all(|v| matches!(v.constraint.as_str(), "reach" | "workspace" | "motion"));
            // Only once the planner's retries on new frames are spent (since the object was
            // last moved): a new frame often grounds the step elsewhere, within reach, and
            // leaves the object where it lies.
            let before = self.dragged.get(&ctx.step.id).copied().unwrap_or_default();
            if out_of_reach
                && ctx.attempt >= before.tries_from + ctx.step.retries
                && held.is_none()
                && self.link.is_some()
                && before.count < MAX_STEP_DRAGS
                && self.dragged.values().map(|d| d.count).sum::<u32>() < MAX_DRAGS
                && matches!(ctx.step.action, StepAction::Grasp | StepAction::Pull | StepAction::Roll)
                && let Some(dragged) = self.drag_within_reach(ctx, &plan)
            {
                return match dragged {
                    Ok((note, end)) => {
                        let moved = end == DragEnd::Moved;
                        let tries_from = if moved { ctx.attempt + 1 } else { before.tries_from };
                        let after = StepDrags { count: before.count + 1, tries_from, missed: end == DragEnd::Missed };
                        self.dragged.insert(ctx.step.id.clone(), after);
                        if moved {
                            tracing::info!(step = %ctx.step.id, %note, "recovered");
                            Ok(StepOutcome::Moved { reason: note })
                        } else {
                            // The object lies where it lay: the tries so far still count.
                            tracing::info!(step = %ctx.step.id, %note, "recovery failed");
                            Ok(StepOutcome::Reground { reason: note })
                        }
                    }
                    Err(e) => Err(e),
                };
            }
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
                    "surface_world": c.and_then(|c| c.point_world),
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
        // Cloth this step carries on must still be in the fingers.
        if let Some(h) = &held
            && self.link.is_some()
        {
            let widths = self.gripper_widths(h.keys().copied());
            if let Some((arm, w)) = widths.iter().find(|(_, w)| *w < self.motion.grasp_min_width) {
                self.stop_all("held cloth was lost");
                return Err(ExecError::with_detail(
                    format!(
                        "step `{}`: the {arm} arm no longer holds the cloth (gripper at {w:.4} m); nothing is placed",
                        ctx.step.id
                    ),
                    json!({"overlay": overlay, "grasps": grasps_json}),
                ));
            }
        }
        let calibration_ref = self.calibration_ref.clone();
        let provenance = |arm: Arm| {
            let g = &grasps_json[arm.as_str()];
            json!({
                "step": ctx.step.id, "prompt": ctx.step.prompt, "plugin": ctx.plugin,
                "weights_hash": ctx.weights_hash, "heatmap_file": ctx.heatmap_file,
                "frame": ctx.frame.id, "peak_pixel": g["pixel"], "depth_m": g["depth_m"],
                "point_world": g["point_world"], "calibration": calibration_ref,
                "solver_status": plan.status, "solver": plan.solution.solver,
                "timings_ms": plan.timings_ms,
            })
        };
        // Every command of the step is built and checked against the safety envelope before
        // the first one is sent: a step the arms cannot do is infeasible, not half done.
        // The fingers are symmetric: a grasp may turn the hand by half a turn when the wrist
        // cannot reach the target otherwise (held cloth keeps the turn it was taken with).
        let (takes_cloth, arcs) = variants(ctx.step.action);
        let grasp_arms: Vec<Arm> = plan.grasps.keys().copied().collect();
        let flips: Vec<Vec<Arm>> = if takes_cloth {
            vec![vec![], vec![Arm::Left], vec![Arm::Right], grasp_arms.clone()]
        } else {
            vec![vec![]]
        };
        // A grasp tried again after a miss turns the hand a quarter turn first: a fingertip
        // that lands on a fold or a seam beside the point stops the guarded descent with the
        // layer between the pads still below them; turned, the tips come down along the fold.
        // After a second miss it also comes down [`MISS_SHIFT`] further in on the object, off
        // the ridge that cloth bunched at an edge makes, its descent guarded down to the table.
        let misses = if takes_cloth { self.missed.get(&ctx.step.id).copied().unwrap_or(0) } else { 0 };
        let inward = if misses >= 2 {
            setting.centre().or_else(|| self.object_on_table(ctx.frame).map(|pts| mean(&pts)))
        } else {
            None
        };
        let retries: &[(bool, f64)] = match (misses, inward.is_some()) {
            (0, _) => &[(false, 0.0)],
            (_, true) => &[(true, FRAC_PI_2), (false, FRAC_PI_2), (false, 0.0)],
            (_, false) => &[(false, FRAC_PI_2), (false, 0.0)],
        };
        let flips = &flips;
        let tries = retries.iter().flat_map(|&(shift, turn)| {
            arcs.iter().flat_map(move |&motion| flips.iter().map(move |flip| (shift, turn, flip, motion)))
        });
        let mut built = Err(String::new());
        let mut used_yaws = BTreeMap::new();
        let mut used_grips = BTreeMap::new();
        let mut used_motion = (1.0, 0.0);
        let mut used_turn = 0.0;
        let mut used_shift = false;
        let table_z = self.calibration.cell.table_z;
        // A roll takes the object's tip: pinched across, both fingertips beside the cloth.
        let pinches: BTreeMap<Arm, ([f64; 3], f64)> = match (ctx.step.action, setting.outline.as_deref()) {
            (StepAction::Roll, Some(outline)) => plan
                .grasps
                .iter()
                .filter_map(|(a, g)| {
                    let p = g.point_world;
                    let (q, closing) = tip_pinch(outline, [p[0], p[1]], self.motion.open_width / 2.0)?;
                    tracing::info!(step = %ctx.step.id, arm = %a, from = ?[p[0], p[1]], to = ?q, closing, "tip pinched across");
                    Some((*a, ([q[0], q[1], p[2]], yaw_closing_along(self.calibration, *a, closing))))
                })
                .collect(),
            _ => BTreeMap::new(),
        };
        for (shift, turn, flip, motion) in tries {
            let m = MotionParams { arc_height: motion.0, place_inset: motion.1, ..self.motion.clone() };
            let yaws: BTreeMap<Arm, f64> = plan
                .grasps
                .iter()
                .map(|(a, g)| {
                    let yaw = turned(pinches.get(a).map_or(g.pose.yaw, |p| p.1), turn);
                    (*a, if flip.contains(a) { flip_half_turn(yaw) } else { yaw })
                })
                .collect();
            let grips: BTreeMap<Arm, Grip> = plan
                .grasps
                .iter()
                .map(|(a, g)| {
                    let point_world = pinches.get(a).map_or(g.point_world, |p| p.0);
                    let grip = Grip { point_world, surface: Self::surface(&plan, g), yaw: yaws[a] };
                    (
                        *a,
                        match inward.filter(|_| shift) {
                            Some(c) => shifted_in(grip, c, MISS_SHIFT, table_z),
                            None => grip,
                        },
                    )
                })
                .collect();
            let attempt = self
                .stages(&setting, &m, &grips)
                .and_then(|stages| self.build(&ctx.step.id, stages, Some(&provenance)));
            let first = built.as_ref().err().is_some_and(|e: &String| e.is_empty());
            match attempt {
                Ok(b) => {
                    built = Ok(b);
                    used_yaws = yaws;
                    used_grips = grips;
                    used_motion = motion;
                    used_turn = turn;
                    used_shift = shift;
                    break;
                }
                Err(e) if first => built = Err(e),
                Err(_) => {}
            }
        }
        let (commands, batches) = match built {
            Ok(b) => b,
            Err(reason) => {
                return Ok(StepOutcome::Infeasible {
                    reason,
                    detail: json!({"overlay": overlay, "grasps": grasps_json, "candidates": candidates,
                                   "solution": plan.solution, "timings_ms": {"grasp_plan": plan_ms}}),
                });
            }
        };
        let t_exec = Instant::now();
        let checked: BTreeMap<Arm, ()> = plan.grasps.keys().map(|a| (*a, ())).collect();
        let (commands, check) = match self.run_batches(&ctx.step.id, commands, batches, &checked) {
            Ok(r) => r,
            Err(e) if e.detail.get("grasp_check").is_some() => {
                // A missed grasp: open, lift and park, then let the planner retry or switch.
                tracing::warn!(step = %ctx.step.id, reason = %e.reason, "grasp missed");
                *self.missed.entry(ctx.step.id.clone()).or_default() += 1;
                self.refresh_tcp(&plan);
                let arms: Vec<(Arm, f64, [f64; 3])> = plan
                    .grasps
                    .keys()
                    .map(|a| (*a, used_yaws.get(a).copied().unwrap_or(0.0), *self.tcp.get(*a)))
                    .collect();
                let (rec, batches) = self.build_let_go(&ctx.step.id, &arms).map_err(ExecError::new)?;
                let (recovery, _) = self.run_batches(&ctx.step.id, rec, batches, &BTreeMap::new())?;
                self.refresh_tcp(&plan);
                return Ok(StepOutcome::Infeasible {
                    reason: format!("grasp missed: {}", e.reason),
                    detail: json!({"overlay": overlay, "grasps": grasps_json, "candidates": candidates,
                                   "grasp_check": e.detail["grasp_check"], "commands": e.detail["commands"],
                                   "recovery": recovery, "timings_ms": {"grasp_plan": plan_ms, "motion": sha_ms(t_exec)}}),
                });
            }
            Err(e) => {
                let mut detail = e.detail;
                detail["overlay"] = json!(overlay);
                detail["grasps"] = Value::Object(grasps_json);
                return Err(ExecError::with_detail(e.reason, detail));
            }
        };
        self.refresh_tcp(&plan);
        self.missed.remove(&ctx.step.id);
        if let Some(c) = &ctx.step.continues {
            self.held.remove(c);
        }
        if keeps_holding && matches!(ctx.step.action, StepAction::Grasp | StepAction::Pull) {
            // Cloth to be hung: how far it reaches from each grasp, on the frame it was taken on.
            let hangs = ctx.plan.steps.iter().any(|s| {
                s.continues.as_ref() == Some(&ctx.step.id) && matches!(s.action, StepAction::Hang | StepAction::Clip)
            });
            // One segmentation of the frame it was taken on: how far the cloth reaches, and
            // its holes.
            let seg = if hangs { Self::segmented(ctx.frame) } else { None };
            let outline = seg.as_ref().and_then(|(i, seg)| self.outline_of(i, seg));
            let reach = |p: [f64; 3]| {
                outline.as_ref().map_or(0.0, |o| o.iter().map(|q| (q[0] - p[0]).hypot(q[1] - p[1])).fold(0.0, f64::max))
            };
            let looped = seg.as_ref().map(|(i, seg)| self.cloth_and_holes(i, seg));
            let held = plan
                .grasps
                .iter()
                .map(|(a, g)| {
                    let yaw = used_yaws.get(a).copied().unwrap_or(g.pose.yaw);
                    let p = used_grips.get(a).map_or(g.point_world, |grip: &Grip| grip.point_world);
                    let surface = used_grips.get(a).map_or_else(|| Self::surface(&plan, g), |grip| grip.surface);
                    let grasped_world = [p[0], p[1], surface];
                    let strand = looped.as_ref().and_then(|(cloth, holes)| loop_strand(cloth, holes, [p[0], p[1]]));
                    tracing::info!(
                        step = %ctx.step.id, arm = %a, strand = ?strand,
                        holes = looped.as_ref().map_or(0, |(_, h)| h.len()),
                        "held cloth to hang: a loop's strand where the grasp took it, if any"
                    );
                    (*a, Held { grasped_world, yaw, hanging: reach(p), strand })
                })
                .collect();
            self.held.insert(ctx.step.id.clone(), held);
        }
        Ok(StepOutcome::Done {
            detail: json!({
                "overlay": overlay, "grasps": grasps_json, "candidates": candidates,
                "solver_status": plan.status, "solution": plan.solution, "grasp_check": check,
                "yaw": used_yaws.iter().map(|(a, y)| (a.to_string(), *y)).collect::<BTreeMap<_, _>>(),
                "arc_height": used_motion.0, "place_inset": used_motion.1, "turned": used_turn,
                "shifted_in_m": if used_shift { MISS_SHIFT } else { 0.0 },
                "pinched": pinches.iter().map(|(a, (p, _))| (a.to_string(), *p)).collect::<BTreeMap<_, _>>(),
                "commands": commands, "dry_run": self.link.is_none(),
                "timings_ms": {"grasp_plan": plan_ms, "motion": sha_ms(t_exec), "grasp": plan.timings_ms},
            }),
        })
    }

    fn plan_abandoned(&mut self, plan: &agdo_core::strategy::Plan, _reason: &str) -> Result<Value, ExecError> {
        // Arms still holding cloth of this plan open where they are, rise and park.
        let holding: Vec<Arm> = plan
            .steps
            .iter()
            .filter_map(|s| self.held.remove(&s.id))
            .flat_map(|h| h.into_keys())
            .collect::<std::collections::BTreeSet<Arm>>()
            .into_iter()
            .collect();
        if holding.is_empty() {
            return Ok(Value::Null);
        }
        let id = StepId::new("put_down").map_err(|e| ExecError::new(e.to_string()))?;
        let arms = self.standing(holding.iter().copied());
        let (rec, batches) = self.build_let_go(&id, &arms).map_err(ExecError::new)?;
        let (commands, _) = self.run_batches(&id, rec, batches, &BTreeMap::new())?;
        Ok(json!({"released": holding, "commands": commands}))
    }

    fn stop_all(&mut self, reason: &str) {
        if let Some(link) = self.link {
            tracing::warn!(%reason, "stopping both arms");
            link.stop_all();
        }
    }

    fn motion_ended_ms(&self) -> Option<u64> {
        self.motion_ended_ms
    }

    fn undoes_misfolds(&self) -> bool {
        self.link.is_some()
    }

    fn coverage(&self, start: &Frame, now: &Frame) -> Option<f64> {
        footprint_coverage(start, now)
    }

    fn undo_misfold(
        &mut self,
        frame: &Frame,
        plan: &agdo_core::strategy::Plan,
        reason: &str,
    ) -> Result<Value, ExecError> {
        let id = StepId::new("flatten").map_err(|e| ExecError::new(e.to_string()))?;
        let (grips, stages, inset, yaw) = self.flatten_motion(frame)?;
        tracing::info!(?grips, inset, yaw, %reason, "laying the misfolded object flat");
        let (records, batches) = self.build(&id, stages, None).map_err(ExecError::new)?;
        let checked: BTreeMap<Arm, ()> = grips.keys().map(|a| (*a, ())).collect();
        let done = self.run_batches(&id, records, batches, &checked);
        self.refresh_tcp_or(|_| None);
        let (commands, check) = match done {
            Ok(d) => d,
            Err(e) if e.detail.get("grasp_check").is_some() => {
                // A hand closed on nothing: open, rise and park; the object lies as it did.
                let now = self.standing(grips.keys().copied());
                let (r, b) = self.build_let_go(&id, &now).map_err(ExecError::new)?;
                self.run_batches(&id, r, b, &BTreeMap::new())?;
                return Err(ExecError::with_detail(format!("laying the object flat missed its grasp ({e})"), e.detail));
            }
            Err(e) => return Err(e),
        };
        // The plan runs again from its first step: its steps hold nothing, have missed
        // nothing, and count their tries afresh (their drags still count against the limits).
        for step in &plan.steps {
            self.held.remove(&step.id);
            self.missed.remove(&step.id);
            if let Some(d) = self.dragged.get_mut(&step.id) {
                d.tries_from = 0;
                d.missed = false;
            }
        }
        Ok(json!({
            "grips": grips.iter().map(|(a, p)| (a.to_string(), p.to_vec())).collect::<BTreeMap<_, _>>(),
            "inset_m": inset, "yaw": yaw, "lift_m": FLATTEN_LIFT, "grasp_check": check,
            "commands": commands.len(),
        }))
    }
}

/// The share of the object's footprint on `start` it covers on `now`, from the segmentation
/// of each frame (pixels; the camera looks down on the table). On `start`, every piece that
/// stands out of the table (a cloth crossed by a rail, a pair of socks); on `now`, the pieces
/// that lie at least [`FOOTPRINT_OVERLAP`] on that footprint, as cloth folded onto itself
/// does: what stands beside a small folded object (a cup, a box) is kept in its segmentation
/// but was too small beside the object as laid out, and lies elsewhere.
fn footprint_coverage(start: &Frame, now: &Frame) -> Option<f64> {
    let segment = |frame: &Frame| agdo_plugins::heuristic::segment::segment(frame).ok().flatten();
    let (before, after) = (segment(start)?, segment(now)?);
    if (before.width, before.height) != (after.width, after.height) {
        return None;
    }
    let whole = before.mask.iter().filter(|&&m| m != 0).count();
    let pieces = agdo_plugins::heuristic::segment::pieces(&after).ok()?;
    let kept: usize = pieces
        .iter()
        .filter(|p| {
            let on = p.iter().filter(|&&i| before.mask[i] != 0).count();
            on as f64 >= FOOTPRINT_OVERLAP * p.len() as f64
        })
        .map(Vec::len)
        .sum();
    tracing::debug!(
        start = whole,
        now = ?pieces.iter().map(Vec::len).collect::<Vec<_>>(),
        kept,
        "footprint pieces (pixels)"
    );
    (whole > 0).then(|| kept as f64 / whole as f64)
}

/// The two points of `pts` farthest apart (among about [`FLATTEN_POINTS`] of them).
fn farthest_pair(pts: &[[f64; 2]]) -> Option<([f64; 2], [f64; 2])> {
    let step = pts.len().div_ceil(FLATTEN_POINTS).max(1);
    let thin: Vec<[f64; 2]> = pts.iter().step_by(step).copied().collect();
    let mut best: Option<(f64, [f64; 2], [f64; 2])> = None;
    for (i, a) in thin.iter().enumerate() {
        for b in &thin[i + 1..] {
            let d = (a[0] - b[0]).hypot(a[1] - b[1]);
            if best.is_none_or(|(bd, _, _)| d > bd) {
                best = Some((d, *a, *b));
            }
        }
    }
    best.map(|(_, a, b)| (a, b))
}

/// Where each arm lets go after a fold: above its target by the release height.
fn fold_ends(m: &MotionParams, folds: &[crate::organize::motions::Fold]) -> Vec<(Arm, f64, [f64; 3])> {
    folds.iter().map(|&(a, _, _, t, y)| (a, y, [t[0], t[1], t[2] + m.release_height])).collect()
}

/// How far a pull draws the object from the grasp at `grasp`. A pull that hands the object on
/// to a later step (`outline` given) draws it out: far enough that its trailing edge passes
/// where the hand took it (a sheet comes wholly out of its box), at least `nominal`, at most
/// [`MAX_PULL`]. One that lets go (no outline) straightens the object by `nominal`, and leaves
/// it where the camera still sees it whole.
fn pull_distance(outline: Option<&[[f64; 2]]>, grasp: [f64; 2], centre: [f64; 2], nominal: f64) -> f64 {
    let far = outline.map(|o| trailing_extent(o, grasp, centre)).unwrap_or(0.0);
    (far + PULL_MARGIN).clamp(nominal, MAX_PULL)
}

/// How far the object reaches behind `grasp`, seen from the direction a pull draws it (away
/// from `centre`): the distance its trailing edge must travel to pass the grasp point.
fn trailing_extent(outline: &[[f64; 2]], grasp: [f64; 2], centre: [f64; 2]) -> f64 {
    let (dx, dy) = (grasp[0] - centre[0], grasp[1] - centre[1]);
    let n = dx.hypot(dy);
    if n < 1e-6 {
        return 0.0;
    }
    outline.iter().map(|q| ((grasp[0] - q[0]) * dx + (grasp[1] - q[1]) * dy) / n).fold(0.0, f64::max)
}

/// The same top-down grasp with the hand turned by half a turn, in (-pi, pi].
fn flip_half_turn(yaw: f64) -> f64 {
    turned(yaw, PI)
}

/// `yaw` turned by `turn`, in (-pi, pi].
fn turned(yaw: f64, turn: f64) -> f64 {
    let y = (yaw + turn).rem_euclid(TAU);
    if y > PI { y - TAU } else { y }
}

/// The arms as a stage sequence leaves them, for checking it before anything is sent: each
/// command is checked seeded at the joints the commands before it ended on, as the client
/// and the driver will seed it when it is sent (they check against the live state, which by
/// then is where the previous motion ended). Relative motions (the guarded descents and the
/// lifts) are checked by the drivers against the live state and leave the seed as it was.
struct SeededCheck<'e> {
    envelope: &'e SafetyEnvelope,
    states: BTreeMap<Arm, agdo_robots::plane::ArmState>,
}

impl<'e> SeededCheck<'e> {
    /// Seeded at the arms' joints as their state streams report them now (the envelope's
    /// start pose without a link).
    fn new(envelope: &'e SafetyEnvelope, link: Option<&RobotLink>) -> Self {
        let states = Arm::BOTH.into_iter().filter_map(|a| Some((a, link?.arm_state(a)?))).collect();
        SeededCheck { envelope, states }
    }

    /// Check one planned command (its inverse kinematics included) and move the seed to
    /// where it ends.
    fn check(&mut self, cmd: &Command, phase: &str) -> Result<(), String> {
        if matches!(&cmd.action, agdo_robots::Action::MoveCartesian { reference: agdo_robots::Reference::Relative, .. })
        {
            return Ok(());
        }
        let state = self.states.get_mut(&cmd.arm);
        let goals = self
            .envelope
            .check_at(cmd, state.as_deref(), agdo_robots::Clock::Wall.now_ms())
            .map_err(|refusal| format!("{} arm, {phase} motion: refused by the safety envelope: {refusal}", cmd.arm))?;
        if let (Some(state), Some(q)) = (state, goals.last()) {
            state.q = *q;
            state.tcp = agdo_robots::plane::Pose::from_isometry(&self.envelope.kinematics().forward(q));
        }
        Ok(())
    }
}

/// Every command of the stages against the envelope, each seeded where the ones before it
/// end; nothing recorded or sent.
fn check_stages(envelope: &SafetyEnvelope, stages: Vec<Stage>, link: Option<&RobotLink>) -> Result<(), String> {
    let mut seeds = SeededCheck::new(envelope, link);
    for stage in stages {
        let Stage::Motion(phase) = stage else { continue };
        for (arm, action) in phase.moves {
            let cmd = Command {
                command_id: CommandId::new("motion-check").map_err(|e| e.to_string())?,
                arm,
                issued_at_ms: 0,
                deadline_ms: u64::MAX,
                action,
                planner: None,
            };
            seeds.check(&cmd, phase.name)?;
        }
    }
    Ok(())
}

/// How far from `arm`'s base a fold across the table (sideways more than towards or away
/// from the bases) of the cloth taken at `from` would lay it at `target`, where that is within
/// [`NEAR_BASE_ACROSS`]; `None` for a fold along the table or one laid farther out.
fn laid_across_beside_base(calibration: &Calibration, arm: Arm, from: [f64; 3], target: [f64; 3]) -> Option<f64> {
    let d = from_base(calibration, arm, [target[0], target[1]]);
    let across = (target[1] - from[1]).abs() > (target[0] - from[0]).abs();
    (across && d < NEAR_BASE_ACROSS).then_some(d)
}

/// The wrist turns and fold motions a step may use: a grasp may turn the hand by half a turn
/// (the fingers are symmetric; held cloth keeps the turn it was taken with), a fold the
/// wrist cannot follow over a full half circle may over a flatter arc, a fold whose target
/// lies next to the arm's base may end [`PLACE_INSET`] short of it, and a drape the arm
/// cannot carry high enough to clear the table may carry lower.
fn variants(action: StepAction) -> (bool, &'static [(f64, f64)]) {
    let takes_cloth = matches!(action, StepAction::Grasp | StepAction::Pull | StepAction::Roll);
    // (arc height, place inset): the full arc first, flatter ones, then the same ending a
    // little short of the target (within the region the solver may shift it by), and last
    // the flatter ones ending well short of a target beside the arm's base.
    let motions: &'static [(f64, f64)] = match action {
        StepAction::Place => &[
            (1.0, 0.0),
            (0.75, 0.0),
            (0.55, 0.0),
            (1.0, PLACE_INSET),
            (0.75, PLACE_INSET),
            (0.55, PLACE_INSET),
            (0.75, NEAR_BASE_PLACE_INSET),
            (0.55, NEAR_BASE_PLACE_INSET),
        ],
        StepAction::Roll => &[(1.0, 0.0), (0.75, 0.0), (0.55, 0.0)],
        // A drape carries the cloth as high as clears what stands on the table, or, where
        // the arm cannot reach that high, lower.
        StepAction::Hang | StepAction::Clip => &[(1.0, 0.0), (0.66, 0.0), (0.33, 0.0), (0.0, 0.0)],
        _ => &[(1.0, 0.0)],
    };
    (takes_cloth, motions)
}

/// The mean of table points.
fn mean(pts: &[[f64; 2]]) -> [f64; 2] {
    let n = pts.len().max(1) as f64;
    [pts.iter().map(|p| p[0]).sum::<f64>() / n, pts.iter().map(|p| p[1]).sum::<f64>() / n]
}

/// A grip moved `by` towards `centre` (at most half way there), its descent guarded down to
/// the table (`table_z`): the cloth further in may lie lower than where the grip was measured.
fn shifted_in(grip: Grip, centre: [f64; 2], by: f64, table_z: f64) -> Grip {
    let point_world = drawn_back(grip.point_world, [centre[0], centre[1], grip.point_world[2]], by);
    Grip { point_world, surface: grip.surface.min(table_z), ..grip }
}

/// A fold's `target` drawn `inset` back towards where the cloth was taken (`from`), at most
/// half way, at the target's height.
fn drawn_back(target: [f64; 3], from: [f64; 3], inset: f64) -> [f64; 3] {
    let (dx, dy) = (from[0] - target[0], from[1] - target[1]);
    let k = (inset / dx.hypot(dy).max(1e-9)).min(0.5);
    [target[0] + k * dx, target[1] + k * dy, target[2]]
}

/// Whether a place by both hands of the cloth both hold would turn it end for end: the
/// targets lie in the reverse order of the points held (seen from above), so the cloth
/// between the hands would be twisted round rather than folded or carried.
fn swaps_held_ends(held: &BTreeMap<Arm, Held>, grasps: &BTreeMap<Arm, ArmGrasp>) -> bool {
    let (Some(hl), Some(hr), Some(tl), Some(tr)) =
        (held.get(&Arm::Left), held.get(&Arm::Right), grasps.get(&Arm::Left), grasps.get(&Arm::Right))
    else {
        return false;
    };
    reverses([hl.grasped_world, hr.grasped_world], [tl.point_world, tr.point_world])
}

/// Whether the segment from `to[0]` to `to[1]` points against the one from `from[0]` to
/// `from[1]`, seen from above.
fn reverses(from: [[f64; 3]; 2], to: [[f64; 3]; 2]) -> bool {
    let (h, t) = (from[0], from[1]);
    let (a, b) = (to[0], to[1]);
    (a[0] - b[0]) * (h[0] - t[0]) + (a[1] - b[1]) * (h[1] - t[1]) < 0.0
}

/// The place that will continue a grasp, as far as the grasp can know it: the side of the
/// object it lays the cloth on. The grasp's check folds each candidate across the object's
/// middle to that side, so that an arm is not given cloth it cannot then lay down.
#[derive(Debug, Clone)]
struct PlaceAhead {
    step: StepId,
    /// The object's centre on the table (world).
    centre: [f64; 2],
    /// Unit direction (world, on the table) from the side the cloth is taken on to the side
    /// it is laid on.
    across: [f64; 2],
    /// How far the object reaches from its centre towards that side (m).
    extent: f64,
}

impl PlaceAhead {
    /// Where a point taken at `p` is laid: its mirror across the object's middle, on the
    /// object (no farther towards the side than the object reaches).
    fn target(&self, p: [f64; 3]) -> [f64; 3] {
        let d = (p[0] - self.centre[0]) * self.across[0] + (p[1] - self.centre[1]) * self.across[1];
        let shift = (-d).min(self.extent) - d;
        [p[0] + shift * self.across[0], p[1] + shift * self.across[1], p[2]]
    }
}

/// The planner's check of each arm's whole motion from a candidate, before the assignment.
struct StepMotionCheck<'x, 's> {
    exec: &'x OrganizeExecutor<'x>,
    setting: &'x StepSetting<'s>,
    /// (arm, candidate) pairs of assignments that would turn held cloth end for end.
    swapping: &'x BTreeSet<(Arm, usize)>,
    /// For a grasp a place to one side continues: that place.
    ahead: Option<&'x PlaceAhead>,
}

impl StepMotionCheck<'_, '_> {
    /// Whether the arm, having taken cloth at `g` with `yaw` (the take's stages `take`), can
    /// fold it to where the place ahead lays it, over any of a place's arcs and insets.
    fn place_ahead(
        &self,
        ahead: &PlaceAhead,
        arm: Arm,
        g: &ArmGrasp,
        surface_z: f64,
        yaw: f64,
        take: &[Stage],
    ) -> Result<(), String> {
        let f = Frames { calibration: self.exec.calibration };
        let grasped = [g.point_world[0], g.point_world[1], surface_z];
        let target = ahead.target(grasped);
        if let Some(from_base) = laid_across_beside_base(self.exec.calibration, arm, grasped, target) {
            return Err(format!(
                "{arm} arm: the place that follows (`{}`) would lay this point at ({:.3}, {:.3}), {from_base:.2} m \
                 from the arm's base: a fold across the table is not laid within {NEAR_BASE_ACROSS} m of it",
                ahead.step, target[0], target[1]
            ));
        }
        let mut first = None;
        for &(arc, inset) in variants(StepAction::Place).1 {
            let m = MotionParams { arc_height: arc, place_inset: inset, ..self.exec.motion.clone() };
            let end = drawn_back(target, grasped, m.place_inset);
            let now = [grasped[0], grasped[1], grasped[2] + m.lift];
            let fold = [(arm, now, grasped, end, yaw)];
            let mut stages = take.to_vec();
            stages.extend(m.fold(&f, &fold));
            match check_stages(&self.exec.envelope, stages, self.exec.link) {
                Ok(()) => return Ok(()),
                Err(e) => {
                    first.get_or_insert(e);
                }
            }
        }
        Err(format!(
            "{arm} arm: the place that follows (`{}`) could not lay this point at ({:.3}, {:.3}): {}",
            ahead.step,
            target[0],
            target[1],
            first.unwrap_or_default()
        ))
    }
}

impl grasp::MotionCheck for StepMotionCheck<'_, '_> {
    fn check(&self, arm: Arm, g: &ArmGrasp, surface_z: f64) -> Result<(), String> {
        if self.swapping.contains(&(arm, g.candidate)) {
            return Err(format!(
                "{arm} arm: placing the cloth it holds here would turn the cloth both hands hold end for end"
            ));
        }
        let (takes_cloth, arcs) = variants(self.setting.ctx.step.action);
        let yaws: &[f64] = if takes_cloth { &[g.pose.yaw, flip_half_turn(g.pose.yaw)] } else { &[g.pose.yaw] };
        let mut first = None;
        for &(arc, inset) in arcs {
            let m = MotionParams { arc_height: arc, place_inset: inset, ..self.exec.motion.clone() };
            for &yaw in yaws {
                let grips = BTreeMap::from([(arm, Grip { point_world: g.point_world, surface: surface_z, yaw })]);
                let stages = self.exec.stages(self.setting, &m, &grips);
                let checked = stages.and_then(|s| {
                    check_stages(&self.exec.envelope, s.clone(), self.exec.link)?;
                    match self.ahead {
                        Some(ahead) => self.place_ahead(ahead, arm, g, surface_z, yaw, &s),
                        None => Ok(()),
                    }
                });
                match checked {
                    Ok(()) => return Ok(()),
                    Err(e) => {
                        first.get_or_insert(e);
                    }
                }
            }
        }
        Err(first.unwrap_or_default())
    }
}

impl OrganizeExecutor<'_> {
    /// The motion that lays a misfolded object flat: both hands take two far-apart points of
    /// its outline (the left hand the one further left), lift it [`FLATTEN_LIFT`] so the
    /// folded cloth falls open, draw apart by [`FLATTEN_STRETCH`] each, and lay it down moving
    /// [`FLATTEN_LAY`] across their line, towards the arms, as they lower; then let go and
    /// park. The points are the two farthest apart, else the object's left and right ends,
    /// else those of its half nearer the arms: the first pair, inset and yaw whose every
    /// motion the envelope allows.
    #[allow(clippy::type_complexity)]
    fn flatten_motion(&self, frame: &Frame) -> Result<(BTreeMap<Arm, [f64; 3]>, Vec<Stage>, f64, f64), ExecError> {
        let pts = self.object_on_table(frame).ok_or_else(|| {
            ExecError::new(format!("frame {}: no object stands out of the table to lay flat", frame.id))
        })?;
        let near_x = mean(&pts)[0];
        let near: Vec<[f64; 2]> = pts.iter().copied().filter(|p| p[0] <= near_x).collect();
        let ends = |pts: &[[f64; 2]]| -> Option<([f64; 2], [f64; 2])> {
            let by_y = |a: &&[f64; 2], b: &&[f64; 2]| a[1].total_cmp(&b[1]);
            Some((*pts.iter().max_by(by_y)?, *pts.iter().min_by(by_y)?))
        };
        let pairs: Vec<([f64; 2], [f64; 2])> =
            [farthest_pair(&pts), ends(&pts), ends(&near)].into_iter().flatten().collect();
        let table = self.calibration.cell.table_z;
        let f = Frames { calibration: self.calibration };
        let m = &self.motion;
        let mut refused = String::new();
        for (a, b) in pairs {
            let (left, right) = if a[1] >= b[1] { (a, b) } else { (b, a) };
            let (dx, dy) = (left[0] - right[0], left[1] - right[1]);
            let span = dx.hypot(dy);
            if span < 0.1 {
                if refused.is_empty() {
                    refused = format!("points {span:.3} m apart: too close for two hands");
                }
                continue;
            }
            // Outwards for each hand, and across their line towards the arms' bases (-x).
            let out = [dx / span, dy / span];
            let across = if -out[1] <= 0.0 { [-out[1], out[0]] } else { [out[1], -out[0]] };
            let across = if across[0].abs() < 1e-3 { [0.0, 0.0] } else { across };
            let sign = |arm: Arm| if arm == Arm::Left { 1.0 } else { -1.0 };
            let up = |arm: Arm, p: [f64; 3]| {
                let s = sign(arm) * FLATTEN_STRETCH;
                [p[0] + out[0] * s, p[1] + out[1] * s, table + FLATTEN_LIFT]
            };
            for inset in FLATTEN_INSETS.iter().filter(|&&i| 2.0 * i < span - 0.05) {
                let grips: BTreeMap<Arm, [f64; 3]> = [
                    (Arm::Left, [left[0] - out[0] * inset, left[1] - out[1] * inset, table]),
                    (Arm::Right, [right[0] + out[0] * inset, right[1] + out[1] * inset, table]),
                ]
                .into_iter()
                .collect();
                for yaw in [0.0, FRAC_PI_2, -FRAC_PI_2, PI] {
                    let takes: Vec<(Arm, [f64; 3], f64, f64)> =
                        grips.iter().map(|(arm, p)| (*arm, *p, table + 0.002, yaw)).collect();
                    let mut stages = m.take(&f, &takes);
                    stages.push(Stage::Motion(super::motions::Phase {
                        name: "lift_open",
                        moves: grips.iter().map(|(arm, p)| (*arm, m.to(&f, *arm, up(*arm, *p), yaw))).collect(),
                    }));
                    let ends: Vec<(Arm, f64, [f64; 3])> = grips
                        .iter()
                        .map(|(arm, p)| {
                            let q = up(*arm, *p);
                            let lay = [q[0] + across[0] * FLATTEN_LAY, q[1] + across[1] * FLATTEN_LAY, table + m.lift];
                            (*arm, yaw, lay)
                        })
                        .collect();
                    stages.push(Stage::Motion(super::motions::Phase {
                        name: "lay",
                        moves: ends.iter().map(|&(arm, y, p)| (arm, m.to(&f, arm, p, y))).collect(),
                    }));
                    stages.extend(m.let_go(&f, &ends));
                    match check_stages(&self.envelope, stages.clone(), self.link) {
                        Ok(()) => return Ok((grips, stages, *inset, yaw)),
                        Err(e) if refused.is_empty() => refused = e,
                        Err(_) => {}
                    }
                }
            }
        }
        Err(ExecError::new(format!(
            "no two far-apart points of the object to take within the arms' motions: {refused}"
        )))
    }

    /// Where the arms are now, from their state streams (or where the plan left them).
    fn refresh_tcp(&mut self, plan: &GraspPlan) {
        let calibration = self.calibration;
        self.refresh_tcp_or(|arm| {
            plan.grasps.get(&arm).map(|g| {
                let p = calibration.world_from_base.get(arm) * Point3::from(g.retreat);
                [p.x, p.y, p.z]
            })
        });
    }

    /// Where the arms are now, from their state streams, else where `fallback` says (unchanged
    /// where it says nothing).
    fn refresh_tcp_or(&mut self, fallback: impl Fn(Arm) -> Option<[f64; 3]>) {
        for arm in Arm::BOTH {
            if let Some(p) = self.link.and_then(|l| l.tcp_world(arm, self.calibration)).or_else(|| fallback(arm)) {
                match arm {
                    Arm::Left => self.tcp.left = p,
                    Arm::Right => self.tcp.right = p,
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A grey table with red rectangles on it (x0, y0, x1, y1 pixels), and a blue box.
    fn table_with(rects: &[[u32; 4]], boxed: Option<[u32; 4]>) -> Frame {
        let mut rgb = image::RgbImage::from_pixel(320, 240, image::Rgb([150, 150, 150]));
        let paint = |rgb: &mut image::RgbImage, r: [u32; 4], c: [u8; 3]| {
            for y in r[1]..r[3] {
                for x in r[0]..r[2] {
                    rgb.put_pixel(x, y, image::Rgb(c));
                }
            }
        };
        for r in rects {
            paint(&mut rgb, *r, [200, 40, 40]);
        }
        if let Some(b) = boxed {
            paint(&mut rgb, b, [40, 40, 200]);
        }
        Frame::rgb_only(0, rgb)
    }

    #[test]
    fn a_fold_is_measured_by_the_share_of_its_footprint_at_the_start_it_covers() {
        let flat = table_with(&[[80, 60, 240, 180]], None);
        // Folded right onto left: half the footprint.
        let half = footprint_coverage(&flat, &table_with(&[[80, 60, 160, 180]], None)).unwrap();
        assert!((half - 0.5).abs() < 0.03, "{half}");
        // A box beside the folded cloth stands out with it, but lies off the footprint.
        let boxed = table_with(&[[80, 60, 160, 180]], Some([260, 20, 300, 60]));
        let with_box = footprint_coverage(&flat, &boxed).unwrap();
        assert!((with_box - half).abs() < 0.01, "{with_box} against {half}");
        // A fold that slid back open covers nearly all of it.
        let open = footprint_coverage(&flat, &table_with(&[[80, 60, 232, 180]], None)).unwrap();
        assert!(open > 0.9, "{open}");
        // Nothing stands out of the table: nothing to measure.
        assert_eq!(footprint_coverage(&table_with(&[], None), &flat), None);
    }

    #[test]
    fn the_farthest_pair_is_the_two_points_farthest_apart() {
        let (a, b) = farthest_pair(&[[0.0, 0.0], [0.1, 0.1], [0.4, 0.3], [0.2, 0.0]]).unwrap();
        assert_eq!((a, b), ([0.0, 0.0], [0.4, 0.3]));
        assert_eq!(farthest_pair(&[]), None);
    }

    #[test]
    fn an_object_whose_blocked_candidates_lie_beside_the_bases_is_drawn_away_from_the_arms() {
        let yaml = agdo_core::world::CellLayout::default().calibration_yaml();
        let cal = agdo_core::geometry::parse_calibration(&yaml, "cell.yaml").unwrap();
        let candidate = |p: [f64; 2], blocked: &[Arm]| grasp::CandidateRecord {
            pixel: [0, 0],
            depth_pixel: [0.0, 0.0],
            score: 1.0,
            side_bonus: 0.0,
            region: 1,
            depth: None,
            point_camera: None,
            point_world: Some([p[0], p[1], 0.003]),
            grasp_world: None,
            radius: Some(0.03),
            problem_index: Some(0),
            dropped: None,
            unreachable: blocked.iter().map(|a| (*a, "no joint solution".to_owned())).collect(),
        };
        let motion =
            |arm| grasp::Violation { constraint: "motion".into(), arm: Some(arm), amount: 1.0, message: String::new() };
        // A folded curtain's near right corner, 0.23 m from the right arm's base (0, -0.2):
        // the right arm cannot come down there, the left one cannot lay it beside its base.
        let near = candidate([0.196, -0.32], &[Arm::Left, Arm::Right]);
        let far = candidate([0.403, -0.308], &[]);
        let v = [motion(Arm::Right)];
        let out = drags_away(&cal, &[far.clone(), near.clone()], &v, 0.19);
        assert!(out.is_some());
        // Until the near edge lies 0.3 m out from the bases' line (x = 0).
        assert!((out.unwrap() - 0.11).abs() < 1e-12, "{out:?}");
        // Not when the near edge lies out beyond the bases' reach of a wrist.
        assert!(drags_away(&cal, &[far.clone(), near.clone()], &v, 0.31).is_none());
        // Not when a blocked candidate lies far out (a long garment's waist beyond reach):
        // that one comes within reach only towards the arms.
        let waist = candidate([0.78, -0.09], &[Arm::Left, Arm::Right]);
        assert!(drags_away(&cal, &[near.clone(), waist], &v, 0.19).is_none());
        // Nor beside the base of an arm that could move there, nor with nothing blocked, nor
        // where a candidate lies beyond the reach sphere.
        let beside_left_only = candidate([0.196, -0.32], &[Arm::Left]);
        assert!(drags_away(&cal, &[beside_left_only], &v, 0.19).is_none());
        assert!(drags_away(&cal, &[far], &v, 0.19).is_none());
        let reach = grasp::Violation { constraint: "reach".into(), amount: 0.04, ..motion(Arm::Left) };
        assert!(drags_away(&cal, &[near], &[reach], 0.19).is_none());
    }

    #[test]
    fn a_hand_at_the_edge_of_its_reach_lets_go_drawn_in_where_straight_up_is_refused() {
        let yaml = agdo_core::world::CellLayout::default().calibration_yaml();
        let cal = agdo_core::geometry::parse_calibration(&yaml, "cell.yaml").unwrap();
        let (envelope, _) = crate::cmd::organize::cell_limits(&cal);
        let m = MotionParams::default();
        let f = Frames { calibration: &cal };
        // The left arm (base at (0, 0.2)) down on a dress's shoulder 0.81 m out from its base.
        let at = [(Arm::Left, 0.0, [0.80, 0.083, 0.004])];
        let straight = check_stages(&envelope, m.let_go(&f, &at), None);
        assert!(straight.as_ref().is_err_and(|e| e.contains("retreat motion")), "{straight:?}");
        // Drawn in towards the base as it rises, the retreat is within reach.
        let drawn = check_stages(&envelope, m.let_go_by(&f, &at, RETREAT_WAYS[1]), None);
        assert!(drawn.is_ok(), "{drawn:?}");
        // Along the line from the base, by the distance asked, up by the approach height.
        let (p, base): ([f64; 3], [f64; 2]) = (retreat_end(&m, &f, at, (-0.08, 1.0)), [0.80, 0.083 - 0.2]);
        let out = base[0].hypot(base[1]);
        assert!((p[0].hypot(p[1]) - (out - 0.08)).abs() < 1e-9, "{p:?}");
        assert!((p[1] / p[0] - base[1] / base[0]).abs() < 1e-9, "{p:?}");
        assert!((p[2] - (0.004 + m.approach_height)).abs() < 1e-9, "{p:?}");
        // Near its base, a retreat still moves out a little as it rises, however far in it
        // is asked to draw, and further out when asked; half as high when asked.
        let end = |way| retreat_end(&m, &f, [(Arm::Left, 0.0, [0.3, 0.2, 0.004])], way);
        assert!((end((-0.16, 1.0))[0] - 0.36).abs() < 1e-9, "{:?}", end((-0.16, 1.0)));
        assert!((end((0.08, 1.0))[0] - 0.44).abs() < 1e-9, "{:?}", end((0.08, 1.0)));
        assert!((end((0.0, 0.5))[2] - (0.004 + m.approach_height / 2.0)).abs() < 1e-9, "{:?}", end((0.0, 0.5)));
        // Far out, drawn in no nearer the base than a near retreat starts.
        let p = retreat_end(&m, &f, [(Arm::Left, 0.0, [0.5, 0.2, 0.004])], (-0.16, 1.0));
        assert!((p[0] - 0.45).abs() < 1e-9, "{p:?}");
    }

    /// Where the retreat of a let-go rising `way` ends, base frame.
    fn retreat_end(m: &MotionParams, f: &Frames<'_>, at: [(Arm, f64, [f64; 3]); 1], way: (f64, f64)) -> [f64; 3] {
        let Stage::Motion(retreat) = &m.let_go_by(f, &at, way)[1] else { panic!("no retreat") };
        let agdo_robots::Action::MoveCartesian { pose, .. } = &retreat.moves[0].1 else { panic!("{retreat:?}") };
        pose.position
    }

    #[test]
    fn the_place_ahead_lays_a_point_across_the_objects_middle() {
        // Curtains centred at (0.43, 0.0), folded right (-y) onto left (+y).
        let step = StepId::new("place_left").unwrap();
        let ahead = PlaceAhead { step, centre: [0.43, 0.0], across: [0.0, 1.0], extent: 0.33 };
        let far_right = ahead.target([0.625, -0.32, 0.002]);
        assert!((far_right[0] - 0.625).abs() < 1e-12 && (far_right[1] - 0.32).abs() < 1e-12 && far_right[2] == 0.002);
        // A point beyond the object's far side is laid no farther than the object reaches.
        let beyond = ahead.target([0.625, -0.5, 0.002]);
        assert!((beyond[1] - 0.33).abs() < 1e-12, "{beyond:?}");
        // Top (+x) onto bottom: mirrored in x about the centre.
        let down = PlaceAhead { across: [-1.0, 0.0], extent: 0.3, ..ahead };
        let t = down.target([0.68, 0.237, 0.0]);
        assert!((t[0] - 0.18).abs() < 1e-12 && (t[1] - 0.237).abs() < 1e-12);
    }

    #[test]
    fn a_fold_across_the_table_is_not_laid_beside_the_arms_base() {
        let yaml = agdo_core::world::CellLayout::default().calibration_yaml();
        let cal = agdo_core::geometry::parse_calibration(&yaml, "cell.yaml").unwrap();
        // The folded pants' right hem corner, laid on the left one 0.20 m in front of the left
        // arm's base (at y = 0.2): refused for the left arm, not for the right one.
        let (right, left) = ([0.20, -0.07, 0.0], [0.20, 0.167, 0.0]);
        let d = laid_across_beside_base(&cal, Arm::Left, right, left).unwrap();
        assert!((d - 0.2).abs() < 0.01, "{d}");
        assert!(laid_across_beside_base(&cal, Arm::Right, right, left).is_none());
        // Drawn 0.1 m away from the bases first, the same fold lays it 0.30 m out: fine.
        assert!(laid_across_beside_base(&cal, Arm::Left, [0.3, -0.07, 0.0], [0.3, 0.167, 0.0]).is_none());
        // A waist carried down onto the hem beside the base runs along the table: a fold that
        // ends a little above the hem there (the place's inset), not refused here.
        assert!(laid_across_beside_base(&cal, Arm::Left, [0.74, 0.10, 0.0], [0.20, 0.12, 0.0]).is_none());
    }

    #[test]
    fn a_place_that_turns_the_held_cloth_end_for_end_is_told_from_a_fold_and_a_carry() {
        // Long trousers held at the waist (near) and the hem (far) of the right leg.
        let held = [[0.25, -0.09, 0.0], [0.78, -0.10, 0.0]];
        // Folded onto the left leg, each hand on its own end: no reversal.
        assert!(!reverses(held, [[0.25, 0.10, 0.0], [0.78, 0.10, 0.0]]));
        // Carried 0.3 m to the left: none either.
        assert!(!reverses(held, [[0.25, 0.21, 0.0], [0.78, 0.20, 0.0]]));
        // The waist's hand at the hem and the hem's at the waist: reversed.
        assert!(reverses(held, [[0.78, 0.10, 0.0], [0.25, 0.10, 0.0]]));
        // Sleeves brought in to the middle from either side keep their order.
        assert!(!reverses([[0.4, 0.375, 0.0], [0.4, -0.375, 0.0]], [[0.58, 0.079, 0.0], [0.58, -0.079, 0.0]]));
    }

    #[test]
    fn a_grasp_on_a_strap_above_a_hole_holds_a_loop_running_along_the_strap() {
        // A bag seen from above: a body 0.3 m wide below y = 0.1 and a strap 4 cm wide round a
        // window 0.16 x 0.10 m above it, sampled every 4 mm.
        let (mut cloth, mut holes) = (Vec::new(), Vec::new());
        for i in -50..=50 {
            for j in -10..=60 {
                let p = [f64::from(j) * 0.004, f64::from(i) * 0.004];
                let window = p[0] >= 0.1 && p[0] < 0.2 && p[1].abs() < 0.08;
                let strap = p[0] >= 0.1 && p[0] < 0.24 && p[1].abs() < 0.12;
                if window {
                    holes.push(p);
                } else if p[0] < 0.1 && p[1].abs() <= 0.15 || strap {
                    cloth.push(p);
                }
            }
        }
        // Taken at the middle of the strap's top: it runs along y, across the way to the window.
        let s = loop_strand(&cloth, &holes, [0.22, 0.0]).unwrap();
        assert!((s.sin().abs() - 1.0).abs() < 1e-6, "{s}");
        // On a side of the strap, it runs along x.
        let s = loop_strand(&cloth, &holes, [0.15, 0.10]).unwrap();
        assert!(s.sin().abs() < 0.1, "{s}");
        // Taken on the body far from the window, or on a bag without one, no loop.
        assert_eq!(loop_strand(&cloth, &holes, [-0.05, 0.0]), None);
        let solid: Vec<[f64; 2]> = cloth.iter().chain(&holes).copied().collect();
        assert_eq!(loop_strand(&solid, &[], [0.22, 0.0]), None);
        // A speck of table at the grasp is no loop.
        assert_eq!(loop_strand(&solid, &[[0.22, 0.004]], [0.22, 0.0]), None);
    }

    #[test]
    fn a_roll_lays_the_tip_towards_the_far_end_not_back_onto_a_bent_object() {
        // A sock lying as an L: the leg along x from the heel (x = 0.3) up to the cuff
        // (x = 0.6), the foot along -y from the heel to the toe (y = -0.2), 6 cm wide.
        let mut sock = Vec::new();
        for i in 0..=30 {
            for j in 0..=6 {
                sock.push([0.3 + 0.01 * f64::from(i), 0.03 - 0.01 * f64::from(j)]);
            }
        }
        for i in 0..=6 {
            for j in 0..=17 {
                sock.push([0.3 + 0.01 * f64::from(i), -0.03 - 0.01 * f64::from(j)]);
            }
        }
        let n = sock.len() as f64;
        let centre = [sock.iter().map(|p| p[0]).sum::<f64>() / n, sock.iter().map(|p| p[1]).sum::<f64>() / n];
        let toe = [0.33, -0.19];
        let t = roll_target(Some(&sock), toe, centre);
        // Towards the cuff's far corner (0.6, 0.03): up onto the leg, not along the foot
        // onto the heel as a fold towards the centre would.
        let far = [0.6, 0.03];
        for k in 0..2 {
            assert!((t[k] - (toe[k] + ROLL_SHARE * (far[k] - toe[k]))).abs() < 1e-9, "{t:?}");
        }
        assert!(t[0] > 0.45, "the tip rolls up onto the leg: {t:?}");
        // A straight tie: 0.6 of the way to its far end is past its middle; with no outline
        // the far end mirrors the tip across the centre.
        let tie: Vec<[f64; 2]> = (0..=50).map(|i| [0.2 + 0.01 * f64::from(i), 0.0]).collect();
        let t = roll_target(Some(&tie), [0.2, 0.0], [0.45, 0.0]);
        assert!((t[0] - 0.5).abs() < 1e-9 && t[1].abs() < 1e-12, "{t:?}");
        let t = roll_target(None, [0.2, 0.0], [0.45, 0.0]);
        assert!((t[0] - 0.5).abs() < 1e-9 && t[1].abs() < 1e-12, "{t:?}");
    }

    #[test]
    fn a_pull_draws_a_held_object_out_and_only_straightens_one_it_lets_go() {
        // A 0.6 m sheet centred at the origin, taken 0.05 m in from its near edge (-x).
        let sheet = [[-0.3, -0.2], [0.3, -0.2], [0.3, 0.2], [-0.3, 0.2]];
        let (grasp, centre) = ([-0.25, 0.0], [0.0, 0.0]);
        // Handed on: its trailing edge (0.55 m behind the grasp) is to pass it; the longest
        // pull caps that.
        assert_eq!(pull_distance(Some(&sheet), grasp, centre, 0.08), MAX_PULL);
        let short = [[-0.3, -0.02], [-0.27, -0.02], [-0.27, 0.02], [-0.3, 0.02]];
        let d = pull_distance(Some(&short), [-0.29, 0.0], [-0.285, 0.0], 0.08);
        assert!((d - 0.08).abs() < 1e-12, "at least the nominal pull: {d}");
        let tab = [[-0.3, -0.1], [-0.1, -0.1], [-0.1, 0.1], [-0.3, 0.1]];
        let d = pull_distance(Some(&tab), [-0.29, 0.0], [-0.2, 0.0], 0.08);
        assert!((d - (0.19 + PULL_MARGIN)).abs() < 1e-12, "past its trailing edge: {d}");
        // Let go: the nominal straightening pull, however large the object.
        assert_eq!(pull_distance(None, grasp, centre, 0.08), 0.08);
    }

    #[test]
    fn a_turned_yaw_stays_within_a_half_turn_either_way() {
        assert!((turned(0.0, FRAC_PI_2) - FRAC_PI_2).abs() < 1e-12);
        assert!((turned(3.0, FRAC_PI_2) - (3.0 + FRAC_PI_2 - 2.0 * PI)).abs() < 1e-12);
        assert!((turned(-3.0, -FRAC_PI_2) - (-3.0 - FRAC_PI_2 + 2.0 * PI)).abs() < 1e-12);
        assert!((flip_half_turn(-FRAC_PI_2) - FRAC_PI_2).abs() < 1e-12);
        assert!((flip_half_turn(FRAC_PI_2) + FRAC_PI_2).abs() < 1e-12, "in (-pi, pi]");
        assert!((turned(0.0, PI) - PI).abs() < 1e-12, "pi itself is kept");
    }

    /// Table points filling a polygon (every 2 mm).
    fn filled(poly: &[[f64; 2]]) -> Vec<[f64; 2]> {
        let shape = agdo_core::synth::templates::Shape::Polygon(poly.to_vec());
        let [x0, y0, x1, y1] = shape.bounds();
        let n = |a: f64, b: f64| ((b - a) / 0.002).ceil() as usize;
        (0..=n(x0, x1))
            .flat_map(|i| (0..=n(y0, y1)).map(move |j| [x0 + 0.002 * i as f64, y0 + 0.002 * j as f64]))
            .filter(|p| shape.contains(*p))
            .collect()
    }

    #[test]
    fn a_tip_is_pinched_across_where_both_fingertips_come_down_beside_the_cloth() {
        // A sock's foot along -y, 8.6 cm wide (wider than the hand opens), ending in a toe
        // that narrows over its last 3 cm to a point at y = 0.
        let foot = filled(&[[0.40, 0.20], [0.40, 0.03], [0.443, 0.0], [0.486, 0.03], [0.486, 0.20]]);
        let grasp = [0.443, 0.027];
        let (p, closing) = tip_pinch(&foot, grasp, 0.04).expect("a pinch across the toe");
        // Across the foot (the fingers close along x), nearer the point where the toe is
        // narrow enough, and still on the cloth.
        assert!(closing.cos().abs() > 0.95, "closing along x: {closing}");
        assert!(p[1] < grasp[1] && p[1] > 0.0, "{p:?}");
        assert!((p[0] - grasp[0]).hypot(p[1] - grasp[1]) <= PINCH_SEARCH + 1e-9);
        // Neither fingertip lands on the cloth; the pads' strip between them holds some.
        let d = [closing.cos(), closing.sin()];
        let on = |q: &[f64; 2], lo: f64, hi: f64| {
            let r = [q[0] - p[0], q[1] - p[1]];
            let (along, across) = (r[0] * d[0] + r[1] * d[1], r[1] * d[0] - r[0] * d[1]);
            across.abs() <= PAD_STRIP && along.abs() >= lo && along.abs() <= hi
        };
        assert!(!foot.iter().any(|q| on(q, 0.04 - FINGERTIP_HALF, 0.04 + FINGERTIP_HALF)));
        assert!(foot.iter().any(|q| on(q, 0.0, 0.01)));
        // Across the middle of the foot no pinch clears; nor within reach of a wide sheet's
        // middle.
        assert!(tip_pinch(&foot, [0.443, 0.15], 0.04).is_none());
        let sheet = filled(&[[0.2, -0.2], [0.6, -0.2], [0.6, 0.2], [0.2, 0.2]]);
        assert!(tip_pinch(&sheet, [0.4, 0.0], 0.04).is_none());
        // The yaw that closes the fingers along world x, for an arm whose base is not turned,
        // is a quarter turn (at yaw 0 they close along y).
        let yaml = agdo_core::world::CellLayout::default().calibration_yaml();
        let c = agdo_core::geometry::parse_calibration(&yaml, "cell.yaml").unwrap();
        let yaw = yaw_closing_along(&c, Arm::Left, 0.0);
        assert!((yaw.abs() - FRAC_PI_2).abs() < 1e-9, "{yaw}");
        assert!(yaw_closing_along(&c, Arm::Right, FRAC_PI_2).abs() < 1e-9);
    }

    #[test]
    fn a_grasp_tried_again_comes_down_further_in_and_guarded_to_the_table() {
        let g = Grip { point_world: [0.7, 0.1, 0.004], surface: 0.012, yaw: 0.3 };
        let s = shifted_in(g, [0.5, 0.1], MISS_SHIFT, 0.0);
        assert!((s.point_world[0] - 0.67).abs() < 1e-12 && (s.point_world[1] - 0.1).abs() < 1e-12, "{s:?}");
        assert_eq!((s.surface, s.yaw, s.point_world[2]), (0.0, 0.3, 0.004));
        // Never past half way to the centre.
        let s = shifted_in(g, [0.68, 0.1], MISS_SHIFT, 0.0);
        assert!((s.point_world[0] - 0.69).abs() < 1e-12, "{s:?}");
    }
}
