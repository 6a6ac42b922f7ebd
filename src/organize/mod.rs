//! The organize run: frames, the link to the arms, the motions of the actions, the step
//! executor, the simulated cell and the report.

pub mod cell;
pub mod executor;
pub mod frames;
pub mod link;
pub mod motions;
pub mod report;
