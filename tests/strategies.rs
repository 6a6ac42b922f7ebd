//! Strategy files: the 15 shipped strategies validate, the schema stays in sync, and each
//! rejection reason is reported with the file, the step and the reason.

use crate::common::{agdo, repo, text};
use agdo_core::strategy::{self, StrategyError, StrategyErrorKind, StrategySource};
use agdo_core::vocab::{AGDDO15_CATEGORIES, agddo15_affordances};

fn load_bad(name: &str) -> StrategyError {
    let path = repo(&format!("tests/strategies/bad/{name}.yaml"));
    let result = strategy::load_file(&path).and_then(|s| s.check_vocabulary("agddo15", &agddo15_affordances()));
    let err = result.expect_err("bad strategy must be rejected");
    assert!(err.file.ends_with(format!("{name}.yaml")), "error names the file: {err}");
    err
}

#[test]
fn all_fifteen_categories_ship_a_valid_strategy() {
    let dir = StrategySource::Dir(repo("strategies"));
    let cats = dir.categories().unwrap();
    assert_eq!(cats, {
        let mut c: Vec<String> = AGDDO15_CATEGORIES.iter().map(|s| s.to_string()).collect();
        c.sort();
        c
    });
    for c in &cats {
        let s = dir.load(c).unwrap();
        s.check_vocabulary("agddo15", &agddo15_affordances()).unwrap();
        // The embedded copy is the same file.
        let e = StrategySource::Embedded.load(c).unwrap();
        assert_eq!(e.plans, s.plans, "embedded strategy of {c} differs from strategies/{c}.yaml");
    }
}

#[test]
fn check_command_passes_on_the_shipped_strategies() {
    let out = agdo(&["strategies", "check", "strategies"]);
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "{stdout}{stderr}");
    assert!(stdout.contains("15 files, 15 valid, 0 invalid"), "{stdout}");
}

#[test]
fn check_command_fails_on_bad_files_with_reasons() {
    let out = agdo(&["strategies", "check", "tests/strategies/bad"]);
    let (stdout, _) = text(&out);
    assert!(!out.status.success());
    assert!(stdout.contains("8 files, 0 valid, 8 invalid"), "{stdout}");
    assert!(stdout.contains("cycle.yaml: step `"), "{stdout}");
}

#[test]
fn short_tshirt_steps_in_order() {
    let s = StrategySource::Embedded.load("short_T-shirt").unwrap();
    let prompts: Vec<&str> = s.plans[0].steps.iter().map(|s| s.prompt.as_str()).collect();
    assert_eq!(prompts, ["grasp_sleeve", "put_center", "grasp_shoulder", "put_hem"]);
    assert!(s.plans[0].steps.iter().all(|s| s.is_bimanual() && s.regions == 2));
}

#[test]
fn shorts_have_plan_a_then_plan_b() {
    let s = StrategySource::Embedded.load("shorts").unwrap();
    let plans: Vec<(&str, Vec<&str>)> =
        s.plans.iter().map(|p| (p.id.as_str(), p.steps.iter().map(|s| s.prompt.as_str()).collect())).collect();
    assert_eq!(plans, [("A", vec!["pick", "place"]), ("B", vec!["grasp_pantswaist", "put_pantslegs"])]);
    assert_eq!(s.plans[0].steps[0].side, Some(strategy::Side::Right));
    assert_eq!(s.plans[0].steps[1].side, Some(strategy::Side::Left));
}

#[test]
fn towel_folds_right_to_left_then_top_to_bottom() {
    let s = StrategySource::Embedded.load("towel").unwrap();
    let sides: Vec<_> = s.plans[0].steps.iter().map(|s| s.side).collect();
    use strategy::Side::*;
    assert_eq!(sides, [Some(Right), Some(Left), Some(Top), Some(Bottom)]);
}

#[test]
fn rejects_unknown_key_naming_step_and_key() {
    let e = load_bad("unknown_key");
    assert_eq!(e.step.as_deref(), Some("pick_right"));
    let msg = e.to_string();
    assert!(msg.contains("unknown field `speed`"), "{msg}");
    assert!(msg.contains("plans[0].steps[0]"), "{msg}");
}

#[test]
fn rejects_duplicate_step_id() {
    let e = load_bad("duplicate_id");
    assert_eq!(*e.kind, StrategyErrorKind::DuplicateStep("pick_right".into()));
    assert!(e.to_string().contains("step `pick_right`: duplicate step id `pick_right`"), "{e}");
}

#[test]
fn rejects_edge_to_missing_step() {
    let e = load_bad("missing_step");
    assert_eq!(e.step.as_deref(), Some("place_left"));
    assert!(e.to_string().contains("comes after `pick_rigth`, which is not a step of plan `fold`"), "{e}");
}

#[test]
fn rejects_cycle_and_names_it() {
    let e = load_bad("cycle");
    let StrategyErrorKind::Cycle { plan, cycle } = &*e.kind else { panic!("expected a cycle, got {e}") };
    assert_eq!(plan, "fold");
    assert_eq!(cycle.first(), cycle.last());
    let mut members: Vec<&str> = cycle[..cycle.len() - 1].iter().map(String::as_str).collect();
    members.sort();
    assert_eq!(members, ["pick_right", "pick_top", "place_bottom", "place_left"]);
    assert!(e.to_string().contains(" -> "), "{e}");
}

#[test]
fn rejects_prompt_outside_vocabulary_with_suggestion() {
    let e = load_bad("unknown_prompt");
    assert_eq!(e.step.as_deref(), Some("grasp_sleeves"));
    let msg = e.to_string();
    assert!(msg.contains("prompt `grasp_sleve` is not in the vocabulary of plugin `agddo15`"), "{msg}");
    assert!(msg.contains("did you mean `grasp_sleeve`?"), "{msg}");
}

#[test]
fn rejects_bimanual_step_with_one_region() {
    let e = load_bad("bimanual_one_region");
    assert_eq!(*e.kind, StrategyErrorKind::BimanualOneRegion(1));
    assert_eq!(e.step.as_deref(), Some("pick_right"));
}

#[test]
fn rejects_empty_plan() {
    let e = load_bad("empty_plan");
    assert_eq!(*e.kind, StrategyErrorKind::EmptyPlan("fold".into()));
}

#[test]
fn rejects_malformed_yaml_with_location() {
    let e = load_bad("malformed");
    let StrategyErrorKind::Schema(msg) = &*e.kind else { panic!("expected a syntax error, got {e}") };
    assert!(msg.contains("line"), "{msg}");
}

#[test]
fn json_schema_is_in_sync_with_the_types() {
    let checked_in = std::fs::read_to_string(repo("schemas/strategy.schema.json")).unwrap();
    assert_eq!(checked_in, strategy::schema::json_schema(), "regenerate with `agdo strategies schema`");
}

#[test]
fn commented_example_is_valid() {
    let s = strategy::load_file(&repo("tests/strategies/commented-example.yaml")).unwrap();
    assert_eq!(s.plans.len(), 2);
    assert!(s.plans[1].steps.iter().any(|st| st.optional));
    assert_eq!(s.plans[0].steps[3].min_confidence, 0.4);
    assert_eq!(s.plans[0].steps[0].min_confidence, 0.3);
}

#[test]
fn unknown_category_is_refused_with_the_known_ones() {
    let out = agdo(&["strategies", "show", "tshirt"]);
    let (_, stderr) = text(&out);
    assert!(!out.status.success());
    assert!(stderr.contains("unknown category `tshirt`"), "{stderr}");
    assert!(stderr.contains("short_T-shirt"), "{stderr}");
}

#[test]
fn graph_formats_draw_every_edge() {
    let s = StrategySource::Embedded.load("short_T-shirt").unwrap();
    let out = agdo(&["strategies", "graph", "short_T-shirt", "--format", "mermaid"]);
    let (mermaid, _) = text(&out);
    assert!(out.status.success());
    assert_eq!(mermaid.matches(" --> ").count(), s.graph().edge_count());
    let out = agdo(&["strategies", "graph", "short_T-shirt", "--format", "dot"]);
    let (dot, _) = text(&out);
    assert_eq!(dot.matches(" -> ").count(), s.graph().edge_count());
}
