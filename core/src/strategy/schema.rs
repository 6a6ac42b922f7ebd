//! The strategy file format as strict serde types (`deny_unknown_fields`). These raw types
//! mirror the YAML one to one and generate the JSON schema checked in at
//! `schemas/strategy.schema.json`; `super::load` turns them into a validated [`super::Strategy`].
//!
//! ```
//! let yaml = r#"
//! category: towel
//! plans:
//!   - id: fold
//!     steps:
//!       - { id: grasp_right, prompt: pick, arms: both, regions: 2, action: grasp, side: right }
//!       - { id: place_left, prompt: place, arms: both, regions: 2, action: place, continues: grasp_right }
//! "#;
//! let file: agdo_core::strategy::schema::StrategyFile = serde_yaml::from_str(yaml).unwrap();
//! assert_eq!(file.plans[0].steps.len(), 2);
//! ```

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// One object category's organizing strategy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct StrategyFile {
    /// Object category this strategy organizes (AGDDO15 name, e.g. `short_T-shirt`).
    pub category: String,
    /// What the strategy does, for people.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
    /// Default minimum grounding confidence of every step that sets none (0 when absent).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_confidence: Option<f32>,
    /// Alternative plans; the planner tries them by ascending `preference`.
    pub plans: Vec<PlanSpec>,
    /// What an organized object looks like, scored at the end of a run in the simulated cell
    /// (see `agdo_core::score`); a plan's own `goal` takes its place when that plan ran.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal: Option<crate::score::Goal>,
}

/// One way of organizing the object: a graph of steps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PlanSpec {
    /// Plan id, unique in the file.
    pub id: String,
    /// Lower is tried first; defaults to the plan's position in the file.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preference: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
    /// The plan's steps; order dependencies are given by `after` and `continues`.
    pub steps: Vec<StepSpec>,
    /// The goal when this plan ran, if it differs from the strategy's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal: Option<crate::score::Goal>,
}

/// One grounded action of a plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct StepSpec {
    /// Step id, unique in the whole file.
    pub id: String,
    /// The verb-noun prompt asked of the grounding plugin (e.g. `grasp_sleeve`).
    pub prompt: String,
    /// Which arms act.
    pub arms: ArmsSpec,
    /// How many contact regions the step needs (1 or 2); a bimanual step needs 2.
    pub regions: u8,
    /// What the step does physically.
    pub action: ActionSpec,
    /// Steps of the same plan that must be done before this one.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub after: Vec<String>,
    /// The step whose held cloth this one carries on (a place after a grasp): implies `after`,
    /// the same arms, and being skipped when that step was skipped.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub continues: Option<String>,
    /// An optional step is skipped, not a reason to leave the plan, when it cannot be grounded.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub optional: bool,
    /// How many times to re-ground (on a new frame) before giving up on the step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub retries: Option<u32>,
    /// Minimum grounding confidence in [0, 1]; below it the step is retried, skipped (optional)
    /// or the planner takes the next plan.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_confidence: Option<f32>,
    /// Where on the object the contact regions are expected, by the convention "pick on the
    /// right side, place on the left, right-to-left and top-to-bottom".
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub side: Option<SideSpec>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
}

/// Which arms act in a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ArmsSpec {
    Left,
    Right,
    /// Both arms at once (bimanual, two regions).
    Both,
    /// Whichever single arm the assignment finds best.
    Either,
}

/// The physical action of a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ActionSpec {
    /// Close the gripper on the cloth and lift it.
    Grasp,
    /// Carry held cloth to the grounded place, lower and release.
    Place,
    /// Open the gripper where it is.
    Release,
    /// Grasp and drag along the table.
    Pull,
    /// Carry held cloth to a hook or rail and release it there.
    Hang,
    /// Roll the object up from the grounded region.
    Roll,
    /// Clip held cloth to a clip or rail.
    Clip,
}

/// Expected side of the object for the contact regions, in the image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum SideSpec {
    Left,
    Right,
    Top,
    Bottom,
    Center,
}

/// The JSON schema of the strategy format, pretty-printed.
pub fn json_schema() -> String {
    let schema = schemars::schema_for!(StrategyFile);
    let mut s = serde_json::to_string_pretty(&schema).unwrap_or_default();
    s.push('\n');
    s
}
