//! The integration tests of agdo, one binary with a module per area.

mod assign;
mod common;
mod data;
mod models;
mod organize;
mod planner;
mod remote;
mod robots;
mod strategies;
mod train;
