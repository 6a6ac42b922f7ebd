//! Validated identifiers: affordance prompts (`verb_noun`), object categories and step ids.

use serde::{Deserialize, Serialize};
use std::fmt;

/// Why a string is not a valid identifier.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum IdError {
    #[error("empty {kind}")]
    Empty { kind: &'static str },
    #[error("{kind} `{value}` may only hold ASCII letters, digits, `_` and `-`")]
    BadChar { kind: &'static str, value: String },
    #[error("affordance `{value}` must be lower-case snake_case (verb or verb_noun)")]
    NotSnakeCase { value: String },
}

fn check_chars(kind: &'static str, value: &str) -> Result<(), IdError> {
    if value.is_empty() {
        return Err(IdError::Empty { kind });
    }
    if !value.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-') {
        return Err(IdError::BadChar { kind, value: value.to_owned() });
    }
    Ok(())
}

macro_rules! id_type {
    ($(#[$m:meta])* $name:ident, $kind:literal, $extra:expr) => {
        $(#[$m])*
        #[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
        #[serde(try_from = "String", into = "String")]
        pub struct $name(String);

        impl $name {
            /// Parse and validate.
            pub fn new(value: &str) -> Result<Self, IdError> {
                check_chars($kind, value)?;
                let extra: fn(&str) -> Result<(), IdError> = $extra;
                extra(value)?;
                Ok(Self(value.to_owned()))
            }

            #[allow(dead_code)]
            pub(crate) fn new_unchecked(value: &str) -> Self {
                Self(value.to_owned())
            }

            /// The id as a string.
            pub fn as_str(&self) -> &str {
                &self.0
            }
        }

        impl TryFrom<String> for $name {
            type Error = IdError;
            fn try_from(value: String) -> Result<Self, IdError> {
                Self::new(&value)
            }
        }

        impl From<$name> for String {
            fn from(value: $name) -> String {
                value.0
            }
        }

        impl std::str::FromStr for $name {
            type Err = IdError;
            fn from_str(s: &str) -> Result<Self, IdError> {
                Self::new(s)
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.pad(&self.0)
            }
        }

        impl AsRef<str> for $name {
            fn as_ref(&self) -> &str {
                &self.0
            }
        }

        impl schemars::JsonSchema for $name {
            fn schema_name() -> std::borrow::Cow<'static, str> {
                stringify!($name).into()
            }
            fn json_schema(_: &mut schemars::SchemaGenerator) -> schemars::Schema {
                schemars::json_schema!({
                    "type": "string",
                    "pattern": "^[A-Za-z0-9_-]+$"
                })
            }
        }
    };
}

id_type!(
    /// An affordance prompt in `verb_noun` form, e.g. `grasp_sleeve`, or a bare verb (`pick`).
    Affordance,
    "affordance",
    |v| {
        if v.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_')
            && !v.starts_with('_')
            && !v.ends_with('_')
        {
            Ok(())
        } else {
            Err(IdError::NotSnakeCase { value: v.to_owned() })
        }
    }
);
id_type!(
    /// An object category, e.g. `short_T-shirt`.
    Category,
    "category",
    |_| Ok(())
);
id_type!(
    /// The id of a step inside a strategy.
    StepId,
    "step id",
    |_| Ok(())
);

/// One of the two arms of the cell. +y of the world frame points to the robot's left.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum Arm {
    Left,
    Right,
}

impl Arm {
    pub const BOTH: [Arm; 2] = [Arm::Left, Arm::Right];

    pub fn as_str(self) -> &'static str {
        match self {
            Arm::Left => "left",
            Arm::Right => "right",
        }
    }

    /// The other arm.
    pub fn other(self) -> Arm {
        match self {
            Arm::Left => Arm::Right,
            Arm::Right => Arm::Left,
        }
    }
}

impl fmt::Display for Arm {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Arm {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "left" => Ok(Arm::Left),
            "right" => Ok(Arm::Right),
            other => Err(format!("unknown arm `{other}` (expected left or right)")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn affordance_validation() {
        assert!(Affordance::new("grasp_sleeve").is_ok());
        assert!(matches!(Affordance::new("Grasp"), Err(IdError::NotSnakeCase { .. })));
        assert!(matches!(Affordance::new("a b"), Err(IdError::BadChar { .. })));
        assert!(matches!(Affordance::new(""), Err(IdError::Empty { .. })));
        assert!(Category::new("long_T-shirt").is_ok());
    }
}
