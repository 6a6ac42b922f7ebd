//! Every reader of outside input in agdo-robots, in one place (as `agdo_core::readers` is
//! for the core): command-plane messages, the settings file and RGB-D frame messages. Each
//! returns a typed error naming what is wrong instead of panicking.

pub use crate::camera::decode_frame as decode_rgbd_frame;
pub use crate::config::Settings;
pub use crate::plane::{decode as decode_plane_message, decode_json as decode_plane_json};

/// Parse JSON5 settings text (`origin` names the source in errors).
pub fn parse_settings(text: &str, origin: &str) -> Result<Settings, crate::config::ConfigError> {
    Settings::parse(text, origin)
}
