//! The honest cell: a Franka Hand catches cloth only where a real one would, a pinch slips when
//! pulled harder than its friction holds, the fingertips stop at the table, and no goal passes
//! on an object that nobody organized. Scripted hands in the MuJoCo world (`agdo_world.probe`),
//! and `agdo bench goals` over every category and plan.

use crate::common::{agdo, text};
use agdo_core::world::{CellLayout, SceneOptions, WorldKeys, scene};
use agdo_robots::world::{ProbeResult, probe, python};
use serde_json::{Value, json};
use std::path::Path;

/// A flat, nominal towel (no wrinkles): its cloth lies one layer thick on the table.
fn towel(dir: &Path, mass_factor: f64) -> scene::WorldScene {
    nominal("towel", dir, mass_factor)
}

/// The nominal object of `category` (seed 1, nothing randomised), its cloth `mass_factor`
/// times as heavy, written to `dir`.
fn nominal(category: &str, dir: &Path, mass_factor: f64) -> scene::WorldScene {
    let built = scene::build(
        category,
        &CellLayout::default(),
        WorldKeys::new("agdo", "probe"),
        SceneOptions { seed: 1, randomise: false, scale: None },
    )
    .unwrap();
    let mut s = built.scene.clone();
    s.cloth.mass_kg *= mass_factor;
    let b = scene::BuiltScene { scene: s.clone(), ..built };
    b.write_dir(dir).unwrap();
    s
}

/// A point on the towel one grid cell in from its right-hand (world -y) edge, mid-length.
fn near_edge(s: &scene::WorldScene) -> [f64; 2] {
    let ymin = s.cloth.vertices.iter().map(|v| v[1]).fold(f64::INFINITY, f64::min);
    [s.object.centre[0], ymin + s.cloth.material.spacing]
}

fn run(dir: &Path, ops: Value) -> ProbeResult {
    probe(dir, &ops, &python()).unwrap_or_else(|e| panic!("probe: {e}"))
}

#[test]
fn a_hovering_hand_catches_nothing_and_one_at_the_table_pinches_flat_cloth() {
    let dir = tempfile::tempdir().unwrap();
    let s = towel(dir.path(), 1.0);
    let p = near_edge(&s);
    let top = s.cloth.vertices.iter().map(|v| v[2]).fold(f64::NEG_INFINITY, f64::max);
    let tip = s.gripper.tip_below_tcp;
    // Fingertips 7 mm above the cloth's top: the old cell's +-12 mm slab caught this.
    let hover = run(
        dir.path(),
        json!([
            {"op": "hand", "arm": "right", "pos": [p[0], p[1], top + tip + 0.007], "yaw": 0.0, "width": 0.08},
            {"op": "catch", "arm": "right"},
        ]),
    );
    let c = &hover.catches[0];
    assert_eq!(c["vertices"], 0, "a hovering hand caught cloth: {c}");
    assert!(c["reason"].as_str().unwrap().contains("above the cloth"), "{c}");
    // A guarded descent: the fingertips land on the cloth at the table, the pads close across it.
    let down = run(
        dir.path(),
        json!([
            {"op": "hand", "arm": "right", "pos": [p[0], p[1], s.table_z + 0.1], "yaw": 0.0, "width": 0.08},
            {"op": "descend", "arm": "right", "xy": p},
            {"op": "catch", "arm": "right"},
        ]),
    );
    let c = &down.catches[0];
    assert!(c["vertices"].as_u64().unwrap() >= 1, "a hand at the table missed flat cloth: {c}");
    assert_eq!(c["layers"], 1, "{c}");
    let tcp_z = c["tcp"][2].as_f64().unwrap();
    assert!(
        (tcp_z - tip - s.table_z).abs() < 0.005,
        "the fingertips stopped {:.1} mm from the table",
        1000.0 * (tcp_z - tip - s.table_z)
    );
    // Beside the cloth there is nothing to catch, however low the hand.
    let beside = run(
        dir.path(),
        json!([
            {"op": "hand", "arm": "right", "pos": [p[0], p[1] - 0.12, s.table_z + 0.1], "width": 0.08},
            {"op": "descend", "arm": "right", "xy": [p[0], p[1] - 0.12]},
            {"op": "catch", "arm": "right"},
        ]),
    );
    assert_eq!(beside.catches[0]["vertices"], 0, "{}", beside.catches[0]);
}

#[test]
fn a_descent_aimed_through_the_table_stops_with_the_fingertips_on_it() {
    let dir = tempfile::tempdir().unwrap();
    let s = towel(dir.path(), 1.0);
    let p = near_edge(&s);
    // The TCP commanded 3 cm below the table: the world's fingertips stop at the table, and
    // the hand still catches only the one layer there.
    let r = run(
        dir.path(),
        json!([
            {"op": "hand", "arm": "right", "pos": [p[0], p[1], s.table_z - 0.03], "yaw": 0.0, "width": 0.08},
            {"op": "catch", "arm": "right"},
            {"op": "move", "arm": "right", "to": [p[0], p[1], s.table_z + 0.1], "speed": 0.1},
        ]),
    );
    assert!(r.catches[0]["vertices"].as_u64().unwrap() >= 1, "{}", r.catches[0]);
    assert!(r.held["right"] >= 1, "the pinch let go on the way up: {:?}", r.slips);
    // Nothing of the cloth went below the table.
    let lowest = r.end_vertices.iter().map(|v| v[2]).fold(f64::INFINITY, f64::min);
    assert!(lowest > s.table_z - 0.002, "cloth at {lowest} below the table at {}", s.table_z);
    // Held cloth hangs from the hand: part of it is off the table.
    assert!(r.end_vertices.iter().any(|v| v[2] > s.table_z + 0.05));
}

#[test]
fn a_small_pinch_on_heavy_cloth_slips_and_a_firm_one_holds() {
    // A towel ten times heavier, dragged up by one pinch at 2 N: the pull on the caught
    // vertices exceeds what the pads' friction holds (2 faces x 0.8 x 2 N over the vertices).
    let dir = tempfile::tempdir().unwrap();
    let s = towel(dir.path(), 10.0);
    let p = near_edge(&s);
    let lift = |force: f64| {
        json!([
            {"op": "hand", "arm": "right", "pos": [p[0], p[1], s.table_z + 0.1], "yaw": 0.0, "width": 0.08},
            {"op": "descend", "arm": "right", "xy": p},
            {"op": "catch", "arm": "right", "force": force},
            {"op": "move", "arm": "right", "to": [p[0], p[1], s.table_z + 0.25], "speed": 0.1},
            {"op": "wait", "s": 0.5},
        ])
    };
    let small = run(dir.path(), lift(2.0));
    assert!(small.catches[0]["vertices"].as_u64().unwrap() >= 1, "{}", small.catches[0]);
    assert!(!small.slips.is_empty(), "a 2 N pinch held a heavy towel");
    assert_eq!(small.held["right"], 0, "everything slips out in the end: {:?}", small.slips);
    let slip = &small.slips[0];
    assert!(slip["pull_n"].as_f64().unwrap() > slip["capacity_n"].as_f64().unwrap(), "{slip}");
    // The cloth fell back: nothing is lifted any more.
    assert!(small.end_vertices.iter().all(|v| v[2] < s.table_z + 0.05));
    // The hand's full continuous force holds the same towel.
    let firm = run(dir.path(), lift(70.0));
    assert!(firm.slips.is_empty(), "a 70 N pinch slipped: {:?}", firm.slips);
    assert!(firm.held["right"] >= 1);
    assert!(firm.end_vertices.iter().any(|v| v[2] > s.table_z + 0.1), "the towel hangs from the firm pinch");
}

/// Where the hat is taken on its brim's left side (its template's `grasp_hat` point there).
fn hat_grasp(s: &scene::WorldScene) -> [f64; 2] {
    let (_, p) = s
        .object
        .points
        .iter()
        .find(|(name, p)| name == "grasp_hat" && p[1] > s.object.centre[1])
        .expect("a grasp_hat point on the left");
    *p
}

/// Take the hat at `hat_grasp`, carry it over the left rail and down the far side until the
/// hand is `down` below the height at which it crossed the bar, and let go; then wait.
fn drape_hat(dir: &Path, s: &scene::WorldScene, down: f64) -> ProbeResult {
    let rail = s.rails.iter().find(|r| r.y > 0.0).expect("a rail on the left");
    let grasp = hat_grasp(s);
    let (over, beside) = (rail.z + rail.radius + 0.03, rail.y + rail.radius + 0.04);
    let x = rail.x + rail.length / 4.0;
    run(
        dir,
        json!([
            {"op": "hand", "arm": "left", "pos": [grasp[0], grasp[1], s.table_z + 0.1], "yaw": 0.0, "width": 0.08},
            {"op": "descend", "arm": "left", "xy": grasp},
            {"op": "catch", "arm": "left"},
            {"op": "move", "arm": "left", "to": [grasp[0], grasp[1], 0.5], "speed": 0.2},
            {"op": "move", "arm": "left", "to": [x, rail.y - 0.06, 0.5], "speed": 0.2},
            {"op": "move", "arm": "left", "to": [x, rail.y - 0.06, over], "speed": 0.2},
            {"op": "move", "arm": "left", "to": [x, beside, over], "speed": 0.2},
            {"op": "move", "arm": "left", "to": [x, beside, over - down], "speed": 0.2},
            {"op": "open", "arm": "left", "max_s": 0.5},
            {"op": "wait", "s": 4.0},
        ]),
    )
}

#[test]
fn cloth_draped_over_a_rail_stays_while_its_friction_holds_and_slides_off_one_side() {
    // MuJoCo's soft contacts let draped cloth creep off a bar under any imbalance; the
    // world holds it by static friction up to the capstan ratio, as a real rail does.
    let dir = tempfile::tempdir().unwrap();
    let s = nominal("hat", dir.path(), 1.0);
    let lifted = |r: &ProbeResult| {
        r.end_vertices.iter().filter(|v| v[2] > s.table_z + 0.03).count() as f64 / r.end_vertices.len() as f64
    };
    // Down the far side by half the length that hangs from the hand, as the drape of `hang`
    // goes: a third of the hat hangs on the far side, within what the rail's friction holds
    // (a heavier side up to 3.5 times the lighter).
    let grasp = hat_grasp(&s);
    let hanging = s.cloth.vertices.iter().map(|v| (v[0] - grasp[0]).hypot(v[1] - grasp[1])).fold(0.0, f64::max);
    let hung = drape_hat(dir.path(), &s, hanging / 2.0);
    assert_eq!(hung.held["left"], 0);
    assert!(lifted(&hung) > 0.95, "the hat fell off the rail: {:.2} of it off the table", lifted(&hung));
    let top = hung.end_vertices.iter().map(|v| v[2]).fold(f64::NEG_INFINITY, f64::max);
    assert!(top > s.rails[0].z, "the hat does not lie over the rail (its top at {top:.3} m)");
    // Let go just beyond the bar: nearly all of it hangs on the near side and pulls the rest
    // over the bar, as it would on a real one.
    let dropped = drape_hat(dir.path(), &s, 0.02);
    assert!(lifted(&dropped) < 0.5, "cloth hanging on one side stayed on the rail: {:.2} lifted", lifted(&dropped));
}

#[test]
fn a_scene_with_an_unknown_hand_is_refused_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = towel(dir.path(), 1.0);
    s.gripper.model = "robotiq_2f85".into();
    std::fs::write(dir.path().join(scene::SCENE_FILE), serde_json::to_string(&s).unwrap()).unwrap();
    let e = probe(dir.path(), &json!([]), &python()).unwrap_err().to_string();
    assert!(e.contains("hand model 'robotiq_2f85' is unknown") && e.contains("franka_hand"), "{e}");
    // A catch by a hand the world does not have.
    towel(dir.path(), 1.0);
    let e = probe(dir.path(), &json!([{"op": "catch", "arm": "middle"}]), &python()).unwrap_err().to_string();
    assert!(e.contains("no hand `middle`"), "{e}");
}

#[test]
fn no_goal_of_any_plan_passes_on_an_untouched_or_trivially_handled_object() {
    let dir = tempfile::tempdir().unwrap();
    let out = agdo(&[
        "bench",
        "goals",
        "--categories",
        "all",
        "--seeds",
        "1",
        "--jobs",
        "2",
        "--check",
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "{stdout}{stderr}");
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(dir.path().join("goals.json")).unwrap()).unwrap();
    let scenes = doc["scenes"].as_array().unwrap();
    assert_eq!(scenes.len(), 15);
    let mut plans = 0;
    for sc in scenes {
        // The trivial motion really took the cloth (else it would be the untouched start).
        assert!(sc["trivial_caught_vertices"].as_u64().unwrap() >= 1, "{}", sc["category"]);
        for p in sc["plans"].as_array().unwrap() {
            plans += 1;
            for kind in ["untouched", "trivial"] {
                assert_eq!(p[kind]["passed"], false, "{} {} {kind}: {}", sc["category"], p["plan"], p[kind]);
                assert!(p[kind]["failure"].is_string());
            }
        }
    }
    let source = agdo_core::strategy::StrategySource::Embedded;
    let expected: usize = agdo_core::vocab::AGDDO15_CATEGORIES
        .iter()
        .map(|c| source.load(c).unwrap().plans.iter().filter(|p| p.goal.is_some()).count())
        .sum();
    assert_eq!(plans, expected, "every plan of every category is scored");
    assert!(doc["passed_by_nothing_done"].as_array().unwrap().is_empty());
}
