//! The AGDDO15 vocabulary: the 15 affordances in checkpoint channel order and the 15 object
//! categories of the data set used by OS-AGDO (IROS 2025) and OOAL (CVPR 2024).

/// Affordances in checkpoint order: index = heatmap channel.
pub const AGDDO15_AFFORDANCES: [&str; 15] = [
    "clip",
    "grasp_hat",
    "grasp_pantswaist",
    "grasp_shoulder",
    "grasp_sleeve",
    "grasp_strap",
    "hang",
    "pick",
    "place",
    "pull",
    "pull_out",
    "put_center",
    "put_hem",
    "put_pantslegs",
    "roll",
];

/// Object categories of AGDDO15, in data-set order.
pub const AGDDO15_CATEGORIES: [&str; 15] = [
    "bag",
    "cloth_hat",
    "cloth_sleeveless",
    "curtains",
    "dress",
    "hat",
    "long_T-shirt",
    "mask",
    "pants",
    "short_T-shirt",
    "shorts",
    "socks",
    "tie",
    "tissue",
    "towel",
];

/// The AGDDO15 affordances as validated ids.
pub fn agddo15_affordances() -> Vec<crate::Affordance> {
    AGDDO15_AFFORDANCES.iter().map(|a| crate::Affordance::new_unchecked(a)).collect()
}

/// The prompt text for an affordance: underscores become spaces (`grasp_sleeve` -> `grasp sleeve`).
pub fn prompt_text(affordance: &str) -> String {
    affordance.replace('_', " ")
}

/// The known name closest to `name` by normalised Levenshtein similarity, if any is close
/// enough to be a plausible typo (similarity at least 0.5).
pub fn nearest<'a>(name: &str, known: impl IntoIterator<Item = &'a str>) -> Option<&'a str> {
    known
        .into_iter()
        .map(|k| (strsim::normalized_levenshtein(name, k), k))
        .filter(|(s, _)| *s >= 0.5)
        .max_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, k)| k)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prompt_text_replaces_underscores() {
        assert_eq!(prompt_text("grasp_sleeve"), "grasp sleeve");
        assert_eq!(prompt_text("pull_out"), "pull out");
    }

    #[test]
    fn nearest_suggests_typo_fix() {
        assert_eq!(nearest("grasp_sleve", AGDDO15_AFFORDANCES), Some("grasp_sleeve"));
        assert_eq!(nearest("zzzzzzzzzzzzzzzz", AGDDO15_AFFORDANCES), None);
    }
}
