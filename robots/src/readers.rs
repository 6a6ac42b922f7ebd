//! Every reader of outside input in agdo-robots, in one place (as `agdo_core::readers` is
//! for the core): command-plane messages on both sides, planner token keys, the settings
//! file, the grounding service's wire format and RGB-D frame messages. Each returns a typed
//! error naming what is wrong instead of panicking; [`targets`] names the entry points the
//! fuzz targets, the property tests and the crash regressions call.

pub use crate::camera::decode_frame as decode_rgbd_frame;
pub use crate::config::Settings;
pub use crate::plane::{decode as decode_plane_message, decode_json as decode_plane_json};
pub use crate::remote::wire::{decode_describe, decode_error, decode_reply, decode_request};

/// Parse JSON5 settings text (`origin` names the source in errors).
pub fn parse_settings(text: &str, origin: &str) -> Result<Settings, crate::config::ConfigError> {
    Settings::parse(text, origin)
}

/// One entry point per reader, taking raw bytes and ignoring the answer.
pub mod targets {
    use crate::config::Role;
    use crate::plane::{ArmState, Command, CommandReply, RigKeys, StatusEvent, decode_json};
    use crate::safety::SafetyEnvelope;

    /// A reader entry point.
    pub type Target = fn(&[u8]);

    /// Every reader of this crate, by fuzz target name.
    pub const TARGETS: &[(&str, Target)] =
        &[("settings", settings), ("plane", plane), ("remote_wire", remote_wire), ("camera_frame", camera_frame)];

    /// The zenoh settings JSON5, turned into both sides' zenoh configurations.
    pub fn settings(data: &[u8]) {
        let Ok(text) = std::str::from_utf8(data) else { return };
        if let Ok(s) = super::parse_settings(text, "fuzz.json5") {
            let _ = s.to_zenoh(Role::Planner);
            let _ = s.to_zenoh(Role::Driver);
            let _ = s.safety.kinematics();
        }
    }

    /// Command-plane payloads on both sides: the driver reads `cmd` and checks it against the
    /// envelope (inverse kinematics included); the planner reads replies, `status` and
    /// `state`; a liveliness sample is only its key, read as a planner token.
    pub fn plane(data: &[u8]) {
        let envelope = SafetyEnvelope::default();
        if let Ok(cmd) = decode_json::<Command>(data) {
            let _ = envelope.check(&cmd);
            // At the command's own issue time, so that the motion checks (IK included) run.
            let start = start_state(&envelope);
            let _ = envelope.check_at(&cmd, Some(&start), cmd.issued_at_ms);
        }
        let _ = decode_json::<CommandReply>(data);
        let _ = decode_json::<StatusEvent>(data);
        if let Ok(state) = decode_json::<ArmState>(data)
            && let Ok(command_id) = crate::plane::CommandId::new("fuzz")
        {
            // A state as read becomes the reference of a relative motion.
            let down = crate::plane::Action::MoveCartesian {
                pose: crate::plane::Pose::translation([0.0, 0.0, -0.05]),
                reference: crate::plane::Reference::Relative,
                dynamics: crate::plane::Dynamics::default(),
                guards: Vec::new(),
            };
            let cmd =
                Command { command_id, arm: state.arm, issued_at_ms: 1, deadline_ms: 2, action: down, planner: None };
            let _ = envelope.check_at(&cmd, Some(&state), 1);
        }
        if let (Ok(key), Ok(keys)) = (std::str::from_utf8(data), RigKeys::new("agdo", "cell")) {
            let _ = keys.planner_of(key);
        }
    }

    fn start_state(envelope: &SafetyEnvelope) -> ArmState {
        let q = crate::kinematics::START_POSE;
        let tcp = crate::plane::Pose::from_isometry(&envelope.kinematics().forward(&q));
        ArmState {
            arm: agdo_core::Arm::Left,
            seq: 1,
            stamp_ms: 1,
            mode: crate::plane::RobotMode::Idle,
            q,
            dq: [0.0; 7],
            tcp,
            gripper: crate::plane::GripperState { width: 0.08, is_grasped: false },
            errors: Vec::new(),
            active_command: None,
            lease_holder: None,
        }
    }

    /// The remote grounding service's messages, both directions.
    pub fn remote_wire(data: &[u8]) {
        let _ = super::decode_request(data);
        let _ = super::decode_reply(data);
        let _ = super::decode_error(data);
        let _ = super::decode_describe(data);
    }

    /// RGB-D frame messages of the camera node.
    pub fn camera_frame(data: &[u8]) {
        let _ = super::decode_rgbd_frame(data, 0);
    }
}
