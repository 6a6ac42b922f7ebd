//! agdo-core: the model-free heart of the agdo planner.
//!
//! It holds the organizing strategies as validated graphs (`strategy`), the contract every
//! grounding plugin implements (`grounding`), the planner that walks a strategy and asks a
//! plugin where each verb-noun prompt applies (`planner`), the run record it writes
//! (`record`), and a scripted plugin that replays heatmaps for tests and demos (`scripted`).
//! It never links libtorch, OpenCV or zenoh, so it builds and tests in seconds.

pub mod confine;
pub mod dataset;
pub mod eval;
pub mod frame;
pub mod geometry;
pub mod grasp;
pub mod grounding;
pub mod heatmap;
pub mod ids;
pub mod inputs;
pub mod metrics;
pub mod overlay;
pub mod planner;
pub mod plot;
pub mod readers;
pub mod record;
pub mod score;
pub mod scripted;
pub mod strategy;
pub mod synth;
pub mod vocab;
pub mod weights;
pub mod world;

pub use frame::{DepthImage, Frame, FrameReadError, Intrinsics};
pub use grounding::{
    BatchRequest, Expectation, Grounding, GroundingError, GroundingPlugin, PluginConfig, PluginRegistry, Precision,
    PrecisionChoice,
};
pub use heatmap::{Heatmap, HeatmapSummary};
pub use ids::{Affordance, Arm, Category, IdError, StepId};
pub use strategy::{Action, Arms, Plan, Step, Strategy, StrategyError};
