//! The simulated cell's one clock. With the in-process arms, one tick is: move the simulated
//! clock on by `dt`, advance both arms' controllers by `dt` (they publish their state stamped
//! with the new time), then bring the world to the same time with the arms where their
//! controllers put them (`<prefix>/<rig>/world/step`). The world answers what closing grippers
//! caught, which the arms take before the next tick, and whether it published a frame.
//!
//! Time moves only while the cell is asked to act: while a command runs
//! ([`Lockstep::run_while_active`]) or while the planner waits for a settled frame
//! ([`Lockstep::run_until_frame`]); while the planner thinks, the cell stands still. So the
//! cloth's state at every grounding and the commands' outcomes depend on the scene, the seed
//! and the commands alone, not on how busy the machine is. A tick is driven from one task at a
//! time (the driver sits behind a mutex).

use super::{RigTicker, SimError};
use crate::clock::Clock;
use crate::world::{Caught, WorldError};
use agdo_core::Arm;
use agdo_core::world::WorldKeys;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::time::Duration;

/// Why the clock could not tick.
#[derive(Debug, thiserror::Error)]
pub enum LockstepError {
    #[error(transparent)]
    Arms(#[from] SimError),
    #[error("the simulated cell's world did not step: {0}")]
    Query(#[from] WorldError),
    #[error("the simulated cell's world failed: {0}")]
    World(String),
    #[error("{what} did not happen within {sim_ms} ms of simulated time")]
    Timeout { what: String, sim_ms: u64 },
}

/// A frame the world published in a tick.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FrameNote {
    pub seq: u64,
    pub stamp_ms: u64,
    pub settled: bool,
    pub arms_still: bool,
    /// The 98th percentile of the cloth's vertex speeds when the frame was taken (m/s): what
    /// the world's settle rule compares with `settle_speed`.
    #[serde(default)]
    pub settling_speed_mps: f64,
}

#[derive(Debug, Deserialize)]
struct StepAnswer {
    #[serde(default)]
    caught: BTreeMap<String, Caught>,
    /// Height of the surface under each arm's fingertips, its base frame.
    #[serde(default)]
    surface: BTreeMap<String, f64>,
    /// Width still held by each arm whose grip lost cloth in this tick.
    #[serde(default)]
    held: BTreeMap<String, f64>,
    frame: Option<FrameNote>,
    error: Option<String>,
}

/// What one tick did.
#[derive(Debug, Clone)]
pub struct TickOutcome {
    /// The simulated time after the tick (Unix ms).
    pub t_ms: u64,
    /// Whether either arm still runs a command.
    pub active: bool,
    pub frame: Option<FrameNote>,
}

/// The lockstep driver of a simulated cell.
pub struct Lockstep {
    session: zenoh::Session,
    keys: WorldKeys,
    clock: Clock,
    ticker: RigTicker,
    dt_ms: u64,
    /// Closing grippers the world has not answered yet, per arm.
    waiting: BTreeMap<Arm, crate::plane::CommandId>,
    /// How long (wall time) one world step may take before the world counts as lost.
    pub step_timeout: Duration,
}

impl Lockstep {
    /// Drive `ticker`'s arms and the world of `keys` on `clock` (which must be simulated), in
    /// ticks of `dt_ms`.
    pub fn new(session: zenoh::Session, keys: WorldKeys, clock: Clock, ticker: RigTicker, dt_ms: u64) -> Self {
        Self {
            session,
            keys,
            clock,
            ticker,
            dt_ms: dt_ms.max(1),
            waiting: BTreeMap::new(),
            step_timeout: Duration::from_secs(60),
        }
    }

    /// One tick: the arms, then the world, to the next instant of the clock.
    pub async fn tick(&mut self) -> Result<TickOutcome, LockstepError> {
        let t_ms = self.clock.advance(self.dt_ms);
        let reports = self.ticker.tick(self.dt_ms as f64 / 1000.0).await?;
        let mut arms = serde_json::Map::new();
        let mut catch = serde_json::Map::new();
        for r in &reports {
            let moving = r.state.dq.iter().any(|v| v.abs() > 0.005);
            arms.insert(
                r.arm.to_string(),
                serde_json::json!({
                    "position": r.state.tcp.position, "orientation": r.state.tcp.orientation,
                    "width": r.state.gripper.width, "moving": moving,
                }),
            );
            if let Some(c) = &r.catch {
                catch.insert(r.arm.to_string(), serde_json::json!({"opening": c.opening, "force": c.force}));
                self.waiting.insert(r.arm, c.id.clone());
            }
        }
        let payload = serde_json::json!({"t_ms": t_ms, "arms": arms, "catch": catch}).to_string();
        let answer: StepAnswer =
            crate::world::query_json(&self.session, &self.keys.step(), Some(payload), self.step_timeout).await?;
        let arm_of = |name: &str| match name {
            "left" => Some(Arm::Left),
            "right" => Some(Arm::Right),
            _ => None,
        };
        for (name, caught) in &answer.caught {
            let Some(arm) = arm_of(name) else { continue };
            if let Some(id) = self.waiting.remove(&arm) {
                self.ticker.caught(arm, id, Ok(caught.width));
            }
        }
        for (name, z) in &answer.surface {
            if let Some(arm) = arm_of(name) {
                self.ticker.surface(arm, *z);
            }
        }
        for (name, width) in &answer.held {
            if let Some(arm) = arm_of(name) {
                tracing::debug!(%arm, width, "cloth slipped from the grip");
                self.ticker.held(arm, *width);
            }
        }
        if let Some(reason) = answer.error {
            for (arm, id) in std::mem::take(&mut self.waiting) {
                self.ticker.caught(arm, id, Err(reason.clone()));
            }
            return Err(LockstepError::World(reason));
        }
        let active = reports.iter().any(|r| r.active) || !self.waiting.is_empty();
        Ok(TickOutcome { t_ms, active, frame: answer.frame })
    }

    /// Tick while either arm runs a command (at most `limit` of simulated time); the tick
    /// count.
    pub async fn run_while_active(&mut self, limit: Duration) -> Result<u64, LockstepError> {
        let end = self.clock.now_ms() + limit.as_millis() as u64;
        let mut n = 0;
        loop {
            let outcome = self.tick().await?;
            n += 1;
            if !outcome.active {
                return Ok(n);
            }
            if outcome.t_ms >= end {
                return Err(LockstepError::Timeout {
                    what: "the commands' end".into(),
                    sim_ms: limit.as_millis() as u64,
                });
            }
        }
    }

    /// Tick until the world publishes a frame stamped after `not_before_ms` with the cloth
    /// settled and the arms still (at most `limit` of simulated time); that frame's note.
    pub async fn run_until_frame(&mut self, not_before_ms: u64, limit: Duration) -> Result<FrameNote, LockstepError> {
        let end = self.clock.now_ms() + limit.as_millis() as u64;
        let mut newest = None;
        loop {
            let outcome = self.tick().await?;
            if let Some(f) = outcome.frame {
                if f.stamp_ms > not_before_ms && f.settled && f.arms_still {
                    return Ok(f);
                }
                newest = Some(f);
            }
            if outcome.t_ms >= end {
                let seen = match newest {
                    Some(f) => format!(
                        " (newest frame seq {} stamped {}: settled {}, arms still {}, cloth speed {:.3} m/s at the 98th percentile)",
                        f.seq, f.stamp_ms, f.settled, f.arms_still, f.settling_speed_mps
                    ),
                    None => " (no frame published)".into(),
                };
                return Err(LockstepError::Timeout {
                    what: format!("a settled frame after {not_before_ms}{seen}"),
                    sim_ms: limit.as_millis() as u64,
                });
            }
        }
    }
}
