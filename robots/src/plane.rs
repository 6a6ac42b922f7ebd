//! The FR3 command plane: typed messages and key expressions shared by the planner-side
//! client, the simulated arms and the robot-PC driver.
//!
//! Per rig (one dual-arm cell) and arm (`left`, `right`):
//! `<prefix>/<rig>/arm/<arm>/cmd` (queryable, planner to driver, immediate accept/reject
//! reply), `.../status` (command lifecycle events), `.../state` (30-100 Hz state stream),
//! `.../alive` (driver liveliness token) and `<prefix>/<rig>/planner/alive` (planner token,
//! the driver's deadman). Payloads are JSON; the Zenoh encoding carries the schema id
//! (`application/json;fr3.cmd/1`). Poses are in the arm's base frame, metres, quaternions
//! xyzw; times are Unix milliseconds (planner and robot PC keep their clocks in sync).

use agdo_core::Arm;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use serde::{Deserialize, Serialize, de::DeserializeOwned};
use zenoh::bytes::{Encoding, ZBytes};

/// Schema id of commands.
pub const CMD_SCHEMA: &str = "fr3.cmd/1";
/// Schema id of the immediate reply to a command.
pub const REPLY_SCHEMA: &str = "fr3.reply/1";
/// Schema id of lifecycle events.
pub const STATUS_SCHEMA: &str = "fr3.status/1";
/// Schema id of the state stream.
pub const STATE_SCHEMA: &str = "fr3.state/1";

/// Error flags as the robot reports them (franka_ros2 naming).
pub mod error_flag {
    pub const JOINT_POSITION_LIMITS_VIOLATION: &str = "joint_position_limits_violation";
    pub const CARTESIAN_REFLEX: &str = "cartesian_reflex";
    pub const JOINT_REFLEX: &str = "joint_reflex";
    pub const COMMUNICATION_CONSTRAINTS_VIOLATION: &str = "communication_constraints_violation";
    pub const POWER_LIMIT_VIOLATION: &str = "power_limit_violation";
}

/// Why a message of the plane could not be read or a key could not be built.
#[derive(Debug, thiserror::Error)]
pub enum PlaneError {
    #[error("{what}: expected encoding `application/json;{expected}`, got `{got}`")]
    WrongEncoding { what: &'static str, expected: &'static str, got: String },
    #[error("{what}: invalid JSON: {source}")]
    Json { what: &'static str, source: serde_json::Error },
    #[error("{what} `{value}` is invalid: {reason}")]
    BadName { what: &'static str, value: String, reason: &'static str },
    #[error("pose is invalid: {0}")]
    BadPose(&'static str),
    #[error("{what}: {len} bytes, more than the {MAX_MESSAGE_BYTES} a plane message may hold")]
    TooLarge { what: &'static str, len: usize },
}

/// Current time in Unix milliseconds.
pub fn now_ms() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0)
}

fn check_segment(what: &'static str, value: &str, allow_slash: bool) -> Result<(), PlaneError> {
    let bad = |reason| Err(PlaneError::BadName { what, value: value.to_string(), reason });
    if value.is_empty() || value.len() > 64 {
        return bad("must be 1 to 64 characters");
    }
    let ok = value.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-' || (allow_slash && c == '/'));
    if !ok || value.starts_with('/') || value.ends_with('/') || value.contains("//") {
        return bad("use letters, digits, `_` and `-` (and `/` between prefix segments)");
    }
    Ok(())
}

/// A planner's name as it appears in its token key and its commands: 1 to 64 letters,
/// digits, `_` and `-`.
pub fn check_planner_name(name: &str) -> Result<(), PlaneError> {
    check_segment("planner name", name, false)
}

/// Largest plane message read (bytes); a state sample is under 1 KB, a 64-waypoint motion
/// about 8 KB.
pub const MAX_MESSAGE_BYTES: usize = 64 << 10;

/// A command id: 1 to 64 characters of letters, digits, `_`, `-` and `.`; a repeated id is
/// not executed twice.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(transparent)]
pub struct CommandId(String);

impl CommandId {
    pub fn new(value: impl Into<String>) -> Result<Self, PlaneError> {
        let value = value.into();
        let ok = !value.is_empty()
            && value.len() <= 64
            && value.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'));
        if !ok {
            return Err(PlaneError::BadName {
                what: "command id",
                value,
                reason: "must be 1 to 64 letters, digits, `_`, `-` or `.`",
            });
        }
        Ok(Self(value))
    }

    /// `<prefix>-<arm>-<n>` for a prefix of letters and digits (always a valid id).
    pub(crate) fn generated(prefix: &str, arm: Arm, n: u64) -> Self {
        let prefix: String = prefix.chars().filter(|c| c.is_ascii_alphanumeric()).take(16).collect();
        Self(format!("{prefix}-{arm}-{n}"))
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl<'de> Deserialize<'de> for CommandId {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        CommandId::new(String::deserialize(d)?).map_err(serde::de::Error::custom)
    }
}

impl std::fmt::Display for CommandId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// The key expressions of one rig.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RigKeys {
    prefix: String,
    rig: String,
}

impl RigKeys {
    /// Keys under `<prefix>/<rig>`; both are checked (no wildcards, no empty segments).
    pub fn new(prefix: &str, rig: &str) -> Result<Self, PlaneError> {
        check_segment("key prefix", prefix, true)?;
        check_segment("rig name", rig, false)?;
        Ok(Self { prefix: prefix.to_string(), rig: rig.to_string() })
    }

    pub fn rig(&self) -> &str {
        &self.rig
    }
    pub fn prefix(&self) -> &str {
        &self.prefix
    }
    pub fn cmd(&self, arm: Arm) -> String {
        format!("{}/{}/arm/{arm}/cmd", self.prefix, self.rig)
    }
    pub fn status(&self, arm: Arm) -> String {
        format!("{}/{}/arm/{arm}/status", self.prefix, self.rig)
    }
    pub fn state(&self, arm: Arm) -> String {
        format!("{}/{}/arm/{arm}/state", self.prefix, self.rig)
    }
    pub fn alive(&self, arm: Arm) -> String {
        format!("{}/{}/arm/{arm}/alive", self.prefix, self.rig)
    }
    /// The liveliness token of planner `name`: `<prefix>/<rig>/planner/alive/<name>`; the
    /// drivers grant the rig lease to the first planner token they see and count each
    /// planner's own token for the deadman.
    pub fn planner_alive(&self, name: &str) -> String {
        format!("{}/{}/planner/alive/{name}", self.prefix, self.rig)
    }
    /// Every planner token of the rig (`<prefix>/<rig>/planner/alive/*`).
    pub fn planner_alive_all(&self) -> String {
        format!("{}/{}/planner/alive/*", self.prefix, self.rig)
    }
    /// The planner name of a planner token key of this rig, if the key is one.
    pub fn planner_of(&self, key: &str) -> Option<String> {
        let name = key.strip_prefix(&format!("{}/{}/planner/alive/", self.prefix, self.rig))?;
        check_planner_name(name).ok().map(|_| name.to_owned())
    }
    /// Everything of the rig (`<prefix>/<rig>/**`).
    pub fn all(&self) -> String {
        format!("{}/{}/**", self.prefix, self.rig)
    }
    /// The command keys of both arms (`<prefix>/<rig>/arm/*/cmd`).
    pub fn all_cmd(&self) -> String {
        format!("{}/{}/arm/*/cmd", self.prefix, self.rig)
    }
}

/// A pose in the arm's base frame: position in metres, orientation as a unit quaternion xyzw.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pose {
    pub position: [f64; 3],
    /// Quaternion `[x, y, z, w]`.
    pub orientation: [f64; 4],
}

impl Pose {
    /// TCP pointing straight down (rotation of pi about x) at `position`, turned by `yaw` about z.
    pub fn top_down(position: [f64; 3], yaw: f64) -> Self {
        let rot = UnitQuaternion::from_axis_angle(&nalgebra::Vector3::z_axis(), yaw)
            * UnitQuaternion::from_axis_angle(&nalgebra::Vector3::x_axis(), std::f64::consts::PI);
        Self::from_isometry(&Isometry3::from_parts(Translation3::from(position), rot))
    }

    /// A pure translation (identity orientation), e.g. a relative move.
    pub fn translation(offset: [f64; 3]) -> Self {
        Self { position: offset, orientation: [0.0, 0.0, 0.0, 1.0] }
    }

    pub fn from_isometry(iso: &Isometry3<f64>) -> Self {
        let q = iso.rotation.coords;
        let t = iso.translation.vector;
        Self { position: [t.x, t.y, t.z], orientation: [q.x, q.y, q.z, q.w] }
    }

    /// The isometry, with the quaternion normalised; non-finite values or a quaternion far
    /// from unit length are an error.
    pub fn to_isometry(&self) -> Result<Isometry3<f64>, PlaneError> {
        if !self.position.iter().chain(self.orientation.iter()).all(|v| v.is_finite()) {
            return Err(PlaneError::BadPose("position and orientation must be finite"));
        }
        let [x, y, z, w] = self.orientation;
        let quat = Quaternion::new(w, x, y, z);
        let norm = quat.norm();
        if (norm - 1.0).abs() > 1e-3 {
            return Err(PlaneError::BadPose("orientation must be a unit quaternion [x, y, z, w]"));
        }
        Ok(Isometry3::from_parts(Translation3::from(self.position), UnitQuaternion::from_quaternion(quat)))
    }
}

/// Whether a Cartesian target is absolute in the base frame or relative to the current TCP
/// (translation added in the base frame, rotation applied about the TCP).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reference {
    #[default]
    Absolute,
    Relative,
}

/// Resolve a target against the current TCP pose.
pub fn resolve_target(current: &Isometry3<f64>, target: &Isometry3<f64>, reference: Reference) -> Isometry3<f64> {
    match reference {
        Reference::Absolute => *target,
        Reference::Relative => Isometry3::from_parts(
            Translation3::from(current.translation.vector + target.translation.vector),
            current.rotation * target.rotation,
        ),
    }
}

/// Scaling of the robot's velocity, acceleration and jerk limits, each in (0, 1].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Dynamics {
    pub velocity: f64,
    pub acceleration: f64,
    pub jerk: f64,
}

impl Dynamics {
    pub fn uniform(factor: f64) -> Self {
        Self { velocity: factor, acceleration: factor, jerk: factor }
    }
    pub fn largest(&self) -> f64 {
        self.velocity.max(self.acceleration).max(self.jerk)
    }
    pub fn smallest(&self) -> f64 {
        self.velocity.min(self.acceleration).min(self.jerk)
    }
}

impl Default for Dynamics {
    fn default() -> Self {
        Self::uniform(0.2)
    }
}

/// Component of the measured external force at the TCP a guard watches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ForceAxis {
    X,
    Y,
    Z,
    Norm,
}

/// "Stop the motion when |force along axis| exceeds `above_n`" (a franky reaction).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ForceGuard {
    pub axis: ForceAxis,
    pub above_n: f64,
}

/// One Cartesian target of a waypoint motion.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Waypoint {
    pub pose: Pose,
    #[serde(default)]
    pub reference: Reference,
}

/// What a command asks the arm or its gripper to do.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum Action {
    MoveCartesian {
        pose: Pose,
        #[serde(default)]
        reference: Reference,
        #[serde(default)]
        dynamics: Dynamics,
        #[serde(default)]
        guards: Vec<ForceGuard>,
    },
    MoveCartesianWaypoints {
        waypoints: Vec<Waypoint>,
        #[serde(default)]
        dynamics: Dynamics,
        #[serde(default)]
        guards: Vec<ForceGuard>,
    },
    MoveJoints {
        q: [f64; 7],
        #[serde(default)]
        dynamics: Dynamics,
        #[serde(default)]
        guards: Vec<ForceGuard>,
    },
    Stop,
    RecoverErrors,
    GripperHoming,
    GripperMove {
        width: f64,
        speed: f64,
    },
    GripperGrasp {
        width: f64,
        speed: f64,
        force: f64,
        #[serde(default = "default_epsilon")]
        epsilon_inner: f64,
        #[serde(default = "default_epsilon")]
        epsilon_outer: f64,
    },
    GripperStop,
}

fn default_epsilon() -> f64 {
    0.005
}

impl Action {
    /// Short name as on the wire (`move_cartesian`, ...).
    pub fn name(&self) -> &'static str {
        match self {
            Action::MoveCartesian { .. } => "move_cartesian",
            Action::MoveCartesianWaypoints { .. } => "move_cartesian_waypoints",
            Action::MoveJoints { .. } => "move_joints",
            Action::Stop => "stop",
            Action::RecoverErrors => "recover_errors",
            Action::GripperHoming => "gripper_homing",
            Action::GripperMove { .. } => "gripper_move",
            Action::GripperGrasp { .. } => "gripper_grasp",
            Action::GripperStop => "gripper_stop",
        }
    }

    /// Whether the action moves the arm (and so needs a fresh state stream and a live planner).
    pub fn moves_arm(&self) -> bool {
        matches!(self, Action::MoveCartesian { .. } | Action::MoveCartesianWaypoints { .. } | Action::MoveJoints { .. })
    }

    /// Stop actions preempt whatever runs and are always accepted.
    pub fn is_stop(&self) -> bool {
        matches!(self, Action::Stop | Action::GripperStop)
    }
}

/// A command to one arm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Command {
    pub command_id: CommandId,
    pub arm: Arm,
    /// When the planner issued it (Unix ms).
    pub issued_at_ms: u64,
    /// When it must have finished (Unix ms); the driver aborts it past this.
    pub deadline_ms: u64,
    pub action: Action,
    /// The planner that sent it (its token name): the drivers refuse every command but a
    /// stop from a planner that does not hold the rig lease.
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "planner_name")]
    pub planner: Option<String>,
}

fn planner_name<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<String>, D::Error> {
    let name = Option::<String>::deserialize(d)?;
    if let Some(n) = &name {
        check_planner_name(n).map_err(serde::de::Error::custom)?;
    }
    Ok(name)
}

/// The driver's immediate answer to a command.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommandReply {
    pub command_id: CommandId,
    pub arm: Arm,
    pub accepted: bool,
    /// Why it was refused.
    #[serde(default)]
    pub reason: Option<String>,
    /// The id was seen before: nothing new is executed, `last_status` tells where it stands.
    #[serde(default)]
    pub duplicate: bool,
    #[serde(default)]
    pub last_status: Option<Lifecycle>,
}

/// Stages of a command's life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Lifecycle {
    Accepted,
    Executing,
    Succeeded,
    Aborted,
    Canceled,
    Rejected,
}

impl Lifecycle {
    pub fn is_terminal(self) -> bool {
        matches!(self, Lifecycle::Succeeded | Lifecycle::Aborted | Lifecycle::Canceled | Lifecycle::Rejected)
    }
}

/// One lifecycle event of a command, published on `.../status`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StatusEvent {
    pub command_id: CommandId,
    pub arm: Arm,
    pub status: Lifecycle,
    pub stamp_ms: u64,
    /// Error flags of the robot at the time (see [`error_flag`]).
    #[serde(default)]
    pub errors: Vec<String>,
    #[serde(default)]
    pub reason: Option<String>,
    /// Index of the force guard that ended the motion, if one did.
    #[serde(default)]
    pub guard_triggered: Option<usize>,
}

/// Robot modes as the FR3 reports them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RobotMode {
    Other,
    Idle,
    Move,
    Guiding,
    Reflex,
    UserStopped,
    AutomaticErrorRecovery,
}

/// The gripper as last measured.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GripperState {
    pub width: f64,
    pub is_grasped: bool,
}

/// One sample of the state stream of an arm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmState {
    pub arm: Arm,
    pub seq: u64,
    pub stamp_ms: u64,
    pub mode: RobotMode,
    pub q: [f64; 7],
    pub dq: [f64; 7],
    pub tcp: Pose,
    pub gripper: GripperState,
    #[serde(default)]
    pub errors: Vec<String>,
    /// The command being executed, if any.
    #[serde(default)]
    pub active_command: Option<CommandId>,
    /// The planner holding the rig lease, if any.
    #[serde(default, deserialize_with = "planner_name")]
    pub lease_holder: Option<String>,
}

/// A message type of the plane with its schema id.
pub trait PlaneMessage: Serialize + DeserializeOwned {
    const SCHEMA: &'static str;
    const WHAT: &'static str;
}
impl PlaneMessage for Command {
    const SCHEMA: &'static str = CMD_SCHEMA;
    const WHAT: &'static str = "command";
}
impl PlaneMessage for CommandReply {
    const SCHEMA: &'static str = REPLY_SCHEMA;
    const WHAT: &'static str = "command reply";
}
impl PlaneMessage for StatusEvent {
    const SCHEMA: &'static str = STATUS_SCHEMA;
    const WHAT: &'static str = "status event";
}
impl PlaneMessage for ArmState {
    const SCHEMA: &'static str = STATE_SCHEMA;
    const WHAT: &'static str = "arm state";
}

/// The Zenoh encoding of a message type: `application/json;<schema>`.
pub fn encoding_of<M: PlaneMessage>() -> Encoding {
    Encoding::APPLICATION_JSON.with_schema(M::SCHEMA)
}

/// Serialise a message to its payload.
pub fn encode<M: PlaneMessage>(msg: &M) -> Result<ZBytes, PlaneError> {
    serde_json::to_vec(msg).map(ZBytes::from).map_err(|source| PlaneError::Json { what: M::WHAT, source })
}

/// Read a message, checking the encoding's schema id first.
pub fn decode<M: PlaneMessage>(payload: &ZBytes, encoding: Option<&Encoding>) -> Result<M, PlaneError> {
    let got = encoding.map(|e| e.to_string()).unwrap_or_default();
    if got != format!("application/json;{}", M::SCHEMA) {
        return Err(PlaneError::WrongEncoding { what: M::WHAT, expected: M::SCHEMA, got });
    }
    decode_json(&payload.to_bytes())
}

/// Read a message from JSON bytes (no encoding check), at most [`MAX_MESSAGE_BYTES`].
pub fn decode_json<M: PlaneMessage>(bytes: &[u8]) -> Result<M, PlaneError> {
    if bytes.len() > MAX_MESSAGE_BYTES {
        return Err(PlaneError::TooLarge { what: M::WHAT, len: bytes.len() });
    }
    serde_json::from_slice(bytes).map_err(|source| PlaneError::Json { what: M::WHAT, source })
}

/// Zenoh ends a query that ran out of time with an error reply of its own, whose payload is
/// `Timeout` (no node of this project answers an error with that word alone).
pub(crate) fn is_zenoh_timeout(error: &zenoh::query::ReplyError) -> bool {
    error.payload().to_bytes().as_ref() == b"Timeout"
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn command_json_round_trips_and_rejects_unknown_fields() {
        let cmd = Command {
            command_id: CommandId::new("pick-1.approach").unwrap(),
            arm: Arm::Left,
            issued_at_ms: 10,
            deadline_ms: 20,
            action: Action::MoveCartesian {
                pose: Pose::top_down([0.4, 0.1, 0.2], 0.3),
                reference: Reference::Absolute,
                dynamics: Dynamics::uniform(0.3),
                guards: vec![ForceGuard { axis: ForceAxis::Z, above_n: 5.0 }],
            },
            planner: Some("ws-1".into()),
        };
        let bytes = encode(&cmd).unwrap();
        let back: Command = decode(&bytes, Some(&encoding_of::<Command>())).unwrap();
        assert_eq!(back, cmd);
        let text = String::from_utf8(bytes.to_bytes().to_vec()).unwrap();
        assert!(text.contains("\"type\":\"move_cartesian\""), "{text}");
        let bad = text.replace("\"arm\":\"left\"", "\"arm\":\"left\",\"speed\":3");
        assert!(decode_json::<Command>(bad.as_bytes()).is_err());
        let wrong = decode::<Command>(&bytes, Some(&encoding_of::<ArmState>()));
        assert!(matches!(wrong, Err(PlaneError::WrongEncoding { .. })));
    }

    #[test]
    fn names_are_validated() {
        assert!(CommandId::new("").is_err());
        assert!(CommandId::new("a/b").is_err());
        assert!(RigKeys::new("agdo", "cell*").is_err());
        assert!(RigKeys::new("lab//x", "cell").is_err());
        let keys = RigKeys::new("lab/agdo", "cell-1").unwrap();
        assert_eq!(keys.cmd(Arm::Right), "lab/agdo/cell-1/arm/right/cmd");
        assert_eq!(keys.planner_alive("ws-1"), "lab/agdo/cell-1/planner/alive/ws-1");
        assert_eq!(keys.planner_of("lab/agdo/cell-1/planner/alive/ws-1").as_deref(), Some("ws-1"));
        assert_eq!(keys.planner_of("lab/agdo/cell-1/planner/alive/a/b"), None);
        assert_eq!(keys.planner_of("lab/agdo/cell-2/planner/alive/ws-1"), None);
    }

    #[test]
    fn pose_checks_quaternion() {
        let bad = Pose { position: [0.0; 3], orientation: [0.0, 0.0, 0.0, 0.5] };
        assert!(bad.to_isometry().is_err());
        let nan = Pose { position: [f64::NAN, 0.0, 0.0], orientation: [0.0, 0.0, 0.0, 1.0] };
        assert!(nan.to_isometry().is_err());
        let down = Pose::top_down([0.3, 0.0, 0.4], 0.0).to_isometry().unwrap();
        assert!((down.rotation * nalgebra::Vector3::z() + nalgebra::Vector3::z()).norm() < 1e-9);
    }
}
