//! The integration tests of agdo, one binary with a module per area.

mod common;
mod data;
mod models;
mod planner;
mod strategies;
