//! The organize run: frames, the link to the arms, the step executor and the report.

pub mod executor;
pub mod frames;
pub mod link;
pub mod report;
