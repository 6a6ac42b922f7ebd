//! A site of several cells: one Zenoh router (`agdo router`) joins the rigs (each with its own
//! rig name, drivers, camera and planner) and a grounding pool that serves them all. Behind a
//! router a session only sees the router, so least privilege moves there: the router's access
//! control holds every rig's role table (`config::access_control_json` of each rig's settings,
//! each rule and subject named after its rig) and judges each session connected to it; the
//! sessions behind it name the router under `access_control.routers` and take from it what
//! the table lets it relay. An example site is `robots/site.example.json5`.

use crate::config::{self, ConfigError, Settings, TlsSettings};
use serde::Deserialize;
use serde_json::{Value, json};
use std::path::{Path, PathBuf};

/// The settings of a site's router.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiteSettings {
    /// Endpoints the router listens on, e.g. `tcp/0.0.0.0:7447` (or `tls/...`).
    pub listen: Vec<String>,
    /// Other routers to join (a site of several rooms).
    #[serde(default)]
    pub connect: Vec<String>,
    /// The router's Zenoh id (hex), which the rigs name under `access_control.routers`.
    #[serde(default)]
    pub zid: Option<String>,
    #[serde(default)]
    pub tls: Option<TlsSettings>,
    /// How long a silent session is kept (ms).
    #[serde(default = "default_lease")]
    pub lease_ms: u64,
    /// The rigs' settings files (relative to this file): their key prefix, rig name and
    /// access control make the router's table.
    pub rigs: Vec<PathBuf>,
}

fn default_lease() -> u64 {
    config::DEFAULT_LEASE_MS
}

/// A site: the router's settings and the rigs it serves.
#[derive(Debug, Clone)]
pub struct Site {
    pub settings: SiteSettings,
    pub rigs: Vec<Settings>,
    origin: String,
}

impl Site {
    /// Read a site file and every rig file it names.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let origin = path.display().to_string();
        let text =
            std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: origin.clone(), source })?;
        agdo_core::readers::check_text_len("the site file", text.len())
            .map_err(|reason| ConfigError::Parse { origin: origin.clone(), reason })?;
        let settings: SiteSettings =
            json5::from_str(&text).map_err(|e| ConfigError::Parse { origin: origin.clone(), reason: e.to_string() })?;
        let dir = path.parent().unwrap_or(Path::new("."));
        let rigs = settings.rigs.iter().map(|rig| Settings::load(&dir.join(rig))).collect::<Result<Vec<_>, _>>()?;
        let site = Self { settings, rigs, origin };
        site.check()?;
        Ok(site)
    }

    fn check(&self) -> Result<(), ConfigError> {
        let invalid = |field, reason: String| ConfigError::Invalid { origin: self.origin.clone(), field, reason };
        if self.settings.listen.is_empty() {
            return Err(invalid("listen", "must name at least one endpoint".into()));
        }
        if self.rigs.is_empty() {
            return Err(invalid("rigs", "must name at least one rig's settings file".into()));
        }
        for endpoint in self.settings.listen.iter().chain(&self.settings.connect) {
            if !endpoint.contains('/') {
                return Err(invalid("listen/connect", format!("endpoint `{endpoint}` must look like tcp/HOST:PORT")));
            }
            if endpoint.starts_with("tls/") && self.settings.tls.is_none() {
                return Err(invalid("tls", format!("is required by endpoint `{endpoint}`")));
            }
        }
        let mut names = std::collections::BTreeSet::new();
        for (rig, file) in self.rigs.iter().zip(&self.settings.rigs) {
            if !names.insert((rig.prefix.clone(), rig.rig.clone())) {
                return Err(invalid("rigs", format!("rig `{}` is named twice ({})", rig.rig, file.display())));
            }
            if rig.access_control.is_none() {
                return Err(invalid(
                    "rigs",
                    format!(
                        "rig `{}` ({}) has no access_control: the router would relay anyone's commands",
                        rig.rig,
                        file.display()
                    ),
                ));
            }
        }
        if !(100..=60_000).contains(&self.settings.lease_ms) {
            return Err(invalid("lease_ms", "must be 100 to 60000 milliseconds".into()));
        }
        Ok(())
    }

    /// The router's access control: every rig's table, its rules and subjects named
    /// `<rig>:<name>`, and one `everyone` subject that may subscribe on every rig's keys.
    pub fn access_control_json(&self) -> Result<Value, ConfigError> {
        let mut rules: Vec<Value> = Vec::new();
        let mut subjects = vec![json!({ "id": "everyone" })];
        let mut everyone_rules: Vec<Value> = vec![json!("own-traffic")];
        let mut policies: Vec<Value> = Vec::new();
        for rig in &self.rigs {
            let Some(acl) = &rig.access_control else { continue };
            let keys = rig.keys().map_err(|source| ConfigError::Keys { origin: self.origin.clone(), source })?;
            let table = config::access_control_json(acl, &keys);
            let name = |id: &str| format!("{}:{id}", rig.rig);
            for rule in table["rules"].as_array().into_iter().flatten() {
                let id = rule["id"].as_str().unwrap_or_default();
                if id == "own-traffic" {
                    if !rules.iter().any(|r| r["id"] == "own-traffic") {
                        rules.push(rule.clone());
                    }
                    continue;
                }
                let mut rule = rule.clone();
                rule["id"] = json!(name(id));
                rules.push(rule);
            }
            for subject in table["subjects"].as_array().into_iter().flatten() {
                let id = subject["id"].as_str().unwrap_or_default();
                if id != "everyone" {
                    let mut subject = subject.clone();
                    subject["id"] = json!(name(id));
                    subjects.push(subject);
                }
            }
            for policy in table["policies"].as_array().into_iter().flatten() {
                let named = |v: &Value| -> Vec<Value> {
                    v.as_array()
                        .into_iter()
                        .flatten()
                        .filter_map(Value::as_str)
                        .filter(|id| *id != "own-traffic")
                        .map(|id| json!(name(id)))
                        .collect()
                };
                if policy["subjects"] == json!(["everyone"]) {
                    everyone_rules.extend(named(&policy["rules"]));
                } else {
                    policies.push(json!({ "rules": named(&policy["rules"]), "subjects": named(&policy["subjects"]) }));
                }
            }
        }
        policies.insert(0, json!({ "rules": everyone_rules, "subjects": ["everyone"] }));
        Ok(json!({
            "enabled": true,
            "default_permission": "deny",
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        }))
    }

    /// The router's Zenoh configuration.
    pub fn to_zenoh(&self) -> Result<zenoh::Config, ConfigError> {
        let mut config = zenoh::Config::default();
        let s = &self.settings;
        let insert = |config: &mut zenoh::Config, key: &str, value: Value| {
            config
                .insert_json5(key, &value.to_string())
                .map_err(|e| ConfigError::Zenoh { key: key.into(), reason: e.to_string() })
        };
        insert(&mut config, "mode", json!("router"))?;
        insert(&mut config, "scouting/multicast/enabled", json!(false))?;
        insert(&mut config, "scouting/gossip/enabled", json!(false))?;
        insert(&mut config, "listen/endpoints", json!(s.listen))?;
        insert(&mut config, "connect/endpoints", json!(s.connect))?;
        insert(&mut config, "transport/link/tx/lease", json!(s.lease_ms))?;
        if let Some(zid) = &s.zid {
            insert(&mut config, "id", json!(zid))?;
        }
        if let Some(tls) = &s.tls {
            config::insert_tls(&mut config, tls)?;
        }
        insert(&mut config, "access_control", self.access_control_json()?)?;
        Ok(config)
    }

    /// The rigs' names, in the file's order.
    pub fn rig_names(&self) -> Vec<String> {
        self.rigs.iter().map(|r| r.rig.clone()).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn example() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/site/site.json5")
    }

    #[test]
    fn the_example_site_loads_and_its_table_names_each_rig() {
        let site = Site::load(&example()).unwrap();
        assert_eq!(site.rig_names(), ["cell-1", "cell-2"]);
        let acl = site.access_control_json().unwrap();
        let rule = |id: &str| acl["rules"].as_array().unwrap().iter().find(|r| r["id"] == id).cloned().unwrap();
        // Each rig's planner may query its own arms only.
        let planner_1 = rule("cell-1:planner").to_string();
        assert!(planner_1.contains("agdo/cell-1/arm/*/cmd") && !planner_1.contains("cell-2"), "{planner_1}");
        assert!(rule("cell-2:driver-commands").to_string().contains("agdo/cell-2/arm/*/cmd"));
        let subject = |id: &str| acl["subjects"].as_array().unwrap().iter().any(|s| s["id"] == id);
        assert!(subject("everyone") && subject("cell-1:planner") && subject("cell-2:drivers"));
        let policies = acl["policies"].as_array().unwrap();
        let of = |id: &str| policies.iter().find(|p| p["subjects"] == json!([id])).cloned().unwrap();
        assert_eq!(of("cell-2:planner")["rules"], json!(["cell-2:planner", "cell-2:planner-token"]));
        // Anyone may subscribe on both rigs' keys, nothing more.
        assert_eq!(of("everyone")["rules"], json!(["own-traffic", "cell-1:subscribe", "cell-2:subscribe"]));
        assert_eq!(rule("own-traffic")["flows"], json!(["egress"]));
        // TLS is configured here, so the configuration builds with TLS endpoints.
        site.to_zenoh().unwrap();
    }

    #[test]
    fn a_site_without_rigs_or_with_an_open_rig_is_refused_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let write = |name: &str, text: &str| std::fs::write(dir.path().join(name), text).unwrap();
        write("open.json5", "{ rig: 'open-cell' }");
        write("a.json5", "{ rig: 'a', access_control: { planner: { zids: ['aa01'] } } }");
        let load = |text: &str| {
            write("site.json5", text);
            Site::load(&dir.path().join("site.json5")).unwrap_err().to_string()
        };
        let err = load("{ listen: ['tcp/127.0.0.1:7447'], rigs: [] }");
        assert!(err.contains("`rigs` must name at least one"), "{err}");
        let err = load("{ listen: ['tcp/127.0.0.1:7447'], rigs: ['open.json5'] }");
        assert!(err.contains("rig `open-cell`") && err.contains("no access_control"), "{err}");
        let err = load("{ listen: ['tcp/127.0.0.1:7447'], rigs: ['a.json5', 'a.json5'] }");
        assert!(err.contains("rig `a` is named twice"), "{err}");
        let err = load("{ listen: ['tcp/127.0.0.1:7447'], rigs: ['missing.json5'] }");
        assert!(err.contains("missing.json5"), "{err}");
        let err = load("{ listen: ['127.0.0.1:7447'], rigs: ['a.json5'] }");
        assert!(err.contains("must look like tcp/HOST:PORT"), "{err}");
        let err = load("{ listen: ['tcp/127.0.0.1:7447'], rigs: ['a.json5'], colour: 'red' }");
        assert!(err.contains("colour"), "{err}");
    }
}
