//! bench tests: `agdo bench ground` on tiny random weights with the PyTorch reference writes
//! the JSON the README and the issue describe (every case, the matmul peak, load time, peak
//! RSS, the ratio to the reference) and its parity figures hold: fp32 within 1e-5 of the
//! reference, bf16 SIM near 1. Timings themselves are not asserted.

use crate::common::{agdo, text};

#[test]
fn bench_ground_reports_every_case_against_the_reference() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("bench.json");
    let out = agdo(&[
        "bench",
        "ground",
        "--size",
        "tiny",
        "--steps",
        "3",
        "--warmup",
        "1",
        "--threads",
        "1",
        "--reference",
        "--precision",
        "fp32,bf16",
        "--json",
        json.to_str().unwrap(),
    ]);
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "agdo bench ground failed:\n{stdout}\n{stderr}");
    println!("{stdout}");
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!((r["size"].as_str(), r["threads"].as_i64()), (Some("tiny"), Some(1)));
    for key in ["load_ms", "peak_rss_mb", "reference_ms_median"] {
        assert!(r[key].as_f64().is_some_and(|v| v > 0.0), "{key}: {}", r[key]);
    }
    // A peak was measured for each precision (how fast is the CPU's business: an AVX2-only
    // CPU emulates bf16 far below its fp32 rate), with the probe or step that reached it.
    for p in ["fp32", "bf16"] {
        assert!(r["matmul_peak_gflops"][p].as_f64().is_some_and(|v| v > 0.0), "{p} peak");
        assert!(r["peak_source"][p].as_str().is_some_and(|s| !s.is_empty()), "{p} peak source");
    }
    // The CPU is named with the instruction set libtorch dispatches to.
    assert!(r["cpu"]["model"].as_str().is_some_and(|m| !m.is_empty()));
    assert!(
        ["avx512", "avx2", "default"].contains(&r["cpu"]["aten_capability"].as_str().unwrap_or("")),
        "{}",
        r["cpu"]
    );
    let auto = if r["cpu"]["native_bf16"].as_bool().unwrap() { "bf16" } else { "fp32" };
    assert!(r["precision_auto"].as_str().unwrap().starts_with(auto), "{}", r["precision_auto"]);
    let cases = r["cases"].as_array().unwrap();
    let shape: Vec<(&str, u64)> =
        cases.iter().map(|c| (c["precision"].as_str().unwrap(), c["prompts"].as_u64().unwrap())).collect();
    assert_eq!(shape, vec![("fp32", 1), ("fp32", 15), ("bf16", 1), ("bf16", 15)]);
    for c in cases {
        for key in ["step_ms_median", "step_ms_p90", "gflop", "percent_of_peak", "ratio_to_reference"] {
            assert!(c[key].as_f64().is_some_and(|v| v > 0.0), "{key}: {c}");
        }
        assert!(c["step_ms_p90"].as_f64() >= c["step_ms_median"].as_f64());
        assert!(c["percent_of_peak"].as_f64().is_some_and(|v| v <= 100.0 + 1e-9), "above the peak: {c}");
    }
    // Fifteen prompts cost more than one.
    assert!(cases[1]["gflop"].as_f64() > cases[0]["gflop"].as_f64());
    let fp32 = r["parity"]["fp32"]["max_abs_diff"].as_f64().unwrap();
    assert!(fp32 < 1e-5, "fp32 differs from the reference by {fp32:e}");
    let bf16 = r["parity"]["bf16"]["sim_min"].as_f64().unwrap();
    assert!(bf16 > 0.98, "bf16 SIM against the reference {bf16}");
}

#[test]
fn bench_task_runs_the_seed_range_it_is_given() {
    let dir = tempfile::tempdir().unwrap();
    let out = agdo(&[
        "bench",
        "task",
        "--categories",
        "tie",
        "--seeds",
        "1",
        "--first-seed",
        "101",
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "agdo bench task failed:\n{stdout}\n{stderr}");
    let s: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("summary.json")).unwrap()).unwrap();
    assert_eq!((s["first_seed"].as_u64(), s["runs"].as_u64()), (Some(101), Some(1)));
    let seeds = &s["categories"]["tie"]["seeds"];
    assert_eq!(seeds[0]["seed"], 101, "{seeds}");
    // The run is the seed's: its record names seed 101, and no seed 1 ran.
    assert!(dir.path().join("runs/tie-101/record.jsonl").exists());
    assert!(!dir.path().join("runs/tie-1").exists());
    let record = std::fs::read_to_string(dir.path().join("runs/tie-101/record.jsonl")).unwrap();
    assert!(record.contains("\"seed\":101"), "the record names its seed");
    // The grid picture: one row (the tie), the run's first and last frames side by side.
    let grid = image::open(dir.path().join("grid.jpg")).expect("bench task writes grid.jpg").to_rgb8();
    let first = image::open(dir.path().join("runs/tie-101/frames/0/rgb.png")).unwrap();
    let side = first.width().max(first.height()).min(200);
    assert!(grid.width() >= 2 * side * first.width() / first.width().max(first.height()), "{}", grid.width());
    assert!(grid.height() <= side + 4, "one row: {}", grid.height());
    // The bar under the last frame says whether the goal was reached.
    let reached = s["categories"]["tie"]["succeeded"].as_u64() == Some(1);
    let bar = grid.get_pixel(grid.width() - 2, side * first.height() / first.width().max(first.height()) - 2);
    assert_eq!(bar[1] > bar[0], reached, "bar {bar:?} for a run that reached its goal: {reached}");
    let zero = agdo(&["bench", "task", "--first-seed", "0", "--out", dir.path().to_str().unwrap()]);
    assert!(!zero.status.success() && text(&zero).1.contains("--first-seed"), "{:?}", text(&zero));
}

#[test]
fn bench_serve_batches_the_queries_of_several_planners_and_counts_every_one() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("serve.json");
    let out = agdo(&[
        "bench",
        "serve",
        "--size",
        "tiny",
        "--planners",
        "4",
        "--replicas",
        "1,2",
        "--batch",
        "1,4",
        "--queries",
        "3",
        "--wait-ms",
        "50",
        "--json",
        json.to_str().unwrap(),
    ]);
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "{stdout}{stderr}");
    assert!(stdout.contains("x unbat.") && stdout.contains("% busy"), "{stdout}");
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(report["single"]["planners"], 1);
    assert_eq!(report["single"]["batches"], serde_json::json!({"1": 3}));
    let cases = report["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 4, "every replicas x batch combination");
    assert_eq!(report["direct"].as_array().unwrap().len(), 2, "the model alone at batch 1 and 4");
    for c in cases {
        // Every query answered once, by the replicas of its case.
        assert_eq!(c["queries"], 12, "{c}");
        let answered: u64 = c["per_replica"].as_object().unwrap().values().map(|v| v.as_u64().unwrap()).sum();
        assert_eq!(answered, 12, "{c}");
        assert_eq!(c["per_replica"].as_object().unwrap().len(), c["replicas"].as_u64().unwrap() as usize, "{c}");
        let frames: u64 = c["batches"]
            .as_object()
            .unwrap()
            .iter()
            .map(|(size, n)| size.parse::<u64>().unwrap() * n.as_u64().unwrap())
            .sum();
        assert_eq!(frames, 12, "{c}");
        let largest = c["batches"].as_object().unwrap().keys().map(|k| k.parse::<u64>().unwrap()).max().unwrap();
        assert!(largest <= c["max_batch"].as_u64().unwrap(), "{c}");
        if c["replicas"] == 1 && c["max_batch"] == 4 {
            // Four planners asking at once within a 50 ms wait share forward passes.
            assert!(largest > 1, "no batch formed: {c}");
        }
        assert!(c["percent_of_peak_busy"].as_f64().unwrap() > 0.0, "{c}");
    }
}
