//! One module per subcommand.

pub mod assign;
pub mod demo;
pub mod organize;
pub mod plan;
pub mod replay;
pub mod strategies;
pub mod synth;
pub mod metrics;
pub mod ground;
pub mod sim_arms;
pub mod serve;
pub mod train;
pub mod eval;
pub mod compare;
