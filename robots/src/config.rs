//! Zenoh settings of the command plane: a JSON5 file (see `robots/zenoh.example.json5`) that
//! selects the rig, the key prefix, the mode (peer, or client of a router), the endpoints,
//! TLS files for a lab network and access control so that only the planner may send commands
//! to the arms; it is turned into a `zenoh::Config` for one side of the wire. Also the
//! loopback helper the tests and benchmarks use: two peer sessions on 127.0.0.1 with
//! multicast scouting and gossip off, one listening on a free port, the other connecting.

use crate::plane::{PlaneError, RigKeys};
use crate::safety::SafetyEnvelope;
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// Why settings could not be read or turned into a Zenoh configuration.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("settings {path}: {source}")]
    Read { path: String, source: std::io::Error },
    #[error("settings {origin}: {reason}")]
    Parse { origin: String, reason: String },
    #[error("settings {origin}: `{field}` {reason}")]
    Invalid { origin: String, field: &'static str, reason: String },
    #[error("settings {origin}: {source}")]
    Keys { origin: String, source: PlaneError },
    #[error("zenoh configuration `{key}`: {reason}")]
    Zenoh { key: String, reason: String },
    #[error("opening the zenoh session: {0}")]
    Open(String),
    #[error("endpoint `{0}` needs TLS, which this build lacks: build with `--features tls`")]
    NoTls(String),
    #[error("finding a free loopback port: {0}")]
    Port(std::io::Error),
}

/// How the session joins the network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SessionMode {
    #[default]
    Peer,
    Client,
}

/// Which side of the plane a configuration is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    Planner,
    Driver,
    /// A grounding service replica (`agdo serve`).
    Grounding,
}

/// TLS files (PEM) for `tls/` endpoints; with `mutual`, both sides present certificates,
/// whose common names the access control can match.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TlsSettings {
    pub root_ca_certificate: PathBuf,
    pub certificate: PathBuf,
    pub private_key: PathBuf,
    #[serde(default = "yes")]
    pub mutual: bool,
    #[serde(default = "yes")]
    pub verify_name_on_connect: bool,
}

fn yes() -> bool {
    true
}

/// The sessions that hold one role on the plane, by TLS certificate common name (mutual
/// TLS) or by Zenoh id.
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Subjects {
    #[serde(default)]
    pub cert_common_names: Vec<String>,
    #[serde(default)]
    pub zids: Vec<String>,
}

impl Subjects {
    /// Whether anyone holds the role.
    pub fn is_empty(&self) -> bool {
        self.cert_common_names.is_empty() && self.zids.is_empty()
    }
}

/// Least privilege on the plane: each role may only do its own acts, and every other
/// session (a viewer such as the console, or anyone else of the cell's CA) may only
/// subscribe. Enforced by the access control of the drivers' and the planner's sessions
/// alike, on what reaches them from each peer (see `access_control_json`).
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AccessControl {
    /// Declares the planner tokens and queries `arm/*/cmd`.
    pub planner: Subjects,
    /// Publish their arms' `state` and `status`, declare `alive`, serve and answer `cmd`.
    #[serde(default)]
    pub drivers: Subjects,
    /// Publishes the frames on `camera_keys`.
    #[serde(default)]
    pub camera: Subjects,
    /// Serves and answers the grounding queries on `grounding_keys`.
    #[serde(default)]
    pub grounding: Subjects,
    /// The camera node's frame keys (default `<prefix>/<rig>/camera/**`).
    #[serde(default)]
    pub camera_keys: Vec<String>,
    /// The grounding service's keys (default `<prefix>/<rig>/grounding/**`; a service key
    /// `KEY` of `agdo serve` needs `KEY/**`).
    #[serde(default)]
    pub grounding_keys: Vec<String>,
    /// The site's routers (`agdo router`): a session behind a router only sees the router, so
    /// the router relays every role's acts and enforces this same table itself on each
    /// session connected to it.
    #[serde(default)]
    pub routers: Subjects,
}

impl AccessControl {
    /// The camera keys, or the default under the rig.
    pub fn camera_keys(&self, keys: &RigKeys) -> Vec<String> {
        if self.camera_keys.is_empty() {
            vec![format!("{}/{}/camera/**", keys.prefix(), keys.rig())]
        } else {
            self.camera_keys.clone()
        }
    }

    /// The grounding keys, or the default under the rig.
    pub fn grounding_keys(&self, keys: &RigKeys) -> Vec<String> {
        if self.grounding_keys.is_empty() {
            vec![format!("{}/{}/grounding/**", keys.prefix(), keys.rig())]
        } else {
            self.grounding_keys.clone()
        }
    }
}

/// The zenoh link lease of the plane by default (ms): a silent peer (a cut cable, a frozen
/// host) is dropped after it, which undeclares its tokens and so stops the arms.
pub const DEFAULT_LEASE_MS: u64 = 1000;

/// The settings file.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Settings {
    #[serde(default = "default_prefix")]
    pub prefix: String,
    pub rig: String,
    #[serde(default)]
    pub mode: SessionMode,
    #[serde(default)]
    pub listen: Vec<String>,
    #[serde(default)]
    pub connect: Vec<String>,
    /// Multicast scouting; keep it off on shared networks and in tests.
    #[serde(default)]
    pub multicast_scouting: bool,
    #[serde(default)]
    pub gossip: bool,
    /// Fixed Zenoh id (hex) of this session, e.g. the planner's, for access control.
    #[serde(default)]
    pub zid: Option<String>,
    #[serde(default)]
    pub tls: Option<TlsSettings>,
    #[serde(default)]
    pub access_control: Option<AccessControl>,
    /// Zenoh link lease in milliseconds (default 1000): how long a silent peer is kept.
    #[serde(default = "default_lease")]
    pub lease_ms: u64,
    /// The envelope the drivers enforce (and the client checks before sending).
    #[serde(default)]
    pub safety: SafetyEnvelope,
}

fn default_prefix() -> String {
    "agdo".into()
}

fn default_lease() -> u64 {
    DEFAULT_LEASE_MS
}

impl Settings {
    /// Read a JSON5 settings file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| ConfigError::Read { path: path.display().to_string(), source })?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Parse JSON5 settings; `origin` names the source in errors.
    pub fn parse(text: &str, origin: &str) -> Result<Self, ConfigError> {
        agdo_core::readers::check_text_len("the settings file", text.len())
            .map_err(|reason| ConfigError::Parse { origin: origin.into(), reason })?;
        let settings: Settings =
            json5::from_str(text).map_err(|e| ConfigError::Parse { origin: origin.into(), reason: e.to_string() })?;
        settings.keys().map_err(|source| ConfigError::Keys { origin: origin.into(), source })?;
        let invalid =
            |field, reason: &str| ConfigError::Invalid { origin: origin.into(), field, reason: reason.into() };
        for endpoint in settings.listen.iter().chain(&settings.connect) {
            if !endpoint.contains('/') {
                return Err(invalid("listen/connect", &format!("endpoint `{endpoint}` must look like tcp/HOST:PORT")));
            }
            if endpoint.starts_with("tls/") && settings.tls.is_none() {
                return Err(invalid("tls", &format!("is required by endpoint `{endpoint}`")));
            }
        }
        if settings.mode == SessionMode::Client && settings.connect.is_empty() {
            return Err(invalid("connect", "must name the router in client mode"));
        }
        if let Some(acl) = &settings.access_control {
            if acl.planner.is_empty() {
                return Err(invalid(
                    "access_control.planner",
                    "must name the planner by certificate common name or zid",
                ));
            }
            for key in acl.camera_keys.iter().chain(&acl.grounding_keys) {
                if zenoh::key_expr::KeyExpr::try_from(key.as_str()).is_err() {
                    return Err(invalid("access_control", &format!("`{key}` is not a key expression")));
                }
            }
        }
        if !(100..=60_000).contains(&settings.lease_ms) {
            return Err(invalid("lease_ms", "must be 100 to 60000 milliseconds"));
        }
        Ok(settings)
    }

    /// The key expressions of the configured rig.
    pub fn keys(&self) -> Result<RigKeys, PlaneError> {
        RigKeys::new(&self.prefix, &self.rig)
    }

    /// The Zenoh configuration for one side; both sides enforce the access control.
    pub fn to_zenoh(&self, role: Role) -> Result<zenoh::Config, ConfigError> {
        tracing::debug!(?role, "zenoh configuration of the plane");
        let mut config = zenoh::Config::default();
        let mode = match self.mode {
            SessionMode::Peer => "peer",
            SessionMode::Client => "client",
        };
        let json = |v: serde_json::Value| v.to_string();
        insert(&mut config, "mode", &json(mode.into()))?;
        insert(&mut config, "scouting/multicast/enabled", &json(self.multicast_scouting.into()))?;
        insert(&mut config, "scouting/gossip/enabled", &json(self.gossip.into()))?;
        insert(&mut config, "listen/endpoints", &json(self.listen.clone().into()))?;
        insert(&mut config, "connect/endpoints", &json(self.connect.clone().into()))?;
        insert(&mut config, "transport/link/tx/lease", &json(self.lease_ms.into()))?;
        if let Some(zid) = &self.zid {
            insert(&mut config, "id", &json(zid.clone().into()))?;
        }
        if let Some(tls) = &self.tls {
            insert_tls(&mut config, tls)?;
        }
        if let Some(acl) = &self.access_control {
            let keys =
                self.keys().map_err(|e| ConfigError::Zenoh { key: "access_control".into(), reason: e.to_string() })?;
            insert(&mut config, "access_control", &access_control_json(acl, &keys).to_string())?;
        }
        Ok(config)
    }
}

/// The access-control policy of the plane, the same on every side. What a session sends
/// is its own business (egress is open); what reaches it from a peer is checked against the
/// peer's role: everyone may subscribe (and ask liveliness); only the planner may declare
/// planner tokens and query the command and grounding keys; only the drivers may publish `state` and
/// `status`, declare `alive` tokens and serve and answer `cmd`; only the camera node may
/// publish on its keys; only the grounding service may serve and answer on its keys and
/// declare its replicas' tokens there.
pub fn access_control_json(acl: &AccessControl, keys: &RigKeys) -> serde_json::Value {
    let rig = |leaf: &str| format!("{}/{}/{leaf}", keys.prefix(), keys.rig());
    let mut watched = vec![keys.all()];
    watched.extend(acl.camera_keys(keys));
    watched.extend(acl.grounding_keys(keys));
    let rule = |id: &str, messages: &[&str], flows: &[&str], key_exprs: Vec<String>| {
        serde_json::json!({ "id": id, "messages": messages, "flows": flows, "permission": "allow",
                            "key_exprs": key_exprs })
    };
    let all = [
        "put",
        "delete",
        "declare_subscriber",
        "query",
        "declare_queryable",
        "reply",
        "liveliness_token",
        "declare_liveliness_subscriber",
        "liveliness_query",
    ];
    let rules = vec![
        rule("own-traffic", &all, &["egress"], vec!["**".into()]),
        rule(
            "subscribe",
            &["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
            &["ingress"],
            watched,
        ),
        rule("planner", &["query"], &["ingress"], [vec![keys.all_cmd()], acl.grounding_keys(keys)].concat()),
        rule("planner-token", &["liveliness_token"], &["ingress"], vec![rig("planner/alive/*")]),
        rule("driver-streams", &["put"], &["ingress"], vec![rig("arm/*/state"), rig("arm/*/status")]),
        rule("driver-token", &["liveliness_token"], &["ingress"], vec![rig("arm/*/alive")]),
        rule("driver-commands", &["declare_queryable", "reply"], &["ingress"], vec![keys.all_cmd()]),
        rule("camera", &["put"], &["ingress"], acl.camera_keys(keys)),
        rule("grounding", &["declare_queryable", "reply", "liveliness_token"], &["ingress"], acl.grounding_keys(keys)),
    ];
    let subject = |id: &str, s: &Subjects| {
        let mut m = serde_json::Map::new();
        m.insert("id".into(), id.into());
        if !s.cert_common_names.is_empty() {
            m.insert("cert_common_names".into(), s.cert_common_names.clone().into());
        }
        if !s.zids.is_empty() {
            m.insert("zids".into(), s.zids.clone().into());
        }
        serde_json::Value::Object(m)
    };
    let mut subjects = vec![serde_json::json!({ "id": "everyone" })];
    let mut policies = vec![serde_json::json!({ "rules": ["own-traffic", "subscribe"], "subjects": ["everyone"] })];
    let roles: [(&str, &Subjects, &[&str]); 5] = [
        ("planner", &acl.planner, &["planner", "planner-token"]),
        ("drivers", &acl.drivers, &["driver-streams", "driver-token", "driver-commands"]),
        ("camera", &acl.camera, &["camera"]),
        ("grounding", &acl.grounding, &["grounding"]),
        (
            "routers",
            &acl.routers,
            &["planner", "planner-token", "driver-streams", "driver-token", "driver-commands", "camera", "grounding"],
        ),
    ];
    // A subject without names would match every session: a role nobody holds is left out.
    for (id, who, rules) in roles.into_iter().filter(|(_, who, _)| !who.is_empty()) {
        subjects.push(subject(id, who));
        policies.push(serde_json::json!({ "rules": rules, "subjects": [id] }));
    }
    serde_json::json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

/// The TLS files and choices of `tls` into a Zenoh configuration (both directions).
pub(crate) fn insert_tls(config: &mut zenoh::Config, tls: &TlsSettings) -> Result<(), ConfigError> {
    let json = |v: serde_json::Value| v.to_string();
    let path = |p: &PathBuf| json(p.display().to_string().into());
    insert(config, "transport/link/tls/root_ca_certificate", &path(&tls.root_ca_certificate))?;
    insert(config, "transport/link/tls/listen_certificate", &path(&tls.certificate))?;
    insert(config, "transport/link/tls/listen_private_key", &path(&tls.private_key))?;
    insert(config, "transport/link/tls/connect_certificate", &path(&tls.certificate))?;
    insert(config, "transport/link/tls/connect_private_key", &path(&tls.private_key))?;
    insert(config, "transport/link/tls/enable_mtls", &json(tls.mutual.into()))?;
    insert(config, "transport/link/tls/verify_name_on_connect", &json(tls.verify_name_on_connect.into()))
}

fn insert(config: &mut zenoh::Config, key: &str, value: &str) -> Result<(), ConfigError> {
    config.insert_json5(key, value).map_err(|e| ConfigError::Zenoh { key: key.into(), reason: e.to_string() })
}

/// Open a session.
pub async fn open(config: zenoh::Config) -> Result<zenoh::Session, ConfigError> {
    if !cfg!(feature = "tls") {
        let endpoints = ["listen/endpoints", "connect/endpoints"]
            .into_iter()
            .filter_map(|key| config.get_json(key).ok())
            .filter_map(|text| serde_json::from_str::<serde_json::Value>(&text).ok());
        if let Some(endpoint) = endpoints.flat_map(|v| tls_endpoint(&v)).next() {
            return Err(ConfigError::NoTls(endpoint));
        }
    }
    zenoh::open(config).await.map_err(|e| ConfigError::Open(e.to_string()))
}

/// The first `tls/` endpoint in a list of endpoints, or in a per-mode map of such lists.
fn tls_endpoint(value: &serde_json::Value) -> Option<String> {
    match value {
        serde_json::Value::String(e) if e.starts_with("tls/") => Some(e.clone()),
        serde_json::Value::Array(items) => items.iter().find_map(tls_endpoint),
        serde_json::Value::Object(modes) => modes.values().find_map(tls_endpoint),
        _ => None,
    }
}

/// A free TCP port on 127.0.0.1 (bound and released; tests only).
pub fn free_loopback_port() -> Result<u16, ConfigError> {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").map_err(ConfigError::Port)?;
    listener.local_addr().map(|a| a.port()).map_err(ConfigError::Port)
}

/// Loopback settings for a rig: peer mode, scouting and gossip off, only 127.0.0.1.
pub fn loopback_settings(rig: &str, listen: Option<u16>, connect: Option<u16>) -> Settings {
    Settings {
        prefix: default_prefix(),
        rig: rig.into(),
        mode: SessionMode::Peer,
        listen: listen.map(|p| vec![format!("tcp/127.0.0.1:{p}")]).unwrap_or_default(),
        connect: connect.map(|p| vec![format!("tcp/127.0.0.1:{p}")]).unwrap_or_default(),
        multicast_scouting: false,
        gossip: false,
        zid: None,
        tls: None,
        access_control: None,
        // In one process nothing can fall silent: zenoh's own 10 s lease.
        lease_ms: 10_000,
        safety: SafetyEnvelope::default(),
    }
}

/// Two connected peer sessions on 127.0.0.1: `listener` listens on `port`, `connector`
/// connects to it.
pub struct LoopbackPair {
    pub listener: zenoh::Session,
    pub connector: zenoh::Session,
    pub port: u16,
}

impl LoopbackPair {
    /// Open the pair (the listener first, on a free port).
    pub async fn open() -> Result<Self, ConfigError> {
        let (listener, port) =
            open_on_free_port(|port| loopback_settings("loopback", Some(port), None), Role::Planner).await?;
        let connector = open(loopback_settings("loopback", None, Some(port)).to_zenoh(Role::Planner)?).await?;
        Ok(Self { listener, connector, port })
    }
}

/// Open a listening session on a free loopback port, trying again with another port when a
/// concurrent process took the one picked (tests only).
pub async fn open_on_free_port(
    settings: impl Fn(u16) -> Settings,
    role: Role,
) -> Result<(zenoh::Session, u16), ConfigError> {
    let mut last = None;
    for _ in 0..5 {
        let port = free_loopback_port()?;
        match open(settings(port).to_zenoh(role)?).await {
            Ok(session) => return Ok((session, port)),
            Err(e) => last = Some(e),
        }
    }
    Err(last.unwrap_or_else(|| ConfigError::Open("no free port".into())))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn example_file_parses_and_converts() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("zenoh.example.json5");
        let settings = Settings::load(&path).expect("example settings");
        assert_eq!(settings.mode, SessionMode::Client);
        assert!(settings.tls.is_some());
        let driver = settings.to_zenoh(Role::Driver).expect("driver config");
        let acl = driver.get_json("access_control/enabled").unwrap();
        assert_eq!(acl, "true");
        let planner = settings.to_zenoh(Role::Planner).unwrap();
        assert_eq!(planner.get_json("access_control/enabled").unwrap(), "true", "the planner enforces too");
        assert_eq!(planner.get_json("transport/link/tx/lease").unwrap(), "1000");
        assert!(planner.get_json("transport/link/tls/root_ca_certificate").unwrap().contains("ca.pem"));
    }

    #[cfg(not(feature = "tls"))]
    #[tokio::test]
    async fn tls_endpoint_without_tls_build_is_refused_before_opening() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("zenoh.example.json5");
        let settings = Settings::load(&path).unwrap();
        let err = open(settings.to_zenoh(Role::Planner).unwrap()).await.unwrap_err();
        assert!(matches!(err, ConfigError::NoTls(ref e) if e.starts_with("tls/")), "{err}");
        assert!(err.to_string().contains("--features tls"), "{err}");
        // Endpoints given per mode, as zenoh also accepts them, are looked into as well.
        let mut config = zenoh::Config::default();
        config
            .insert_json5("listen/endpoints", r#"{ peer: ["tcp/127.0.0.1:0"], router: ["tls/127.0.0.1:0"] }"#)
            .unwrap();
        assert!(matches!(open(config).await.unwrap_err(), ConfigError::NoTls(_)));
    }

    #[test]
    fn bad_settings_name_the_field() {
        let err = Settings::parse("{ rig: 'cell', mode: 'client' }", "inline").unwrap_err();
        assert!(err.to_string().contains("`connect`"), "{err}");
        let err = Settings::parse("{ rig: 'cell', listen: ['tls/0.0.0.0:7447'] }", "inline").unwrap_err();
        assert!(err.to_string().contains("`tls`"), "{err}");
        let err = Settings::parse("{ rig: 'cell', colour: 1 }", "inline").unwrap_err();
        assert!(err.to_string().contains("colour"), "{err}");
        let err = Settings::parse("{ rig: 'ce ll' }", "inline").unwrap_err();
        assert!(err.to_string().contains("rig name"), "{err}");
    }
}
