//! The plugin registry of the binary: the core plugins plus those of `agdo-plugins`.

use agdo_core::PluginRegistry;

/// Every grounding plugin the binary can build, by name.
pub fn registry() -> PluginRegistry {
    let mut registry = PluginRegistry::with_core_plugins();
    agdo_plugins::register(&mut registry);
    agdo_robots::remote::register(&mut registry);
    registry
}

/// Build the named plugin and say on standard error which precision a learned one computes in
/// (and why: `--precision auto` takes bf16 only where the CPU has native bf16 matrix support).
pub fn create(
    name: &str,
    cfg: &agdo_core::PluginConfig,
) -> Result<Box<dyn agdo_core::GroundingPlugin>, agdo_core::GroundingError> {
    let plugin = registry().create(name, cfg)?;
    if let Some((precision, why)) = plugin.precision() {
        tracing::info!(plugin = name, %precision, %why, "precision");
        eprintln!("{name}: computing in {precision} ({why})");
    }
    Ok(plugin)
}
