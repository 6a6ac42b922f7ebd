//! agdo-robots: the Franka Research 3 side of agdo. FR3 kinematics (`kinematics`), the typed
//! Zenoh command plane (`plane`), the safety envelope every command must fit (`safety`), the
//! planner's client of a dual-arm rig (`client`), simulated arms that serve the same plane
//! (`sim`), Zenoh settings and loopback sessions (`config`) and the RGB-D frame messages of
//! the camera node (`camera`), and the process and client of the simulated cell's world (`world`). The robot-PC driver for real arms (franky) and the RealSense
//! camera node are Python programs under `robots/driver` and `robots/camera`.

pub mod camera;
pub mod client;
pub mod clock;
pub mod config;
pub mod kinematics;
pub mod lease;
pub mod plane;
pub mod readers;
pub mod remote;
pub mod safety;
pub mod sim;
pub mod site;
pub mod world;

pub use client::{ArmClient, ClientError, ClientOptions, Outcome, RigClient};
pub use clock::Clock;
pub use config::{ConfigError, LoopbackPair, Role, Settings};
pub use kinematics::{Fr3Kinematics, IkError, JointLimits, Joints, RobotSystem};
pub use plane::{
    Action, ArmState, Command, CommandId, CommandReply, Dynamics, ForceAxis, ForceGuard, Lifecycle, Pose, Reference,
    RigKeys, StatusEvent,
};
pub use safety::{Refusal, SafetyEnvelope};
pub use sim::{Fault, SimOptions, SimRig};
/// The Zenoh crate this plane is built on, for callers that open their own sessions.
pub use zenoh;
