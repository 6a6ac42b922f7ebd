//! agdo-plugins: grounding plugins that need libtorch (OS-AGDO, OOAL through tch) or OpenCV
//! (ORB keypoints, the heuristic baseline). Each registers under its name in the core
//! [`agdo_core::PluginRegistry`].

use agdo_core::PluginRegistry;

pub mod cpu;
pub mod heuristic;
pub mod learned;
pub mod models;
pub mod train;

/// The tch crate the networks are written in, for callers that handle their tensors.
pub use tch;

/// Register every plugin of this crate.
pub fn register(registry: &mut PluginRegistry) {
    learned::register(registry);
    registry.register(heuristic::NAME, |cfg| Ok(Box::new(heuristic::HeuristicPlugin::from_config(cfg)?)));
}

/// The libtorch version this crate was built against, e.g. for `agdo --version` reports.
pub fn libtorch_threads() -> i32 {
    tch::get_num_threads()
}
