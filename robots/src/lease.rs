//! The rig lease and the drivers' deadman, from the planners' liveliness tokens. Each planner
//! declares its own token `<prefix>/<rig>/planner/alive/<name>`; a driver counts the tokens of
//! every name (a name declared twice needs two deletes to vanish) and grants the lease to the
//! oldest name still present. Commands other than stops from any other planner are refused
//! with the holder's name; a motion runs only while its own planner's token is present, so a
//! second planner coming or going never moves the holder's deadman. When the holder's token
//! vanishes the lease passes to the next planner present, or is free. The robot-PC driver
//! (`robots/driver`) keeps the same book in Python.

use crate::plane::RigKeys;
use std::sync::{Arc, Mutex};
use tokio::sync::watch;
use zenoh::Session;
use zenoh::sample::SampleKind;

/// The planners present, oldest first, with their token counts.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct LeaseBook {
    present: Vec<(String, u32)>,
}

impl LeaseBook {
    /// Apply one liveliness sample of planner `name` (`put`: a token appeared).
    pub fn apply(&mut self, name: &str, put: bool) {
        match (self.present.iter().position(|(n, _)| n == name), put) {
            (Some(i), true) => self.present[i].1 += 1,
            (None, true) => self.present.push((name.to_owned(), 1)),
            (Some(i), false) => {
                self.present[i].1 -= 1;
                if self.present[i].1 == 0 {
                    self.present.remove(i);
                }
            }
            (None, false) => {}
        }
    }

    /// The planner holding the lease: the oldest one present.
    pub fn holder(&self) -> Option<&str> {
        self.present.first().map(|(n, _)| n.as_str())
    }

    /// Whether planner `name` has a token.
    pub fn is_present(&self, name: &str) -> bool {
        self.present.iter().any(|(n, _)| n == name)
    }

    /// Why a command from `planner` may not run, or `None` when it may: while the lease is
    /// held, only its holder may command (stops are never refused, see the callers).
    pub fn refusal(&self, rig: &str, planner: Option<&str>) -> Option<String> {
        let holder = self.holder()?;
        match planner {
            Some(p) if p == holder => None,
            Some(p) => Some(format!("rig `{rig}` is held by planner `{holder}`; planner `{p}` may not command it")),
            None => Some(format!("rig `{rig}` is held by planner `{holder}`; the command names no planner")),
        }
    }
}

/// A driver's view of the lease, kept current by a liveliness subscriber on the rig's
/// planner tokens; `changed` ticks at every sample.
pub struct LeaseWatch {
    book: Arc<Mutex<LeaseBook>>,
    changed: watch::Receiver<u64>,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl LeaseWatch {
    /// Subscribe (with history) to every planner token of `keys`.
    pub async fn declare(session: &Session, keys: &RigKeys) -> zenoh::Result<Self> {
        let book = Arc::new(Mutex::new(LeaseBook::default()));
        let (tx, changed) = watch::channel(0u64);
        let (slot, k) = (book.clone(), keys.clone());
        let sub = session
            .liveliness()
            .declare_subscriber(keys.planner_alive_all())
            .history(true)
            .callback(move |sample| {
                let Some(name) = k.planner_of(sample.key_expr().as_str()) else {
                    tracing::warn!(key = %sample.key_expr(), "planner token with a bad name ignored");
                    return;
                };
                let put = sample.kind() == SampleKind::Put;
                if let Ok(mut b) = slot.lock() {
                    b.apply(&name, put);
                    tracing::debug!(planner = %name, put, holder = ?b.holder(), "planner liveliness");
                }
                tx.send_modify(|n| *n += 1);
            })
            .await?;
        Ok(Self { book, changed, _sub: sub })
    }

    /// A copy of the book now.
    pub fn book(&self) -> LeaseBook {
        self.book.lock().map(|b| b.clone()).unwrap_or_default()
    }

    /// A receiver that changes at every liveliness sample.
    pub fn changes(&self) -> watch::Receiver<u64> {
        self.changed.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn oldest_planner_holds_and_tokens_are_counted() {
        let mut b = LeaseBook::default();
        assert_eq!(b.holder(), None);
        assert_eq!(b.refusal("cell", Some("a")), None);
        b.apply("a", true);
        b.apply("b", true);
        assert_eq!(b.holder(), Some("a"));
        assert!(b.refusal("cell", Some("b")).unwrap().contains("held by planner `a`"));
        assert_eq!(b.refusal("cell", Some("a")), None);
        // A second token of `a`, then one delete: `a` is still there.
        b.apply("a", true);
        b.apply("a", false);
        assert!(b.is_present("a"));
        // Another planner leaving does not touch the holder.
        b.apply("b", false);
        b.apply("b", false);
        assert_eq!(b.holder(), Some("a"));
        b.apply("b", true);
        b.apply("a", false);
        assert_eq!(b.holder(), Some("b"));
        b.apply("b", false);
        assert_eq!(b.holder(), None);
    }
}
