//! One module per subcommand.

pub mod assign;
pub mod bench;
pub mod compare;
pub mod demo;
pub mod eval;
pub mod grid;
pub mod ground;
pub mod metrics;
pub mod organize;
pub mod plan;
pub mod replay;
pub mod router;
pub mod serve;
pub mod sim_arms;
pub mod strategies;
pub mod synth;
pub mod train;
