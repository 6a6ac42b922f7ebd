//! Floating-point operation counts of one grounding step of OS-AGDO (IROS 2025) or OOAL
//! (CVPR 2024), for benchmarks: a multiply-add counts 2, only the matrix products and
//! convolutions are counted (norms, activations and softmax are a few percent at most). The
//! visual pass is DINOv2 (patch embedding, blocks), the merge and DefoSEM; the text side runs
//! the CLIP text transformer over each asked prompt, cut after its last end-of-text position
//! here (the causal mask makes later tokens irrelevant) or over the full 77 tokens of every
//! prompt as the released code does; then the decoder and the head.

use super::config::{ModelConfig, ModelKind};

/// Operation counts of one step, in GFLOP.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct StepFlops {
    pub visual: f64,
    pub text: f64,
    pub decoder: f64,
    pub total: f64,
}

/// DINOv2, merge and DefoSEM on one 224x224 image.
pub fn visual_flops(cfg: &ModelConfig) -> f64 {
    let g2 = (cfg.grid() * cfg.grid()) as f64;
    let d = cfg.dino.dim as f64;
    let n = g2 + 1.0;
    let patch = 2.0 * g2 * d * (3 * cfg.dino.patch * cfg.dino.patch) as f64;
    let mlp = cfg.dino.mlp as f64;
    let block = 2.0 * n * d * 3.0 * d + 2.0 * 2.0 * n * n * d + 2.0 * n * d * d + 2.0 * 2.0 * n * d * mlp;
    let dino = patch + block * cfg.dino.depth as f64;
    let c = cfg.dim as f64;
    let h = cfg.embed_hidden as f64;
    let merge = cfg.merge_layers as f64 * 2.0 * g2 * d * d + 2.0 * g2 * d * h + 2.0 * g2 * h * c + 2.0 * d * c;
    let sem = match cfg.kind {
        ModelKind::OsAgdo if !cfg.without.defosem => {
            let hs = cfg.sem_hidden as f64;
            let label = 2.0 * g2 * c * (cfg.sem_label_channels * 9) as f64;
            label + 2.0 * g2 * 2.0 * c * hs + 2.0 * g2 * hs * c + 2.0 * g2 * c
        }
        _ => 0.0,
    };
    dino + merge + sem
}

/// The CLIP text transformer over `prompts` sequences of `tokens` tokens each, and the
/// projection of each end-of-text token.
pub fn text_flops(cfg: &ModelConfig, prompts: usize, tokens: i64) -> f64 {
    let t = &cfg.text;
    let (w, l) = (t.width as f64, tokens as f64);
    let layer = 2.0 * l * w * 3.0 * w + 2.0 * 2.0 * l * l * w + 2.0 * l * w * w + 2.0 * 2.0 * l * w * t.mlp as f64;
    prompts as f64 * (layer * t.layers as f64 + 2.0 * w * t.embed_dim as f64)
}

/// The decoder layers and the heatmap head for `prompts` queries.
pub fn decoder_flops(cfg: &ModelConfig, prompts: usize) -> f64 {
    let (k, n, c) = (prompts as f64, (cfg.grid() * cfg.grid()) as f64, cfg.dim as f64);
    let layer = 2.0 * k * c * c
        + 2.0 * 2.0 * n * c * c
        + 2.0 * 2.0 * k * n * c
        + 2.0 * n * c
        + 2.0 * k * c * c
        + 2.0 * 2.0 * k * c * cfg.decoder_ffn as f64;
    layer * cfg.decoder_layers as f64 + 2.0 * k * c * n
}

fn step(cfg: &ModelConfig, prompts: usize, tokens: i64) -> StepFlops {
    let (visual, text, decoder) = (visual_flops(cfg), text_flops(cfg, prompts, tokens), decoder_flops(cfg, prompts));
    let g = 1e-9;
    StepFlops { visual: visual * g, text: text * g, decoder: decoder * g, total: (visual + text + decoder) * g }
}

/// One step of this implementation: the asked prompts, whose end-of-text positions are
/// `eot`, go through the text transformer cut after the last of them.
pub fn step_flops(cfg: &ModelConfig, eot: &[i64]) -> StepFlops {
    let tokens = eot.iter().max().map_or(0, |e| e + 1);
    step(cfg, eot.len(), tokens)
}

/// One forward of the released code: every affordance over the full context.
pub fn released_flops(cfg: &ModelConfig) -> StepFlops {
    step(cfg, cfg.n_affordances as usize, cfg.text.context_length)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base_counts_match_the_published_sizes() {
        let cfg = ModelConfig::base(ModelKind::OsAgdo);
        // DINOv2 ViT-B/14 at 224 px is about 46 GFLOP; the CLIP text transformer about 6 per prompt.
        let dino_and_rest = visual_flops(&cfg) * 1e-9;
        assert!((46.0..50.0).contains(&dino_and_rest), "{dino_and_rest}");
        let text = text_flops(&cfg, 1, 77) * 1e-9;
        assert!((5.5..6.5).contains(&text), "{text}");
        let released = released_flops(&cfg);
        assert!(released.total > step_flops(&cfg, &[29]).total * 2.0);
        assert!((step_flops(&cfg, &[29, 30]).text - 2.0 * text_flops(&cfg, 1, 31) * 1e-9).abs() < 1e-9);
    }
}
