//! Every reader of outside input, in one place: each takes bytes or text and returns a typed
//! error (or a reason) instead of panicking, and every length it reads is checked against a
//! limit before anything is allocated ([`crate::readers`] holds the checks they share).
//! [`targets`] names one entry point per reader; the cargo-fuzz targets under `fuzz/`, the
//! property tests and the crash regressions of the normal suite all call those same
//! functions. It sits above the modules it lists: none of them imports it.

pub use crate::dataset::{Dataset, decode_heatmap_stack};
pub use crate::frame::{check_intrinsics, decode_depth_mm, parse_intrinsics};
pub use crate::readers::*;
pub use crate::record::{parse_jsonl as parse_run_record, read_jsonl as read_run_record};
pub use crate::strategy::parse as parse_strategy;
pub use crate::synth::{parse_annotations, read_annotations};
pub use crate::weights::{WeightIndex, index_safetensors};
pub use crate::{geometry::parse_calibration, grasp::parse_problem as parse_assign_problem};

/// One entry point per reader, taking raw bytes and ignoring the answer: what the fuzz
/// targets, the property tests and the crash regressions call. Each must return, never panic.
pub mod targets {
    use std::path::Path;

    /// A reader entry point.
    pub type Target = fn(&[u8]);

    /// Every reader of this crate, by fuzz target name.
    pub const TARGETS: &[(&str, Target)] = &[
        ("strategy", strategy),
        ("calibration", calibration),
        ("intrinsics", intrinsics),
        ("frame_rgb", frame_rgb),
        ("frame_depth", frame_depth),
        ("safetensors", safetensors),
        ("assign_problem", assign_problem),
        ("run_record", run_record),
        ("scripted", scripted),
        ("dataset", dataset),
    ];

    fn text(data: &[u8]) -> Option<&str> {
        std::str::from_utf8(data).ok()
    }

    /// Strategy YAML through validation.
    pub fn strategy(data: &[u8]) {
        if let Some(t) = text(data) {
            let _ = super::parse_strategy(t, Path::new("fuzz.yaml"));
        }
    }

    /// Calibration YAML through validation.
    pub fn calibration(data: &[u8]) {
        if let Some(t) = text(data) {
            let _ = super::parse_calibration(t, "fuzz.yaml");
        }
    }

    /// Intrinsics JSON.
    pub fn intrinsics(data: &[u8]) {
        if let Some(t) = text(data) {
            let _ = super::parse_intrinsics(t);
        }
    }

    /// Colour frame images (PNG or JPEG), and grey masks.
    pub fn frame_rgb(data: &[u8]) {
        let _ = super::decode_rgb(data);
        let _ = super::decode_grey(data);
    }

    /// 16-bit depth PNGs.
    pub fn frame_depth(data: &[u8]) {
        let _ = super::decode_depth_mm(data);
    }

    /// Safetensors header and metadata, up to where tensors would be created.
    pub fn safetensors(data: &[u8]) {
        if let Ok(index) = super::index_safetensors(data) {
            let _ = index.affordances();
            for name in index.tensors.keys() {
                let _ = index.tensor_bytes(data, name);
            }
        }
    }

    /// The `agdo assign` problem JSON, solved when it parses.
    pub fn assign_problem(data: &[u8]) {
        if let Some(t) = text(data)
            && let Ok(problem) = super::parse_assign_problem(t)
        {
            let _ = crate::grasp::solve(&problem);
        }
    }

    /// A run record as `agdo replay` reads it: events, decisions and the files it names.
    pub fn run_record(data: &[u8]) {
        if let Some(t) = text(data)
            && let Ok(events) = super::parse_run_record(t, Path::new("record.jsonl"))
        {
            let _ = crate::record::decisions(&events);
            let _ = crate::record::recorded_files(&events);
        }
    }

    /// The scripted plugin's script, grounded once per prompt when it loads.
    pub fn scripted(data: &[u8]) {
        use crate::GroundingPlugin;
        let Some(t) = text(data) else { return };
        let empty = std::env::temp_dir().join("agdo-fuzz-scripted-empty");
        if let Ok(plugin) = crate::scripted::ScriptedPlugin::from_text(t, Path::new("fuzz.yaml"), &empty) {
            let frame = crate::Frame::rgb_only(0, image::RgbImage::new(2, 2));
            let prompts = plugin.vocabulary().to_vec();
            let _ = plugin.ground(&frame, &prompts);
        }
    }

    /// Data set files: one-shot heatmap stacks, heatmap `.npy` files and annotations.
    pub fn dataset(data: &[u8]) {
        let _ = super::decode_heatmap_stack(data);
        let _ = crate::Heatmap::from_npy_bytes(data);
        if let Some(t) = text(data) {
            let _ = super::parse_annotations(t);
        }
    }
}
