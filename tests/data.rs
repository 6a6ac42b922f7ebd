//! Data tests: the AGDDO15 loader and its errors, `agdo synth` determinism and layout, and
//! `agdo metrics` against the NumPy reference of the evaluation formulas (tools/metrics_ref.py).
#![allow(clippy::unwrap_used)]

use agdo_core::dataset::{Dataset, DatasetError, DatasetWriter};
use agdo_core::vocab::AGDDO15_AFFORDANCES;
use agdo_core::{Affordance, Category, Frame, Heatmap};
use std::path::{Path, PathBuf};
use std::process::Command;

fn agdo() -> Command {
    Command::new(env!("CARGO_BIN_EXE_agdo"))
}

fn python() -> String {
    std::env::var("AGDO_PYTHON").unwrap_or_else(|_| "/var/cache/agdo/venv/bin/python".into())
}

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A small deterministic generator, so that the maps differ without a dependency.
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32) / ((1u64 << 24) as f32)
    }
}

fn blobs(w: usize, h: usize, rng: &mut Lcg, n: usize, noise: f32) -> Heatmap {
    let mut m = Heatmap::from_fn(w, h, |_, _| 0.0);
    for _ in 0..n {
        let (cx, cy) = (rng.next() * w as f32, rng.next() * h as f32);
        m.add_gaussian_max(cx, cy, 3.0 + rng.next() * w as f32 / 8.0, 0.3 + 0.7 * rng.next());
    }
    let data = m.data().iter().map(|&v| v + noise * rng.next()).collect();
    Heatmap::new(w, h, data).unwrap()
}

fn parse_json(bytes: &[u8]) -> serde_json::Value {
    serde_json::from_slice(bytes).unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(bytes)))
}

#[test]
fn metrics_cli_agrees_with_numpy_reference() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = Lcg(42);
    // (pred size, gt size, blobs, noise): upsampling, downsampling, exact 224, noisy maps.
    let cases = [
        ((224, 224), (224, 224), 2, 0.0),
        ((16, 16), (160, 120), 3, 0.05),
        ((300, 260), (96, 200), 1, 0.2),
        ((57, 31), (224, 224), 4, 0.5),
        ((640, 480), (320, 240), 2, 0.01),
    ];
    let mut kld_seen = Vec::new();
    for (k, ((pw, ph), (gw, gh), n, noise)) in cases.into_iter().enumerate() {
        let pred = blobs(pw, ph, &mut rng, n, noise);
        let gt = blobs(gw, gh, &mut rng, 2, 0.0);
        let pred_path = dir.path().join(format!("pred{k}.npy"));
        let gt_path = dir.path().join(format!("gt{k}.png"));
        pred.write_npy(&pred_path).unwrap();
        agdo_core::dataset::heatmap_to_grey(&gt).save(&gt_path).unwrap();

        let ours = agdo().arg("metrics").arg("--pred").arg(&pred_path).arg("--gt").arg(&gt_path).output().unwrap();
        assert!(ours.status.success(), "agdo metrics failed: {}", String::from_utf8_lossy(&ours.stderr));
        let reference = Command::new(python())
            .arg(repo().join("tools/metrics_ref.py"))
            .arg(&pred_path)
            .arg(&gt_path)
            .output()
            .unwrap();
        assert!(reference.status.success(), "metrics_ref.py failed: {}", String::from_utf8_lossy(&reference.stderr));
        let (ours, reference) = (parse_json(&ours.stdout), parse_json(&reference.stdout));
        for key in ["kld", "sim", "nss"] {
            let (a, b) = (ours[key].as_f64().unwrap(), reference[key].as_f64().unwrap());
            assert!((a - b).abs() <= 1e-6, "case {k} {key}: agdo {a} vs numpy {b}");
        }
        kld_seen.push(ours["kld"].as_f64().unwrap());
    }
    // The cases are different maps, so the metric is not a constant.
    kld_seen.sort_by(f64::total_cmp);
    assert!(kld_seen[kld_seen.len() - 1] - kld_seen[0] > 0.1, "{kld_seen:?}");
}

#[test]
fn metrics_cli_rejects_bad_input_with_a_message() {
    let dir = tempfile::tempdir().unwrap();
    let pred = dir.path().join("flat.npy");
    Heatmap::from_fn(8, 8, |_, _| 0.5).write_npy(&pred).unwrap();
    let gt = dir.path().join("gt.png");
    agdo_core::dataset::heatmap_to_grey(&blobs(8, 8, &mut Lcg(1), 1, 0.0)).save(&gt).unwrap();
    let out = agdo().arg("metrics").arg("--pred").arg(&pred).arg("--gt").arg(&gt).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("prediction is constant") && err.contains("flat.npy"), "{err}");
    let missing =
        agdo().arg("metrics").arg("--pred").arg(dir.path().join("none.npy")).arg("--gt").arg(&gt).output().unwrap();
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("none.npy"));
}

/// A one-category data set with one test image, written by the library writer.
fn tiny_dataset(root: &Path) {
    let w = DatasetWriter::create(root).unwrap();
    let cat = Category::new("towel").unwrap();
    let rgb = image::RgbImage::from_pixel(40, 30, image::Rgb([120, 80, 40]));
    let maps: Vec<Heatmap> = (0..15).map(|k| blobs(40, 30, &mut Lcg(k), 1, 0.0)).collect();
    w.write_one_shot(&cat, &rgb, &maps).unwrap();
    let aff = Affordance::new("pick").unwrap();
    w.write_test(&aff, &cat, "towel_001", &rgb, &maps[7]).unwrap();
}

#[test]
fn loader_round_trips_the_writer() {
    let dir = tempfile::tempdir().unwrap();
    tiny_dataset(dir.path());
    let ds = Dataset::open(dir.path()).unwrap();
    assert_eq!(ds.one_shot.len(), 1);
    assert_eq!(ds.test.len(), 1);
    let ex = ds.one_shot[0].load().unwrap();
    assert_eq!(ex.heatmaps.len(), 15);
    let want = blobs(40, 30, &mut Lcg(3), 1, 0.0);
    let err = ex.heatmaps[3].data().iter().zip(want.data()).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
    assert!(err <= 0.5 / 255.0 + 1e-6, "uint8 round trip error {err}");
    let t = &ds.test[0];
    assert_eq!((t.affordance.as_str(), t.channel, t.category.as_str()), ("pick", 7, "towel"));
    assert_eq!(t.load().unwrap().gt.dimensions(), (40, 30));
}

#[test]
fn loader_names_a_missing_pair() {
    let dir = tempfile::tempdir().unwrap();
    tiny_dataset(dir.path());
    std::fs::remove_file(dir.path().join("one-shot-seen/towel.npy")).unwrap();
    let e = Dataset::open(dir.path()).unwrap_err();
    assert!(matches!(&e, DatasetError::MissingPair { expected, .. } if expected.ends_with("towel.npy")), "{e}");

    let dir = tempfile::tempdir().unwrap();
    tiny_dataset(dir.path());
    std::fs::remove_file(dir.path().join("Seen/testset/GT/pick/towel/towel_001.png")).unwrap();
    let e = Dataset::open(dir.path()).unwrap_err();
    assert!(e.to_string().contains("towel_001.jpg") && e.to_string().contains("towel_001.png"), "{e}");

    let dir = tempfile::tempdir().unwrap();
    tiny_dataset(dir.path());
    std::fs::remove_file(dir.path().join("Seen/testset/egocentric/pick/towel/towel_001.jpg")).unwrap();
    let e = Dataset::open(dir.path()).unwrap_err();
    assert!(matches!(&e, DatasetError::MissingPair { path, .. } if path.ends_with("towel_001.png")), "{e}");

    let e = Dataset::open(&dir.path().join("nowhere")).unwrap_err();
    assert!(matches!(e, DatasetError::MissingDir { .. }), "{e}");
}

#[test]
fn loader_rejects_wrong_channels_and_sizes() {
    // A uint8 .npy file (format 1.0) of the given shape, written by hand.
    let write_stack = |path: &Path, shape: &[u64]| {
        let dims: Vec<String> = shape.iter().map(u64::to_string).collect();
        let mut header = format!("{{'descr': '|u1', 'fortran_order': False, 'shape': ({},), }}", dims.join(", "));
        while (10 + header.len() + 1) % 64 != 0 {
            header.push(' ');
        }
        header.push('\n');
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        bytes.extend((header.len() as u16).to_le_bytes());
        bytes.extend(header.as_bytes());
        bytes.extend(std::iter::repeat_n(7u8, shape.iter().product::<u64>() as usize));
        std::fs::write(path, bytes).unwrap();
    };
    let dir = tempfile::tempdir().unwrap();
    tiny_dataset(dir.path());
    let npy = dir.path().join("one-shot-seen/towel.npy");
    write_stack(&npy, &[14, 30, 40]);
    let e = Dataset::open(dir.path()).unwrap().one_shot[0].load().unwrap_err();
    assert!(matches!(&e, DatasetError::Channels { expected: 15, shape, .. } if shape == &vec![14, 30, 40]), "{e}");
    write_stack(&npy, &[30, 40]);
    assert!(matches!(Dataset::open(dir.path()).unwrap().one_shot[0].load(), Err(DatasetError::Channels { .. })));

    write_stack(&npy, &[15, 31, 40]);
    let e = Dataset::open(dir.path()).unwrap().one_shot[0].load().unwrap_err();
    assert!(matches!(e, DatasetError::SizeMismatch { map_w: 40, map_h: 31, image_w: 40, image_h: 30, .. }), "{e}");

    image::GrayImage::new(20, 30).save(dir.path().join("Seen/testset/GT/pick/towel/towel_001.png")).unwrap();
    let e = Dataset::open(dir.path()).unwrap().test[0].load().unwrap_err();
    assert!(matches!(e, DatasetError::SizeMismatch { map_w: 20, .. }), "{e}");

    std::fs::create_dir_all(dir.path().join("Seen/testset/egocentric/grasp_sleve")).unwrap();
    let e = Dataset::open(dir.path()).unwrap_err();
    assert!(e.to_string().contains("did you mean `grasp_sleeve`"), "{e}");
}

fn synth(out: &Path, seed: u64) {
    let status = agdo()
        .args(["synth", "--per-category", "1", "--width", "160", "--height", "120", "--category", "towel,pants,mask"])
        .arg("--seed")
        .arg(seed.to_string())
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    assert!(status.status.success(), "agdo synth: {}", String::from_utf8_lossy(&status.stderr));
}

fn files(root: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_owned()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((p.strip_prefix(root).unwrap().to_owned(), std::fs::read(&p).unwrap()));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn synth_is_deterministic_for_a_seed() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) = (dir.path().join("a"), dir.path().join("b"), dir.path().join("c"));
    synth(&a, 11);
    synth(&b, 11);
    synth(&c, 12);
    let (fa, fb, fc) = (files(&a), files(&b), files(&c));
    assert!(fa.len() > 20, "only {} files", fa.len());
    assert_eq!(fa.iter().map(|f| &f.0).collect::<Vec<_>>(), fb.iter().map(|f| &f.0).collect::<Vec<_>>());
    for (x, y) in fa.iter().zip(&fb) {
        assert!(x.1 == y.1, "{} differs between two runs with the same seed", x.0.display());
    }
    let rgb = |f: &[(PathBuf, Vec<u8>)]| f.iter().find(|x| x.0.ends_with("towel_001/rgb.png")).unwrap().1.clone();
    assert_ne!(rgb(&fa), rgb(&fc), "another seed gave the same image");
}

#[test]
fn synth_writes_the_layout_frames_and_annotations() {
    let dir = tempfile::tempdir().unwrap();
    synth(dir.path(), 5);
    let ds = Dataset::open(dir.path()).unwrap();
    assert_eq!(ds.one_shot.len(), 3);
    for e in &ds.one_shot {
        let ex = e.load().unwrap();
        let present: Vec<&str> =
            AGDDO15_AFFORDANCES.iter().zip(&ex.heatmaps).filter(|(_, m)| m.max() > 0.5).map(|(a, _)| *a).collect();
        let frame = dir.path().join("frames").join(e.category.as_str()).join(format!("{}_000", e.category));
        let ann = agdo_core::inputs::read_annotations(&frame).unwrap();
        let mut annotated: Vec<&str> = ann.points.keys().map(String::as_str).collect();
        annotated.sort();
        assert_eq!(present, annotated, "{}", e.category);
    }
    // Every test entry's ground truth peaks at its annotated points.
    assert!(!ds.test.is_empty());
    for t in &ds.test {
        let s = t.load().unwrap();
        let frame_dir = dir.path().join("frames").join(t.category.as_str()).join(&t.name);
        let ann = agdo_core::inputs::read_annotations(&frame_dir).unwrap();
        for p in &ann.points[t.affordance.as_str()] {
            let v = s.gt.get_pixel(p[0].round() as u32, p[1].round() as u32).0[0];
            assert!(v > 230, "{}/{}: gt {v} at {p:?}", t.category, t.name);
        }
        let frame = Frame::load_dir(&frame_dir, 0, true).unwrap();
        let intr = frame.intrinsics.unwrap();
        assert_eq!((intr.width, intr.height), (160, 120));
        assert!((intr.fx - 610.0 * 0.25).abs() < 2.0, "fx {}", intr.fx);
    }
}
