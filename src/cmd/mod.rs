//! One module per subcommand.

pub mod assign;
pub mod plan;
pub mod strategies;
pub mod synth;
pub mod metrics;
pub mod ground;
