//! The simulated cell as a data engine: `agdo synth --world` organizes seeded towels in the
//! closed loop and labels the frame before each step with the template's points carried on the
//! cloth, as the camera sees them, in the AGDDO15 layout that `agdo eval` reads.

use crate::common::{agdo, text};
use agdo_core::dataset::Dataset;
use serde_json::Value;

#[test]
fn the_cell_labels_every_stage_of_seeded_runs_into_splits_that_eval_reads() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("data");
    let o = out.to_str().unwrap();
    let world = ["synth", "--world", "--category", "towel", "--train-seeds", "1", "--test-seeds", "1"];
    let run = agdo(&[&world[..], &["--test-first-seed", "101", "--jobs", "2", "--out", o]].concat());
    let (stdout, stderr) = text(&run);
    assert!(run.status.success(), "{stdout}{stderr}");
    assert!(stdout.contains("wrote 1 one-shot"), "{stdout}");

    let data = Dataset::open(&out).unwrap();
    assert_eq!(data.one_shot.len(), 1);
    let index: Vec<Value> = std::fs::read_to_string(out.join("world-frames.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let train: Vec<&Value> = index.iter().filter(|f| f["split"] == "train").collect();
    let test: Vec<&Value> = index.iter().filter(|f| f["split"] == "test").collect();
    assert_eq!(data.many_shot.len(), train.len());
    // A quarter fold is grounded at several stages: flat, then folded in half.
    assert!(train.len() >= 2 && !test.is_empty(), "{index:?}");
    assert!(index.iter().all(|f| f["category"] == "towel"));
    assert!(train.iter().all(|f| f["seed"] == 1) && test.iter().all(|f| f["seed"] == 101));
    // Once folded in half, the half underneath hides its points.
    let hidden = |f: &Value, why: &str| f["points"].as_array().unwrap().iter().filter(|p| p["hidden"] == why).count();
    assert!(index.iter().any(|f| hidden(f, "under_cloth") > 0), "{index:?}");
    // Each test image's ground truth peaks on the pixels of its visible points.
    assert!(!data.test.is_empty());
    for entry in &data.test {
        let frame = index.iter().find(|f| f["name"] == entry.name.as_str()).unwrap();
        let gt = entry.load().unwrap().gt;
        let points: Vec<&Value> = frame["points"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|p| p["affordance"] == entry.affordance.as_str() && p["hidden"].is_null())
            .collect();
        assert!(!points.is_empty(), "{}: an image of `{}` shows no point of it", entry.name, entry.affordance);
        for p in points {
            let [x, y] = [0, 1].map(|k| p["pixel"][k].as_f64().unwrap().round() as u32);
            assert!(gt.get_pixel(x, y)[0] >= 240, "{} `{}` at ({x}, {y})", entry.name, entry.affordance);
        }
    }
    // The heuristic is scored on the world's test split.
    let eval = agdo(&["eval", "--plugin", "heuristic", "--data", o]);
    let (stdout, stderr) = text(&eval);
    assert!(eval.status.success(), "{stdout}{stderr}");
    assert!(stdout.contains("KLD") && stdout.contains("NSS"), "{stdout}");

    // Labelling the same runs again writes the same data set.
    let before = std::fs::read(out.join("world-frames.jsonl")).unwrap();
    let again = agdo(&[&world[..], &["--test-first-seed", "101", "--reuse-runs", "--out", o]].concat());
    assert!(again.status.success(), "{:?}", text(&again));
    assert_eq!(std::fs::read(out.join("world-frames.jsonl")).unwrap(), before);

    // A test range that meets the training seeds is refused before anything runs.
    let bad = agdo(&[&world[..], &["--test-first-seed", "1", "--out", o]].concat());
    let (_, stderr) = text(&bad);
    assert!(!bad.status.success() && stderr.contains("meet the training seeds"), "{stderr}");
}
