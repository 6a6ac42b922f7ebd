//! The arm motions of the organizing actions, as phases of commands in each arm's base frame:
//!
//! - taking cloth (`grasp`, and the start of `pull` and `roll`): open, approach from above, a
//!   guarded descent to contact (aimed `contact_depth` below the measured cloth surface, never
//!   below the cell's floor, stopping when the fingers meet the table with more than
//!   `contact_force`), close, then the grasp check, then a short lift;
//! - folding (`place` of held cloth, and `roll`): the held point carried along a half circle
//!   about the fold line (halfway between where it was grasped and where it goes), radius the
//!   distance from that line, so the cloth turns over instead of being dragged; a straight
//!   lift-move-lower path drags the cloth;
//! - hanging (`hang`, `clip`): up beside the nearest rail, over it, down its far side, so the
//!   cloth drapes over the bar; cloth held by a loop (a bag's strap, a mask's ear loop) is
//!   instead threaded onto the nearest wall hook: the wrist turned so that the loop hangs
//!   across the peg, in front of its tip with the peg at the height of the loop's opening,
//!   along the peg, and down until the loop rests on it;
//! - pulling (`pull`): the held point drawn away from the object's centre along the table,
//!   far enough that the object's trailing edge passes where it was taken (at least
//!   `pull_distance`; and up, when it stays held for a later step);
//! - letting go: open, straight up, then to the arm's park pose out of the camera's view.

use agdo_core::Arm;
use agdo_core::geometry::{Calibration, HookSpec, PerArm, RailSpec};
use agdo_robots::{Action, Dynamics, ForceAxis, ForceGuard, Pose, Reference};
use nalgebra::Point3;
use std::f64::consts::PI;

/// How far above what stands on the table (a mug, a box, up to this high) cloth carried to a
/// rail hangs from the hand, metres.
pub const CARRY_CLEARANCE: f64 = 0.15;
/// How far above the bar a drape crosses it, metres: just above, so that the cloth hanging
/// from the hand is laid over the bar rather than swung over it.
pub const DRAPE_CROSSING: f64 = 0.03;

/// How far below the hand a loop held at its top is threaded onto a hook's peg (m): below
/// where the pinch draws the loop's strands together, above where a bag's strap (12 to 17 cm)
/// or a mask's ear loop (4 to 6 cm, stretched to about 10 by the mask's weight) meets the body.
pub const HOOK_DROP: f64 = 0.075;
/// How far in front of a hook's tip the loop is lowered to the peg's height, and how far past
/// the tip it is carried along the peg (m).
pub const HOOK_LEAD: f64 = 0.08;
pub const HOOK_ON: f64 = 0.10;

/// Motion constants of the organizing actions.
#[derive(Debug, Clone, serde::Serialize)]
pub struct MotionParams {
    pub open_width: f64,
    pub gripper_speed: f64,
    pub grasp_force: f64,
    pub dynamics: f64,
    /// How far below the measured surface a guarded descent aims (m).
    pub contact_depth: f64,
    /// Force that ends a guarded descent (N).
    pub contact_force: f64,
    /// Lowest TCP height of the cell, world frame (the table minus a margin).
    pub floor_world_z: f64,
    /// Lift after a grasp, above the grasp point (m).
    pub lift: f64,
    /// Height above the target surface where held cloth is let go (m).
    pub release_height: f64,
    /// Height of the approach and retreat points above a grasp (m).
    pub approach_height: f64,
    /// How far a pull draws the cloth (m).
    pub pull_distance: f64,
    /// Where each arm waits out of the camera's view, base frame.
    pub park: Option<PerArm<[f64; 3]>>,
    /// Narrowest gripper width that counts as holding cloth (m): cloth is 1 to 3 mm thick
    /// per layer, fingers closed on nothing read about 0.
    pub grasp_min_width: f64,
    /// Height of a fold's arc over its radius: 1 is a half circle. For a drape, the share of
    /// the lift that carries the hanging cloth clear of the table's clutter it makes.
    pub arc_height: f64,
    /// How far a fold's target is drawn back towards where the cloth was taken (m): a fold
    /// that ends at the edge of the arm's reach (next to its base) still ends within the
    /// target's region, a little short.
    pub place_inset: f64,
}

impl Default for MotionParams {
    fn default() -> Self {
        Self {
            open_width: 0.08,
            gripper_speed: 0.1,
            grasp_force: 20.0,
            dynamics: 0.2,
            contact_depth: 0.008,
            contact_force: 5.0,
            floor_world_z: 0.0,
            lift: 0.04,
            release_height: 0.02,
            approach_height: 0.08,
            pull_distance: 0.08,
            park: None,
            grasp_min_width: 0.0006,
            arc_height: 1.0,
            place_inset: 0.0,
        }
    }
}

/// How far a retreat moves away from the arm's base as it rises (m) ...
const RETREAT_OUTWARD: f64 = 0.06;
/// ... when it starts nearer to the base than this (m, horizontally).
const RETREAT_NEAR: f64 = 0.45;
/// Ways a retreat may rise after letting go, tried in turn until the envelope takes one: how
/// far it moves further out from the arm's base as it rises (m; negative: drawn in), and the
/// share of the approach height it rises by. An arm stretched to the edge of its reach cannot
/// rise straight up with its gripper pointing down, but can as it draws in; one folded close
/// to its base can as it moves out, or rises less.
pub const RETREAT_WAYS: [(f64, f64); 7] =
    [(0.0, 1.0), (-0.08, 1.0), (-0.16, 1.0), (0.08, 1.0), (0.0, 0.5), (-0.08, 0.5), (0.08, 0.5)];

/// Park poses out of a downward camera's view: behind the cloth area and outside, high up.
pub fn default_park() -> PerArm<[f64; 3]> {
    PerArm { left: [0.15, 0.35, 0.45], right: [0.15, -0.35, 0.45] }
}

/// One phase: commands that run on their arms at the same time.
#[derive(Debug, Clone)]
pub struct Phase {
    pub name: &'static str,
    pub moves: Vec<(Arm, Action)>,
}

/// What a step does, in order: motion phases, and the check that the fingers hold cloth.
#[derive(Debug, Clone)]
pub enum Stage {
    Motion(Phase),
    CheckGrasp,
}

/// World and base frames of the cell.
pub struct Frames<'a> {
    pub calibration: &'a Calibration,
}

impl Frames<'_> {
    pub fn to_base(&self, arm: Arm, p: [f64; 3]) -> [f64; 3] {
        let b = self.calibration.world_to_base(arm, Point3::new(p[0], p[1], p[2]));
        [b.x, b.y, b.z]
    }
}

/// One arm's fold: (arm, held point now, where it grasped, target, yaw), world frame.
pub type Fold = (Arm, [f64; 3], [f64; 3], [f64; 3], f64);

impl MotionParams {
    fn mv(&self, p: [f64; 3], yaw: f64, guards: Vec<ForceGuard>) -> Action {
        Action::MoveCartesian {
            pose: Pose::top_down(p, yaw),
            reference: Reference::Absolute,
            dynamics: Dynamics::uniform(self.dynamics),
            guards,
        }
    }

    fn path(&self, points: &[[f64; 3]], yaw: f64) -> Action {
        Action::MoveCartesianWaypoints {
            waypoints: points
                .iter()
                .map(|p| agdo_robots::plane::Waypoint { pose: Pose::top_down(*p, yaw), reference: Reference::Absolute })
                .collect(),
            dynamics: Dynamics::uniform(self.dynamics),
            guards: Vec::new(),
        }
    }

    /// A move to a world point.
    pub fn to(&self, f: &Frames<'_>, arm: Arm, p: [f64; 3], yaw: f64) -> Action {
        self.mv(f.to_base(arm, p), yaw, Vec::new())
    }

    pub fn open(&self) -> Action {
        Action::GripperMove { width: self.open_width, speed: self.gripper_speed }
    }

    pub fn close(&self) -> Action {
        Action::GripperGrasp {
            width: 0.0,
            speed: self.gripper_speed,
            force: self.grasp_force,
            epsilon_inner: 0.005,
            epsilon_outer: self.open_width,
        }
    }

    /// Take cloth at each arm's grasp: (arm, grasp point world, measured surface z world, yaw).
    pub fn take(&self, f: &Frames<'_>, grasps: &[(Arm, [f64; 3], f64, f64)]) -> Vec<Stage> {
        let each = |name, g: &dyn Fn(Arm, [f64; 3], f64, f64) -> Action| {
            Stage::Motion(Phase { name, moves: grasps.iter().map(|&(a, p, s, y)| (a, g(a, p, s, y))).collect() })
        };
        let guard = vec![ForceGuard { axis: ForceAxis::Z, above_n: self.contact_force }];
        vec![
            each("open", &|_, _, _, _| self.open()),
            each("approach", &|a, p, _, y| {
                self.mv(f.to_base(a, [p[0], p[1], p[2] + self.approach_height]), y, Vec::new())
            }),
            each("descend", &|a, p, s, y| {
                let z = (s - self.contact_depth).max(self.floor_world_z + 0.001);
                self.mv(f.to_base(a, [p[0], p[1], z]), y, guard.clone())
            }),
            each("grasp", &|_, _, _, _| self.close()),
            Stage::CheckGrasp,
            // Straight up from where the fingers closed, to the lift above the surface.
            each("lift", &|a, p, s, y| self.mv(f.to_base(a, [p[0], p[1], s + self.lift]), y, Vec::new())),
        ]
    }

    /// Points of a fold: from `from` (the held point now), along the half circle (or, with
    /// `arc_height` below 1, the half ellipse) about the line halfway between `grasped` (where
    /// the cloth was taken) and `target`, ending `release_height` above `target`. World frame.
    pub fn fold_arc(&self, from: [f64; 3], grasped: [f64; 3], target: [f64; 3]) -> Vec<[f64; 3]> {
        let (dx, dy) = (target[0] - grasped[0], target[1] - grasped[1]);
        let r = 0.5 * (dx * dx + dy * dy).sqrt();
        let base_z = grasped[2].max(target[2]);
        let end = [target[0], target[1], target[2] + self.release_height];
        if r < 0.02 {
            return vec![[from[0], from[1], from[2].max(end[2] + 0.05)], end];
        }
        let c = [0.5 * (grasped[0] + target[0]), 0.5 * (grasped[1] + target[1])];
        // The arc's height: the circle's, or a flatter half ellipse where the arm cannot reach
        // over a full one.
        let height = r * self.arc_height.clamp(0.3, 1.0);
        let lifted = (from[2] - base_z).max(0.0).min(height);
        let start = (lifted / height).asin();
        let n = 8;
        let mut out = Vec::with_capacity(n + 1);
        for k in 1..=n {
            let t = start + (PI - start) * k as f64 / n as f64;
            let h = (height * t.sin()).max(0.0);
            let p = [c[0] - (dx / 2.0) * t.cos(), c[1] - (dy / 2.0) * t.cos(), base_z + h.max(self.release_height)];
            out.push(p);
        }
        if let Some(last) = out.last_mut() {
            *last = end;
        }
        out
    }

    /// Fold held cloth onto each arm's target.
    pub fn fold(&self, f: &Frames<'_>, folds: &[Fold]) -> Vec<Stage> {
        let moves = folds
            .iter()
            .map(|&(a, now, grasped, target, yaw)| {
                let pts: Vec<[f64; 3]> =
                    self.fold_arc(now, grasped, target).into_iter().map(|p| f.to_base(a, p)).collect();
                (a, self.path(&pts, yaw))
            })
            .collect();
        vec![Stage::Motion(Phase { name: "fold", moves })]
    }

    /// Drape held cloth over `rail`: up until the cloth hanging from the hand (`hanging`
    /// long) clears what stands on the table, across to beside the rail, down to just above
    /// the bar, over it, and down its far side by half the hanging length, so that about as
    /// much cloth hangs on either side and neither pulls the other off. Also returns where the
    /// hand ends, world frame.
    pub fn drape(
        &self,
        f: &Frames<'_>,
        arm: Arm,
        now: [f64; 3],
        rail: &RailSpec,
        yaw: f64,
        hanging: f64,
    ) -> (Vec<Stage>, [f64; 3]) {
        // The far side is away from the arm's base across the rail, in y.
        let base_y = f.calibration.world_from_base.get(arm).translation.vector.y;
        let far_side = if rail.y >= base_y { 1.0 } else { -1.0 };
        let pts = self.drape_points(now, rail, far_side, f.calibration.cell.table_z, hanging);
        let end = pts[pts.len() - 1];
        let pts: Vec<[f64; 3]> = pts.iter().map(|p| f.to_base(arm, *p)).collect();
        (vec![Stage::Motion(Phase { name: "drape", moves: vec![(arm, self.path(&pts, yaw))] })], end)
    }

    /// The waypoints of a drape (world): up to the carry height, across to beside the rail,
    /// down to just above the bar, over it, and down its far side (`far_side` is +1 where
    /// that lies towards +y). The carry height clears the table's clutter under cloth
    /// `hanging` long by the share `arc_height` of the lift that takes; the descent on the far
    /// side is half the hanging length, above the table and below the bar.
    pub fn drape_points(
        &self,
        now: [f64; 3],
        rail: &RailSpec,
        far_side: f64,
        table: f64,
        hanging: f64,
    ) -> [[f64; 3]; 5] {
        let x = now[0].clamp(rail.x - rail.length / 2.0 + 0.05, rail.x + rail.length / 2.0 - 0.05);
        let over = rail.z + rail.radius + DRAPE_CROSSING;
        let carry = self.carry_height(over, table, hanging);
        let down = (over - hanging / 2.0).clamp(table + 0.05, rail.z - 0.03);
        [
            [now[0], now[1], carry],
            [x, rail.y - far_side * 0.06, carry],
            [x, rail.y - far_side * 0.06, over],
            [x, rail.y + far_side * 0.05, over],
            [x, rail.y + far_side * 0.05, down],
        ]
    }

    /// How high held cloth `hanging` long is carried to a fixture crossed at `low`: no lower
    /// than that, and up by the share `arc_height` of the lift that clears the table's clutter.
    fn carry_height(&self, low: f64, table: f64, hanging: f64) -> f64 {
        let clear = table + hanging + CARRY_CLEARANCE;
        low.max(low + self.arc_height.clamp(0.0, 1.0) * (clear - low))
    }

    /// Thread a loop held at its top onto `hook`: up until the cloth hanging from the hand
    /// (`hanging` long) clears what stands on the table, across to in front of the hook's tip
    /// with the wrist turned to `thread_yaw` on the way (the loop then hangs across the peg),
    /// down until the peg is [`HOOK_DROP`] below the hand, along the peg, and down until the
    /// loop's top rests on it. Also returns where the hand ends, world frame.
    pub fn thread(
        &self,
        f: &Frames<'_>,
        arm: Arm,
        now: [f64; 3],
        hook: &HookSpec,
        thread_yaw: f64,
        hanging: f64,
    ) -> (Vec<Stage>, [f64; 3]) {
        let pts = self.thread_points(now, hook, f.calibration.cell.table_z, hanging);
        let end = pts[pts.len() - 1];
        let pts: Vec<[f64; 3]> = pts.iter().map(|p| f.to_base(arm, *p)).collect();
        // The wrist turns on the way up, in free air; the rest keeps the loop across the peg.
        let stages = vec![
            Stage::Motion(Phase { name: "carry", moves: vec![(arm, self.mv(pts[0], thread_yaw, Vec::new()))] }),
            Stage::Motion(Phase { name: "thread", moves: vec![(arm, self.path(&pts[1..], thread_yaw))] }),
        ];
        (stages, end)
    }

    /// The waypoints of a thread onto a hook (world): up to the carry height (as a drape's)
    /// on the way (halfway across: straight above a far grasp, the wrist would be out of
    /// reach that high), in front of the tip, down to the threading height, along the peg,
    /// down onto it.
    ///
    /// The arms move from waypoint to waypoint in joint space, so the TCP strays from the
    /// straight line between them: after the carry, the way is laid every 2 cm, so that the
    /// loop, a few centimetres across, meets the peg where it is aimed and stays on it.
    pub fn thread_points(&self, now: [f64; 3], hook: &HookSpec, table: f64, hanging: f64) -> Vec<[f64; 3]> {
        let at = hook.z + HOOK_DROP;
        let carry = self.carry_height(at, table, hanging);
        let on = threaded_x(hook);
        let front = hook.x - HOOK_LEAD;
        let corners = [
            [(now[0] + front) / 2.0, (now[1] + hook.y) / 2.0, carry],
            [front, hook.y, carry],
            [front, hook.y, at],
            [on, hook.y, at],
            [on, hook.y, hook.z + hook.radius + 0.01],
        ];
        let mut pts = vec![corners[0]];
        for w in corners.windows(2) {
            let d = ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2) + (w[1][2] - w[0][2]).powi(2)).sqrt();
            let n = (d / 0.02).ceil().max(1.0) as usize;
            pts.extend((1..=n).map(|k| {
                let t = k as f64 / n as f64;
                std::array::from_fn(|i| w[0][i] + (w[1][i] - w[0][i]) * t)
            }));
        }
        pts
    }

    /// Draw held cloth away from `centre` along the table, each arm by its distance; `lift`
    /// raises it as it goes. Also returns where each hand ends (arm, yaw, world position).
    #[allow(clippy::type_complexity)]
    pub fn pull(
        &self,
        f: &Frames<'_>,
        pulls: &[(Arm, [f64; 3], [f64; 2], f64, f64)],
        lift: f64,
    ) -> (Vec<Stage>, Vec<(Arm, f64, [f64; 3])>) {
        let mut ends = Vec::new();
        let mut moves = Vec::new();
        for &(a, now, centre, yaw, distance) in pulls {
            let (dx, dy) = (now[0] - centre[0], now[1] - centre[1]);
            let n = (dx * dx + dy * dy).sqrt().max(1e-6);
            let p = [now[0] + dx / n * distance, now[1] + dy / n * distance, now[2] + lift];
            ends.push((a, yaw, p));
            moves.push((a, self.mv(f.to_base(a, p), yaw, Vec::new())));
        }
        (vec![Stage::Motion(Phase { name: "pull", moves })], ends)
    }

    /// Let go where each arm is (arm, yaw, world position): open, straight up by the approach
    /// height, then to the park pose.
    pub fn let_go(&self, f: &Frames<'_>, arms: &[(Arm, f64, [f64; 3])]) -> Vec<Stage> {
        self.let_go_by(f, arms, RETREAT_WAYS[0])
    }

    /// As [`Self::let_go`], the retreat rising one of [`RETREAT_WAYS`]: `(out, rise)`, moved
    /// `out` further from each arm's base (drawn in when negative, never to within
    /// `RETREAT_NEAR` of it from beyond) and up by `rise` of the approach height.
    pub fn let_go_by(&self, f: &Frames<'_>, arms: &[(Arm, f64, [f64; 3])], (shift, rise): (f64, f64)) -> Vec<Stage> {
        // Up, and a little away from the arm's base: close to the base, straight up would fold
        // the elbow past its limit.
        let up = |a: Arm, y: f64, p: [f64; 3]| {
            let b = f.calibration.world_from_base.get(a).translation.vector;
            let (dx, dy) = (p[0] - b.x, p[1] - b.y);
            let n = (dx * dx + dy * dy).sqrt().max(1e-6);
            let out = if n < RETREAT_NEAR { RETREAT_OUTWARD + shift.max(0.0) } else { shift.max(RETREAT_NEAR - n) };
            let q = [p[0] + dx / n * out, p[1] + dy / n * out, p[2] + self.approach_height * rise];
            self.mv(f.to_base(a, q), y, Vec::new())
        };
        let mut out = vec![
            Stage::Motion(Phase { name: "release", moves: arms.iter().map(|&(a, _, _)| (a, self.open())).collect() }),
            Stage::Motion(Phase { name: "retreat", moves: arms.iter().map(|&(a, y, p)| (a, up(a, y, p))).collect() }),
        ];
        out.extend(self.park(&arms.iter().map(|&(a, _, _)| a).collect::<Vec<_>>()));
        out
    }

    /// Move arms to their park poses, if the cell has them.
    pub fn park(&self, arms: &[Arm]) -> Vec<Stage> {
        let Some(park) = &self.park else { return Vec::new() };
        vec![Stage::Motion(Phase {
            name: "park",
            moves: arms.iter().map(|&a| (a, self.mv(*park.get(a), 0.0, Vec::new()))).collect(),
        })]
    }
}

/// The rail nearest to `p` among those `arm` is closest to.
pub fn nearest_rail(rails: &[RailSpec], calibration: &Calibration, arm: Arm, p: [f64; 3]) -> Option<RailSpec> {
    nearest(rails, |r| [r.x, r.y], calibration, arm, p)
}

/// The hook an arm hangs on: as [`nearest_rail`], by where the peg is threaded.
pub fn nearest_hook(hooks: &[HookSpec], calibration: &Calibration, arm: Arm, p: [f64; 3]) -> Option<HookSpec> {
    nearest(hooks, |h| [threaded_x(h), h.y], calibration, arm, p)
}

/// Where along a hook's peg a loop is threaded to: [`HOOK_ON`] past the tip, at least 5 cm
/// short of the mount.
fn threaded_x(hook: &HookSpec) -> f64 {
    hook.x + HOOK_ON.min(hook.length - 0.05)
}

/// The fixture nearest the arm's base, ties broken by the hand's position `p`.
fn nearest<T: Copy>(
    items: &[T],
    at: impl Fn(&T) -> [f64; 2],
    calibration: &Calibration,
    arm: Arm,
    p: [f64; 3],
) -> Option<T> {
    let base = calibration.world_from_base.get(arm).translation.vector;
    let d = |t: &T| {
        let q = at(t);
        (q[0] - base.x).hypot(q[1] - base.y) + 0.2 * (q[0] - p[0]).hypot(q[1] - p[1])
    };
    items.iter().min_by(|a, b| d(a).total_cmp(&d(b))).copied()
}

/// The wrist yaw that turns a loop held at yaw `yaw`, whose strand at the grasp ran along the
/// world angle `strand` on the table, to hang across a hook's peg (the peg along world x: the
/// strand along world y, the loop's opening facing along the peg): the least turn, or the
/// turn half a revolution the other way where that keeps the wrist nearer its middle.
pub fn thread_yaw(yaw: f64, strand: f64) -> f64 {
    let turn = (std::f64::consts::FRAC_PI_2 - strand).rem_euclid(PI);
    let turn = if turn > std::f64::consts::FRAC_PI_2 { turn - PI } else { turn };
    let a = yaw + turn;
    let b = a - PI * a.signum();
    if a.abs() > 2.0 && b.abs() < a.abs() { b } else { a }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn a_drape_carries_the_cloth_clear_of_the_table_and_leaves_half_on_either_side() {
        let m = MotionParams::default();
        let rail = RailSpec { x: 0.45, y: -0.64, z: 0.26, length: 0.36, radius: 0.012 };
        // A bag 0.45 m long from its strap, taken at (0.68, -0.02).
        let pts = m.drape_points([0.68, -0.02, 0.04], &rail, -1.0, 0.0, 0.45);
        let over = 0.26 + 0.012 + DRAPE_CROSSING;
        // Carried with its lowest point 15 cm above the table, to beside the rail's near side.
        assert!((pts[0][2] - 0.60).abs() < 1e-9 && pts[1][2] == pts[0][2], "{pts:?}");
        assert!((pts[1][1] - (-0.58)).abs() < 1e-9 && (pts[1][0] - 0.58).abs() < 1e-9, "{pts:?}");
        // Down to just above the bar, over it, and down its far side by half the length.
        assert_eq!((pts[2][2], pts[3][2]), (over, over));
        assert!((pts[3][1] - (-0.69)).abs() < 1e-9);
        assert!((pts[4][2] - (over - 0.225)).abs() < 1e-9, "{pts:?}");
        // Without the share of the lift, the carry is at the crossing height; a short cloth
        // ends just below the bar, a long one 5 cm above the table.
        let low = MotionParams { arc_height: 0.0, ..m.clone() };
        assert_eq!(low.drape_points([0.68, -0.02, 0.04], &rail, -1.0, 0.0, 0.45)[0][2], over);
        assert_eq!(m.drape_points([0.5, 0.0, 0.04], &rail, -1.0, 0.0, 0.05)[4][2], 0.26 - 0.03);
        assert_eq!(m.drape_points([0.5, 0.0, 0.04], &rail, -1.0, 0.0, 0.9)[4][2], 0.05);
    }

    #[test]
    fn a_loop_is_threaded_onto_the_hook_from_its_tip_and_lowered_onto_the_peg() {
        let m = MotionParams::default();
        let hook = HookSpec { x: 0.5, y: 0.6, z: 0.42, length: 0.22, radius: 0.008, tip_rise: 0.03 };
        // A bag 0.45 m long from its strap, taken at (0.68, -0.02).
        let pts = m.thread_points([0.68, -0.02, 0.04], &hook, 0.0, 0.45);
        // Lifted on the way until its lowest point is 15 cm above the table, then to in front
        // of the tip at that height.
        assert!((pts[0][2] - 0.60).abs() < 1e-9, "{pts:?}");
        assert!((pts[0][0] - 0.55).abs() < 1e-9 && (pts[0][1] - 0.29).abs() < 1e-9, "{pts:?}");
        let front = [0.5 - HOOK_LEAD, 0.6, pts[0][2]];
        assert!(pts.iter().any(|p| (0..3).all(|i| (p[i] - front[i]).abs() < 1e-9)), "{pts:?}");
        // Every 2 cm at most after the carry.
        let step = |w: &[[f64; 3]]| {
            ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2) + (w[1][2] - w[0][2]).powi(2)).sqrt()
        };
        assert!(pts[1..].windows(2).all(|w| step(w) <= 0.02 + 1e-9), "{pts:?}");
        // Down in front of the tip until the peg is at the loop's opening, along the peg at
        // that height, down onto it.
        let at = 0.42 + HOOK_DROP;
        let along: Vec<&[f64; 3]> = pts.iter().filter(|p| (p[2] - at).abs() < 1e-9).collect();
        assert!((along[0][0] - (0.5 - HOOK_LEAD)).abs() < 1e-9 && along.iter().all(|p| p[1] == 0.6), "{pts:?}");
        let (on, last) = (along[along.len() - 1], pts[pts.len() - 1]);
        assert!((on[0] - 0.6).abs() < 1e-9 && (last[0] - 0.6).abs() < 1e-9, "{pts:?}");
        assert!(last[2] > 0.42 + 0.008 && last[2] < at - 0.05, "{pts:?}");
        // A short hook is threaded no farther than 5 cm short of its wall.
        let short = HookSpec { length: 0.1, ..hook };
        let pts = m.thread_points([0.68, -0.02, 0.04], &short, 0.0, 0.45);
        assert!((pts[pts.len() - 1][0] - 0.55).abs() < 1e-9, "{pts:?}");
    }

    #[test]
    fn the_wrist_turns_a_held_loop_across_the_peg_by_the_least_turn() {
        use std::f64::consts::FRAC_PI_2;
        let close = |a: f64, b: f64| (a - b).abs() < 1e-9;
        // A strap that ran along world y already hangs across a peg along x.
        assert!(close(thread_yaw(0.3, FRAC_PI_2), 0.3));
        assert!(close(thread_yaw(0.3, -FRAC_PI_2), 0.3));
        // An ear loop whose strand ran along x: a quarter turn, the nearer way.
        assert!(close(thread_yaw(0.0, 0.0), FRAC_PI_2));
        assert!(close(thread_yaw(0.0, 0.2), FRAC_PI_2 - 0.2));
        assert!(close(thread_yaw(0.0, -0.2), -FRAC_PI_2 + 0.2));
        // Near the wrist's end the other half turn does as well.
        assert!(close(thread_yaw(2.2, 0.5), 2.2 + FRAC_PI_2 - 0.5 - PI));
    }

    #[test]
    fn a_fold_arc_turns_about_the_midline_and_ends_above_the_target() {
        let m = MotionParams::default();
        let grasped = [0.5, -0.2, 0.002];
        let target = [0.5, 0.2, 0.004];
        let pts = m.fold_arc([0.5, -0.2, 0.042], grasped, target);
        assert_eq!(pts.len(), 8);
        // Every point lies on the circle about the midline (radius 0.2) or above the release height.
        for p in &pts[..pts.len() - 1] {
            let r = (p[1].powi(2) + (p[2] - 0.004).powi(2)).sqrt();
            assert!((r - 0.2).abs() < 0.01 || p[2] <= 0.004 + m.release_height + 1e-9, "{p:?} r {r}");
        }
        let top = pts.iter().map(|p| p[2]).fold(0.0, f64::max);
        assert!((top - 0.204).abs() < 0.01, "apex {top}");
        assert_eq!(pts.last().copied(), Some([0.5, 0.2, 0.004 + m.release_height]));
        // Monotone progress across the fold line.
        assert!(pts.windows(2).all(|w| w[1][1] >= w[0][1] - 1e-12));
    }
}
