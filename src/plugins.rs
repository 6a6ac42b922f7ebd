//! The plugin registry of the binary: the core plugins plus those of `agdo-plugins`.

use agdo_core::PluginRegistry;

/// Every grounding plugin the binary can build, by name.
pub fn registry() -> PluginRegistry {
    let mut registry = PluginRegistry::with_core_plugins();
    agdo_plugins::register(&mut registry);
    agdo_robots::remote::register(&mut registry);
    registry
}
