//! The integration tests of agdo, one binary with a module per area.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod assign;
mod bench;
mod cell;
mod common;
mod console;
mod data;
mod faults;
mod hardening;
mod models;
mod organize;
mod planner;
mod ray;
mod remote;
mod robots;
mod site;
mod strategies;
mod train;
mod world;
mod world_data;
