//! The `os-agdo` and `ooal` grounding plugins: the adapter between the core
//! [`GroundingPlugin`] contract and the tch networks of `models`. Per frame, the visual stage
//! (DINOv2, merge, DefoSEM) and the ORB keypoints run once and are reused by every prompt
//! asked of that frame (cache keyed on the frame id and its pixels); only the requested
//! affordances go through the prompt learner, text encoder and decoder; OOAL's text features
//! are computed once per model. OS-AGDO refines its maps with OEKFM unless `no_oekfm`: ORB on
//! the grayscale 224x224 photo, or with option `oekfm_input=released` on the normalised tensor
//! times 255 cast to uint8 as the released code did.
//! Several frames (a grounding service batching queries from several cells) run as one batch
//! through every stage (`ground_batch`).
//! Every libtorch or OpenCV failure comes back as a [`GroundingError`], never a panic.

use crate::models::network::elapsed_ms;
use crate::models::oekfm::{self, OekfmInput, OrbParams};
use crate::models::preprocess;
use crate::models::weights::WeightsHash;
use crate::models::{GroundingModel, ModelError, ModelKind, StageTimes, VisualFeatures};
use agdo_core::{
    Affordance, BatchRequest, Frame, Grounding, GroundingError, GroundingPlugin, Heatmap, PluginConfig, PluginRegistry,
    Precision, PrecisionChoice,
};
use std::sync::Mutex;
use tch::{Device, Kind, Tensor};

/// Register `os-agdo` and `ooal`.
pub fn register(registry: &mut PluginRegistry) {
    for kind in [ModelKind::OsAgdo, ModelKind::Ooal] {
        registry.register(kind.name(), move |cfg| {
            Ok(Box::new(LearnedPlugin::from_config(kind, cfg)?) as Box<dyn GroundingPlugin>)
        });
    }
}

/// Parse a device name: `cpu`, `cuda` or `cuda:N` (an error when CUDA is not available).
pub fn parse_device(name: Option<&str>) -> Result<Device, String> {
    match name.unwrap_or("cpu") {
        "cpu" => Ok(Device::Cpu),
        other => {
            let index = match other.strip_prefix("cuda") {
                Some("") => 0,
                Some(rest) => rest
                    .strip_prefix(':')
                    .and_then(|n| n.parse::<usize>().ok())
                    .ok_or_else(|| format!("unknown device `{other}`"))?,
                None => return Err(format!("unknown device `{other}` (expected cpu, cuda or cuda:N)")),
            };
            if !tch::Cuda::is_available() || index >= tch::Cuda::device_count().max(0) as usize {
                return Err(format!("device `{other}` is not available (CUDA devices: {})", tch::Cuda::device_count()));
            }
            Ok(Device::Cuda(index))
        }
    }
}

/// The answer for one prompt with both maps: the raw head output and, for OS-AGDO with OEKFM
/// on, the refined one.
#[derive(Debug, Clone)]
pub struct StagedGrounding {
    pub prompt: Affordance,
    /// 224x224 raw heatmap (sigmoid of the head, before OEKFM).
    pub raw: Heatmap,
    /// 224x224 heatmap after OEKFM.
    pub refined: Option<Heatmap>,
}

impl StagedGrounding {
    /// The map the plugin answers with: refined when present.
    pub fn answer(&self) -> &Heatmap {
        self.refined.as_ref().unwrap_or(&self.raw)
    }
}

/// What identifies a frame for the cache: its id, size and a hash of its pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct FrameKey {
    id: u64,
    width: u32,
    height: u32,
    pixels: u64,
}

impl FrameKey {
    fn of(frame: &Frame) -> Self {
        // FNV-1a over the pixels, eight bytes at a time: well under a millisecond for a
        // 640x480 frame, and catches a reused id.
        let raw = frame.rgb.as_raw();
        let chunks = raw.chunks_exact(8);
        let tail = chunks.remainder();
        let step = |h: u64, v: u64| (h ^ v).wrapping_mul(0x100_0000_01b3);
        let mut pixels = 0xcbf2_9ce4_8422_2325u64;
        for c in chunks {
            pixels = step(pixels, u64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]));
        }
        for &b in tail {
            pixels = step(pixels, u64::from(b));
        }
        Self { id: frame.id, width: frame.rgb.width(), height: frame.rgb.height(), pixels }
    }
}

struct FrameCache {
    key: FrameKey,
    visual: VisualFeatures,
    keypoints: Option<Vec<[f32; 2]>>,
}

struct State {
    model: GroundingModel,
    frame: Option<FrameCache>,
    /// OOAL text features of every channel (K, C), computed on first use.
    ooal_text: Option<Tensor>,
    fixed_keypoints: Option<Vec<[f32; 2]>>,
    /// Stage times of the last grounding call.
    times: Option<StageTimes>,
}

/// OS-AGDO or OOAL behind the grounding-plugin contract.
pub struct LearnedPlugin {
    kind: ModelKind,
    vocabulary: Vec<Affordance>,
    weights_hash: Option<std::sync::Arc<WeightsHash>>,
    use_oekfm: bool,
    orb: OrbParams,
    oekfm_input: OekfmInput,
    precision: Precision,
    precision_reason: String,
    state: Mutex<State>,
}

impl LearnedPlugin {
    /// Build from the typed plugin configuration (`weights` required; `precision`, `device`,
    /// `no_oekfm`; option `orb_features` overrides the ORB keypoint budget, option
    /// `oekfm_input` = `photo` or `released` picks what ORB looks at).
    pub fn from_config(kind: ModelKind, cfg: &PluginConfig) -> Result<Self, GroundingError> {
        let plugin = kind.name().to_owned();
        let path = cfg.weights.as_ref().ok_or_else(|| GroundingError::MissingConfig {
            plugin: plugin.clone(),
            what: "a weight file (--weights FILE.safetensors)".into(),
        })?;
        let weights_err =
            |reason: String| GroundingError::Weights { plugin: plugin.clone(), path: path.clone(), reason };
        let device = parse_device(cfg.device.as_deref())
            .map_err(|reason| GroundingError::Backend { plugin: plugin.clone(), reason })?;
        let resolved = resolve_precision(cfg.precision, device);
        if let Some(w) = &resolved.warning {
            tracing::warn!(plugin = %plugin, "{w}");
        }
        tracing::info!(plugin = %plugin, precision = %resolved.precision, reason = %resolved.reason, "precision");
        let model = GroundingModel::load(path, device, resolved.precision).map_err(|e| weights_err(e.to_string()))?;
        if model.kind() != kind {
            return Err(weights_err(format!("holds a `{}` model, not `{}`", model.kind().name(), kind.name())));
        }
        let mut orb = OrbParams::default();
        if let Some(v) = cfg.options.get("orb_features") {
            orb.features = v.parse().map_err(|_| GroundingError::Backend {
                plugin: plugin.clone(),
                reason: format!("option orb_features `{v}` is not a count"),
            })?;
        }
        let oekfm_input = match cfg.options.get("oekfm_input") {
            Some(v) => v.parse().map_err(|reason| GroundingError::Backend { plugin: plugin.clone(), reason })?,
            None => OekfmInput::Photo,
        };
        let mut plugin = Self::from_model(model, !cfg.no_oekfm).map_err(|e| weights_err(e.to_string()))?;
        plugin.precision_reason = resolved.reason;
        plugin.orb = orb;
        plugin.oekfm_input = oekfm_input;
        Ok(plugin)
    }

    /// Wrap a model already in memory (e.g. a random one in tests, or one being trained).
    pub fn from_model(model: GroundingModel, use_oekfm: bool) -> Result<Self, ModelError> {
        let vocabulary = model
            .affordances()
            .iter()
            .map(|a| Affordance::new(a).map_err(|e| ModelError::Config(format!("affordance name `{a}`: {e}"))))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            kind: model.kind(),
            vocabulary,
            weights_hash: model.weights_hash_handle(),
            use_oekfm: use_oekfm && model.config().uses_oekfm(),
            orb: OrbParams::default(),
            oekfm_input: OekfmInput::Photo,
            precision: model.precision(),
            precision_reason: format!("{} (a model in memory)", model.precision()),
            state: Mutex::new(State { model, frame: None, ooal_text: None, fixed_keypoints: None, times: None }),
        })
    }

    /// Use these keypoints for OEKFM instead of ORB (`None`: back to ORB).
    pub fn set_fixed_keypoints(&self, keypoints: Option<Vec<[f32; 2]>>) {
        if let Ok(mut state) = self.state.lock() {
            state.fixed_keypoints = keypoints;
            state.frame = None;
        }
    }

    /// Wall time of each stage of the last grounding call (visual stages 0 on a cached frame).
    pub fn last_stage_times(&self) -> Option<StageTimes> {
        self.state.lock().ok().and_then(|s| s.times)
    }

    /// What ORB looks at in OEKFM.
    pub fn oekfm_input(&self) -> OekfmInput {
        self.oekfm_input
    }

    /// The OEKFM keypoints of the frame grounded last (`None` without OEKFM).
    pub fn last_keypoints(&self) -> Option<Vec<[f32; 2]>> {
        self.state.lock().ok().and_then(|s| s.frame.as_ref().and_then(|f| f.keypoints.clone()))
    }

    /// Whether OEKFM refines the answers.
    pub fn uses_oekfm(&self) -> bool {
        self.use_oekfm
    }

    fn backend(&self, e: impl std::fmt::Display) -> GroundingError {
        GroundingError::Backend { plugin: self.kind.name().to_owned(), reason: e.to_string() }
    }

    /// Ground every prompt, returning the raw and the refined map of each.
    #[tracing::instrument(skip_all, fields(plugin = self.kind.name(), frame = frame.id, prompts = prompts.len()))]
    pub fn ground_stages(&self, frame: &Frame, prompts: &[Affordance]) -> Result<Vec<StagedGrounding>, GroundingError> {
        self.check_prompts(prompts)?;
        if frame.rgb.width() == 0 || frame.rgb.height() == 0 {
            return Err(GroundingError::BadFrame {
                plugin: self.kind.name().to_owned(),
                reason: "the colour image is empty".into(),
            });
        }
        if prompts.is_empty() {
            return Ok(Vec::new());
        }
        let channels: Vec<i64> =
            prompts.iter().filter_map(|p| self.vocabulary.iter().position(|v| v == p)).map(|i| i as i64).collect();
        let mut state = self.state.lock().map_err(|_| self.backend("model state poisoned by an earlier failure"))?;
        let _no_grad = tch::no_grad_guard();
        let mut times = StageTimes::default();
        let (raw, refined) = self.run(&mut state, frame, &channels, &mut times).map_err(|e| self.backend(e))?;
        let started = std::time::Instant::now();
        let mut out = Vec::with_capacity(prompts.len());
        for (i, prompt) in prompts.iter().enumerate() {
            let raw_map = to_heatmap(&raw, i as i64).map_err(|e| self.backend(e))?;
            let refined_map = match &refined {
                Some(r) => Some(to_heatmap(r, i as i64).map_err(|e| self.backend(e))?),
                None => None,
            };
            out.push(StagedGrounding { prompt: prompt.clone(), raw: raw_map, refined: refined_map });
        }
        times.output = elapsed_ms(started);
        state.times = Some(times);
        Ok(out)
    }

    /// Ground several frames, each with its own prompts, in one forward pass: the frames go
    /// through the visual stage as one batch, the text side runs once over every frame's
    /// prompts (the union of the prompts asked), then the decoder and the head; OEKFM refines
    /// each frame with its own keypoints. One answer per request, in order; a request that
    /// fails its checks gets its own error and leaves the others alone. A batch of one takes
    /// [`Self::ground_stages`] (and its frame cache).
    #[tracing::instrument(skip_all, fields(plugin = self.kind.name(), frames = requests.len()))]
    pub fn ground_stages_batch(
        &self,
        requests: &[BatchRequest<'_>],
    ) -> Vec<Result<Vec<StagedGrounding>, GroundingError>> {
        let mut out: Vec<Option<Result<Vec<StagedGrounding>, GroundingError>>> = requests
            .iter()
            .map(|r| {
                if let Err(e) = self.check_prompts(r.prompts) {
                    Some(Err(e))
                } else if r.frame.rgb.width() == 0 || r.frame.rgb.height() == 0 {
                    Some(Err(GroundingError::BadFrame {
                        plugin: self.kind.name().to_owned(),
                        reason: "the colour image is empty".into(),
                    }))
                } else if r.prompts.is_empty() {
                    Some(Ok(Vec::new()))
                } else {
                    None
                }
            })
            .collect();
        let pending: Vec<usize> = (0..requests.len()).filter(|&i| out[i].is_none()).collect();
        if pending.len() == 1 {
            let r = &requests[pending[0]];
            out[pending[0]] = Some(self.ground_stages(r.frame, r.prompts));
        } else if pending.len() > 1 {
            let batch: Vec<BatchRequest<'_>> = pending.iter().map(|&i| requests[i]).collect();
            let answers = match self.state.lock() {
                Ok(mut state) => {
                    let _no_grad = tch::no_grad_guard();
                    self.run_batch(&mut state, &batch).map_err(|e| e.to_string())
                }
                Err(_) => Err("model state poisoned by an earlier failure".to_owned()),
            };
            match answers {
                Ok(answers) => {
                    for (&i, answer) in pending.iter().zip(answers) {
                        out[i] = Some(Ok(answer));
                    }
                }
                Err(reason) => {
                    for &i in &pending {
                        out[i] = Some(Err(self.backend(&reason)));
                    }
                }
            }
        }
        out.into_iter()
            .map(|o| o.unwrap_or_else(|| Err(self.backend("a request of the batch was left unanswered"))))
            .collect()
    }

    fn run_batch(
        &self,
        state: &mut State,
        batch: &[BatchRequest<'_>],
    ) -> Result<Vec<Vec<StagedGrounding>>, ModelError> {
        let mut times = StageTimes::default();
        let device = state.model.device();
        // The union of the prompts asked, in the order first asked; each request's rows in it.
        let mut union: Vec<i64> = Vec::new();
        let rows: Vec<Vec<i64>> = batch
            .iter()
            .map(|r| {
                r.prompts
                    .iter()
                    .filter_map(|p| self.vocabulary.iter().position(|v| v == p))
                    .map(|c| {
                        let c = c as i64;
                        match union.iter().position(|&u| u == c) {
                            Some(row) => row as i64,
                            None => {
                                union.push(c);
                                union.len() as i64 - 1
                            }
                        }
                    })
                    .collect()
            })
            .collect();
        let started = std::time::Instant::now();
        let prepared =
            batch.iter().map(|r| preprocess::prepare(&r.frame.rgb, device)).collect::<Result<Vec<_>, _>>()?;
        let images = Tensor::f_cat(&prepared.iter().map(|p| p.tensor.shallow_clone()).collect::<Vec<_>>(), 0)?;
        times.preprocess = elapsed_ms(started);
        let net = state.model.network();
        let visual = net.visual_timed(&images, None, &mut times)?;
        let started = std::time::Instant::now();
        let keypoints = prepared
            .iter()
            .map(|p| match (&state.fixed_keypoints, self.use_oekfm) {
                (_, false) => Ok(None),
                (Some(fixed), true) => Ok(Some(fixed.clone())),
                (None, true) => match self.oekfm_input {
                    OekfmInput::Photo => oekfm::orb_keypoints(&p.rgb, &self.orb).map(Some),
                    OekfmInput::Released => {
                        oekfm::orb_keypoints(&oekfm::released_image(&p.tensor)?, &self.orb).map(Some)
                    }
                },
            })
            .collect::<Result<Vec<_>, ModelError>>()?;
        times.orb = elapsed_ms(started);
        let started = std::time::Instant::now();
        let text = match self.kind {
            ModelKind::OsAgdo => net.text(&union, &visual)?,
            ModelKind::Ooal => {
                if state.ooal_text.is_none() {
                    let all: Vec<i64> = (0..net.config.n_affordances).collect();
                    state.ooal_text = Some(net.text_features(&all)?);
                }
                let all = state.ooal_text.as_ref().ok_or_else(|| ModelError::Input("text cache is empty".into()))?;
                let index = Tensor::f_from_slice(&union)?.f_to(all.device())?;
                let features = all.f_index_select(0, &index)?;
                let (k, c) = (features.size()[0], features.size()[1]);
                features.f_unsqueeze(0)?.f_expand([batch.len() as i64, k, c], false)?
            }
        };
        times.text = elapsed_ms(started);
        let started = std::time::Instant::now();
        let decoded = net.decode(&text, &visual)?;
        times.decoder = elapsed_ms(started);
        let started = std::time::Instant::now();
        let maps = net.heatmaps(&decoded, &visual)?;
        times.head = elapsed_ms(started);
        let mut answers = Vec::with_capacity(batch.len());
        let (mut oekfm_ms, mut output_ms) = (0.0, 0.0);
        for (i, (request, rows)) in batch.iter().zip(&rows).enumerate() {
            let index = Tensor::f_from_slice(rows)?.f_to(maps.device())?;
            let raw = maps.f_select(0, i as i64)?.f_index_select(0, &index)?;
            let started = std::time::Instant::now();
            let refined = match &keypoints[i] {
                Some(kps) => Some(oekfm::refine(&raw, kps)?),
                None => None,
            };
            oekfm_ms += elapsed_ms(started);
            let started = std::time::Instant::now();
            let mut answer = Vec::with_capacity(request.prompts.len());
            for (k, prompt) in request.prompts.iter().enumerate() {
                let refined = match &refined {
                    Some(r) => Some(to_heatmap(r, k as i64)?),
                    None => None,
                };
                answer.push(StagedGrounding { prompt: prompt.clone(), raw: to_heatmap(&raw, k as i64)?, refined });
            }
            output_ms += elapsed_ms(started);
            answers.push(answer);
        }
        times.oekfm = oekfm_ms;
        times.output = output_ms;
        tracing::debug!(frames = batch.len(), prompts = union.len(), ms = times.total(), "batched grounding");
        state.times = Some(times);
        Ok(answers)
    }

    fn run(
        &self,
        state: &mut State,
        frame: &Frame,
        channels: &[i64],
        times: &mut StageTimes,
    ) -> Result<(Tensor, Option<Tensor>), ModelError> {
        let key = FrameKey::of(frame);
        if state.frame.as_ref().map(|c| c.key) != Some(key) {
            let started = std::time::Instant::now();
            let device = state.model.device();
            let prepared = preprocess::prepare(&frame.rgb, device)?;
            times.preprocess = elapsed_ms(started);
            let visual = state.model.network().visual_timed(&prepared.tensor, None, times)?;
            let started = std::time::Instant::now();
            let keypoints = match (&state.fixed_keypoints, self.use_oekfm) {
                (_, false) => None,
                (Some(fixed), true) => Some(fixed.clone()),
                (None, true) => Some(match self.oekfm_input {
                    OekfmInput::Photo => oekfm::orb_keypoints(&prepared.rgb, &self.orb)?,
                    OekfmInput::Released => oekfm::orb_keypoints(&oekfm::released_image(&prepared.tensor)?, &self.orb)?,
                }),
            };
            times.orb = elapsed_ms(started);
            tracing::debug!(
                ms = times.preprocess + times.backbone + times.merge + times.defosem + times.orb,
                keypoints = keypoints.as_ref().map(Vec::len),
                "visual stage"
            );
            state.frame = Some(FrameCache { key, visual, keypoints });
        }
        let started = std::time::Instant::now();
        let model = &state.model;
        let cache = state.frame.as_ref().ok_or_else(|| ModelError::Input("frame cache is empty".into()))?;
        let net = model.network();
        let text = match self.kind {
            ModelKind::OsAgdo => net.text(channels, &cache.visual)?,
            ModelKind::Ooal => {
                if state.ooal_text.is_none() {
                    let all: Vec<i64> = (0..net.config.n_affordances).collect();
                    state.ooal_text = Some(net.text_features(&all)?);
                }
                let all = state.ooal_text.as_ref().ok_or_else(|| ModelError::Input("text cache is empty".into()))?;
                let index = Tensor::f_from_slice(channels)?.f_to(all.device())?;
                all.f_index_select(0, &index)?.f_unsqueeze(0)?
            }
        };
        times.text = elapsed_ms(started);
        let started = std::time::Instant::now();
        let decoded = net.decode(&text, &cache.visual)?;
        times.decoder = elapsed_ms(started);
        let started = std::time::Instant::now();
        let raw = net.heatmaps(&decoded, &cache.visual)?.f_select(0, 0)?;
        times.head = elapsed_ms(started);
        let started = std::time::Instant::now();
        let refined = match &cache.keypoints {
            Some(kps) => Some(oekfm::refine(&raw, kps)?),
            None => None,
        };
        times.oekfm = elapsed_ms(started);
        tracing::debug!(
            ms = times.text + times.decoder + times.head + times.oekfm,
            prompts = channels.len(),
            "text, decoder and head"
        );
        Ok((raw, refined))
    }
}

/// The answers of staged groundings: the refined map where there is one, its peak as the
/// confidence.
fn answers(staged: Vec<StagedGrounding>) -> Vec<Grounding> {
    staged
        .into_iter()
        .map(|g| {
            let heatmap = g.answer().clone();
            let confidence = heatmap.max().clamp(0.0, 1.0);
            Grounding { prompt: g.prompt, heatmap, confidence }
        })
        .collect()
}

/// Channel `i` of (K, H, W) maps as a core heatmap.
fn to_heatmap(maps: &Tensor, i: i64) -> Result<Heatmap, ModelError> {
    let map = maps.f_select(0, i)?.f_to_kind(Kind::Float)?.f_to(Device::Cpu)?.f_contiguous()?;
    let size = map.size();
    let n = map.numel();
    let mut data = vec![0f32; n];
    map.f_copy_data(&mut data, n)?;
    Heatmap::new(size[1] as usize, size[0] as usize, data).map_err(|e| ModelError::Input(e.to_string()))
}

impl GroundingPlugin for LearnedPlugin {
    fn name(&self) -> &str {
        self.kind.name()
    }

    fn vocabulary(&self) -> &[Affordance] {
        &self.vocabulary
    }

    fn ground(&self, frame: &Frame, prompts: &[Affordance]) -> Result<Vec<Grounding>, GroundingError> {
        self.ground_stages(frame, prompts).map(answers)
    }

    fn ground_batch(&self, requests: &[BatchRequest<'_>]) -> Vec<Result<Vec<Grounding>, GroundingError>> {
        self.ground_stages_batch(requests).into_iter().map(|r| r.map(answers)).collect()
    }

    fn weights_hash(&self) -> Option<String> {
        self.weights_hash.as_ref().and_then(|h| h.get()).map(str::to_owned)
    }

    fn precision(&self) -> Option<(Precision, String)> {
        Some((self.precision, self.precision_reason.clone()))
    }
}

/// The precision to compute in on `device`: on a CPU as [`crate::cpu::CpuInfo::resolve`]
/// says; on a CUDA device `auto` takes bf16 (native on every GPU since Ampere).
pub fn resolve_precision(choice: PrecisionChoice, device: Device) -> crate::cpu::Resolved {
    match device {
        Device::Cpu => crate::cpu::this_cpu().resolve(choice),
        _ => {
            let precision = choice.fixed().unwrap_or(Precision::Bf16);
            let how = if choice == PrecisionChoice::Auto { "auto" } else { "as asked" };
            crate::cpu::Resolved { precision, reason: format!("{precision} on the GPU ({how})"), warning: None }
        }
    }
}
