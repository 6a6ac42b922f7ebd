//! The wire format of the remote grounding service (schemas `agdo.grounding.request/1`,
//! `agdo.grounding.reply/1`, `agdo.grounding.error/1`, `agdo.grounding.describe/1`; see
//! `robots/remote.md`). Requests and replies are framed like the RGB-D messages: a 4-byte
//! magic, a u32 little-endian header length, a JSON header, then binary blocks. Errors and the
//! describe answer are plain JSON. Every decoder checks sizes before it allocates and returns
//! a [`WireError`] naming what is wrong instead of panicking.

use agdo_core::{Affordance, DepthImage, Frame, Grounding, GroundingError, Heatmap, Intrinsics};
use serde::{Deserialize, Serialize};
use zenoh::bytes::Encoding;

/// Schema id of grounding requests (encoding `application/octet-stream;agdo.grounding.request/1`).
pub const REQUEST_SCHEMA: &str = "agdo.grounding.request/1";
/// Schema id of grounding replies (encoding `application/octet-stream;agdo.grounding.reply/1`).
pub const REPLY_SCHEMA: &str = "agdo.grounding.reply/1";
/// Schema id of error replies (encoding `application/json;agdo.grounding.error/1`).
pub const ERROR_SCHEMA: &str = "agdo.grounding.error/1";
/// Schema id of describe answers (encoding `application/json;agdo.grounding.describe/1`).
pub const DESCRIBE_SCHEMA: &str = "agdo.grounding.describe/1";
/// First four bytes of a request.
pub const REQUEST_MAGIC: &[u8; 4] = b"GRDQ";
/// First four bytes of a reply.
pub const REPLY_MAGIC: &[u8; 4] = b"GRDR";
/// Largest image or heatmap side accepted (pixels).
pub const MAX_SIDE: usize = 8192;
/// Most prompts in one request.
pub const MAX_PROMPTS: usize = 256;
/// Largest JSON header of a request or reply (bytes).
pub const MAX_HEADER_BYTES: usize = 1 << 20;
/// Largest vocabulary of a describe answer.
pub const MAX_VOCABULARY: usize = 4096;

/// Why a message could not be built or read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WireError {
    #[error("{what}: expected encoding `{expected}`, got `{got}`")]
    Encoding { what: &'static str, expected: String, got: String },
    #[error("{what}: {reason}")]
    Malformed { what: &'static str, reason: String },
}

fn malformed(what: &'static str) -> impl Fn(String) -> WireError {
    move |reason| WireError::Malformed { what, reason }
}

/// Encoding of requests.
pub fn request_encoding() -> Encoding {
    Encoding::APPLICATION_OCTET_STREAM.with_schema(REQUEST_SCHEMA)
}
/// Encoding of replies.
pub fn reply_encoding() -> Encoding {
    Encoding::APPLICATION_OCTET_STREAM.with_schema(REPLY_SCHEMA)
}
/// Encoding of error replies.
pub fn error_encoding() -> Encoding {
    Encoding::APPLICATION_JSON.with_schema(ERROR_SCHEMA)
}
/// Encoding of describe answers.
pub fn describe_encoding() -> Encoding {
    Encoding::APPLICATION_JSON.with_schema(DESCRIBE_SCHEMA)
}

/// Check that a message carries the expected encoding (MIME type and schema id).
pub fn check_encoding(what: &'static str, got: Option<&Encoding>, expected: &Encoding) -> Result<(), WireError> {
    let got = got.map(|e| e.to_string()).unwrap_or_default();
    let expected = expected.to_string();
    if got != expected {
        return Err(WireError::Encoding { what, expected, got });
    }
    Ok(())
}

/// The JSON header of a request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RequestHeader {
    pub schema: String,
    /// Chosen by the client; the reply echoes it.
    pub request_id: u64,
    /// `Frame::id` of the frame, for the plugin's per-frame caches.
    pub frame_id: u64,
    pub prompts: Vec<Affordance>,
    /// Length of the colour PNG block that follows the header.
    pub rgb_png_len: u64,
    /// Length of the depth PNG block (16-bit grey, millimetres) after it; 0 when absent.
    pub depth_png_len: u64,
    /// Colour intrinsics, when the frame has them.
    pub intrinsics: Option<Intrinsics>,
}

/// A decoded request.
#[derive(Debug, Clone)]
pub struct GroundRequest {
    pub request_id: u64,
    pub frame: Frame,
    pub prompts: Vec<Affordance>,
}

/// Per-prompt entry of a reply header; the block holds the confidence and the map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReplyEntry {
    pub prompt: Affordance,
    pub width: usize,
    pub height: usize,
}

/// The JSON header of a reply.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReplyHeader {
    pub schema: String,
    pub request_id: u64,
    pub frame_id: u64,
    /// Name of the served plugin.
    pub plugin: String,
    pub groundings: Vec<ReplyEntry>,
    /// Which replica of a pool answered, and in what batch.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub served_by: Option<ServedBy>,
}

/// Which replica of a grounding pool answered a query, how many frames its forward pass
/// held and how long that pass took.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServedBy {
    pub replica: String,
    /// Frames grounded in the same forward pass (1: alone).
    pub batch: usize,
    /// Wall time of the plugin call for the whole batch.
    pub forward_ms: f64,
}

/// A decoded reply.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundReply {
    pub request_id: u64,
    pub frame_id: u64,
    pub plugin: String,
    pub groundings: Vec<Grounding>,
    pub served_by: Option<ServedBy>,
}

/// A grounding error as it travels: one kind per `GroundingError` variant, plus
/// `bad_request` for a request the server could not read.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ErrorKind {
    UnknownPrompt { plugin: String, prompt: String, suggestion: Option<String> },
    UnknownPlugin { name: String, known: Vec<String> },
    MissingConfig { plugin: String, what: String },
    Weights { plugin: String, path: String, reason: String },
    BadFrame { plugin: String, reason: String },
    Backend { plugin: String, reason: String },
    BadRequest { reason: String },
}

/// The JSON body of an error reply.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ErrorReply {
    pub schema: String,
    /// The request's id, or `null` when the request could not be read.
    pub request_id: Option<u64>,
    pub error: ErrorKind,
}

/// What a server answers on `<key>/describe`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Describe {
    pub schema: String,
    pub plugin: String,
    pub vocabulary: Vec<Affordance>,
    pub weights_hash: Option<String>,
    /// The replica's name in its pool.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replica: Option<String>,
}

impl From<&GroundingError> for ErrorKind {
    fn from(e: &GroundingError) -> Self {
        let own = |s: &String| s.clone();
        match e {
            GroundingError::UnknownPrompt { plugin, prompt, suggestion } => {
                ErrorKind::UnknownPrompt { plugin: own(plugin), prompt: own(prompt), suggestion: suggestion.clone() }
            }
            GroundingError::UnknownPlugin { name, known } => {
                ErrorKind::UnknownPlugin { name: own(name), known: known.clone() }
            }
            GroundingError::MissingConfig { plugin, what } => {
                ErrorKind::MissingConfig { plugin: own(plugin), what: own(what) }
            }
            GroundingError::Weights { plugin, path, reason } => {
                ErrorKind::Weights { plugin: own(plugin), path: path.display().to_string(), reason: own(reason) }
            }
            GroundingError::BadFrame { plugin, reason } => {
                ErrorKind::BadFrame { plugin: own(plugin), reason: own(reason) }
            }
            GroundingError::Backend { plugin, reason } => {
                ErrorKind::Backend { plugin: own(plugin), reason: own(reason) }
            }
        }
    }
}

impl ErrorKind {
    /// The same `GroundingError` variant on the client side; `bad_request` (the client sent
    /// something the server could not read) becomes a backend error of `client_plugin`.
    pub fn into_grounding_error(self, client_plugin: &str, key: &str) -> GroundingError {
        match self {
            ErrorKind::UnknownPrompt { plugin, prompt, suggestion } => {
                GroundingError::UnknownPrompt { plugin, prompt, suggestion }
            }
            ErrorKind::UnknownPlugin { name, known } => GroundingError::UnknownPlugin { name, known },
            ErrorKind::MissingConfig { plugin, what } => GroundingError::MissingConfig { plugin, what },
            ErrorKind::Weights { plugin, path, reason } => {
                GroundingError::Weights { plugin, path: path.into(), reason }
            }
            ErrorKind::BadFrame { plugin, reason } => GroundingError::BadFrame { plugin, reason },
            ErrorKind::Backend { plugin, reason } => GroundingError::Backend { plugin, reason },
            ErrorKind::BadRequest { reason } => GroundingError::Backend {
                plugin: client_plugin.to_owned(),
                reason: format!("grounding server on `{key}` could not read the request: {reason}"),
            },
        }
    }
}

/// `magic`, u32 LE header length, header, blocks.
fn framed(magic: &[u8; 4], header: &[u8], blocks: &[&[u8]]) -> Vec<u8> {
    let body: usize = blocks.iter().map(|b| b.len()).sum();
    let mut out = Vec::with_capacity(8 + header.len() + body);
    out.extend_from_slice(magic);
    out.extend_from_slice(&(header.len() as u32).to_le_bytes());
    out.extend_from_slice(header);
    for b in blocks {
        out.extend_from_slice(b);
    }
    out
}

/// Split a framed message into its header bytes and the rest.
fn unframe<'a>(what: &'static str, magic: &[u8; 4], bytes: &'a [u8]) -> Result<(&'a [u8], &'a [u8]), WireError> {
    let bad = malformed(what);
    if bytes.len() < 8 || &bytes[..4] != magic {
        return Err(bad(format!("does not start with the `{}` magic", String::from_utf8_lossy(magic))));
    }
    let header_len = u32::from_le_bytes([bytes[4], bytes[5], bytes[6], bytes[7]]) as usize;
    let body = &bytes[8..];
    if header_len > MAX_HEADER_BYTES {
        return Err(bad(format!("header length {header_len} above the {MAX_HEADER_BYTES} accepted")));
    }
    if header_len > body.len() {
        return Err(bad(format!("header length {header_len} exceeds the message ({} bytes)", bytes.len())));
    }
    Ok(body.split_at(header_len))
}

fn check_schema(what: &'static str, got: &str, expected: &str) -> Result<(), WireError> {
    if got != expected {
        return Err(malformed(what)(format!("schema `{got}`, expected `{expected}`")));
    }
    Ok(())
}

fn png(
    what: &'static str,
    encode: impl FnOnce(&mut std::io::Cursor<Vec<u8>>) -> image::ImageResult<()>,
) -> Result<Vec<u8>, WireError> {
    let mut cursor = std::io::Cursor::new(Vec::new());
    encode(&mut cursor).map_err(|e| malformed(what)(format!("PNG encoding failed: {e}")))?;
    Ok(cursor.into_inner())
}

/// Encode a request: the colour image as PNG, the depth image (if any) as 16-bit PNG in
/// millimetres, the intrinsics (if any) in the header.
pub fn encode_request(request_id: u64, frame: &Frame, prompts: &[Affordance]) -> Result<Vec<u8>, WireError> {
    let what = "grounding request";
    // Fast deflate: a few times quicker to make than the default, a little larger, the same
    // pixels; the planner encodes one a query.
    let rgb = png(what, |c| {
        use image::ImageEncoder;
        image::codecs::png::PngEncoder::new_with_quality(
            c,
            image::codecs::png::CompressionType::Fast,
            image::codecs::png::FilterType::Sub,
        )
        .write_image(frame.rgb.as_raw(), frame.rgb.width(), frame.rgb.height(), image::ExtendedColorType::Rgb8)
    })?;
    let depth = match &frame.depth {
        Some(d) => d.to_png_mm().map_err(|e| malformed(what)(format!("depth image: {e}")))?,
        None => Vec::new(),
    };
    let header = RequestHeader {
        schema: REQUEST_SCHEMA.into(),
        request_id,
        frame_id: frame.id,
        prompts: prompts.to_vec(),
        rgb_png_len: rgb.len() as u64,
        depth_png_len: depth.len() as u64,
        intrinsics: frame.intrinsics,
    };
    let json = serde_json::to_vec(&header).map_err(|e| malformed(what)(e.to_string()))?;
    Ok(framed(REQUEST_MAGIC, &json, &[&rgb, &depth]))
}

/// Decode a request into the frame and prompts it carries.
pub fn decode_request(bytes: &[u8]) -> Result<GroundRequest, WireError> {
    let what = "grounding request";
    let bad = malformed(what);
    let (head, body) = unframe(what, REQUEST_MAGIC, bytes)?;
    let header: RequestHeader = serde_json::from_slice(head).map_err(|e| bad(format!("bad header: {e}")))?;
    check_schema(what, &header.schema, REQUEST_SCHEMA)?;
    if header.prompts.is_empty() || header.prompts.len() > MAX_PROMPTS {
        return Err(bad(format!("needs 1 to {MAX_PROMPTS} prompts, got {}", header.prompts.len())));
    }
    let declared = header.rgb_png_len.checked_add(header.depth_png_len);
    if declared != Some(body.len() as u64) {
        return Err(bad(format!(
            "header declares {} + {} bytes of images, the message holds {}",
            header.rgb_png_len,
            header.depth_png_len,
            body.len()
        )));
    }
    let (rgb_bytes, depth_bytes) = body.split_at(header.rgb_png_len as usize);
    let rgb = agdo_core::readers::decode_rgb(rgb_bytes).map_err(|e| bad(format!("colour image: {e}")))?;
    let (w, h) = rgb.dimensions();
    if w as usize > MAX_SIDE || h as usize > MAX_SIDE {
        return Err(bad(format!("colour image {w}x{h} exceeds {MAX_SIDE} pixels a side")));
    }
    let depth: Option<DepthImage> = if depth_bytes.is_empty() {
        None
    } else {
        let d = agdo_core::inputs::decode_depth_mm(depth_bytes).map_err(|e| bad(format!("depth image: {e}")))?;
        if (d.width, d.height) != (w, h) {
            return Err(bad(format!("depth is {}x{} but colour is {w}x{h}", d.width, d.height)));
        }
        Some(d)
    };
    if let Some(i) = &header.intrinsics {
        let text = serde_json::to_string(i).map_err(|e| bad(e.to_string()))?;
        agdo_core::inputs::parse_intrinsics(&text).map_err(&bad)?;
        if (i.width, i.height) != (w, h) {
            return Err(bad(format!("intrinsics are for {}x{} but the image is {w}x{h}", i.width, i.height)));
        }
    }
    let frame = Frame { id: header.frame_id, rgb, depth, intrinsics: header.intrinsics };
    Ok(GroundRequest { request_id: header.request_id, frame, prompts: header.prompts })
}

/// Encode a reply: per grounding, the confidence (f32 LE) then the heatmap rows (f32 LE).
pub fn encode_reply(
    request_id: u64,
    frame_id: u64,
    plugin: &str,
    groundings: &[Grounding],
) -> Result<Vec<u8>, WireError> {
    encode_reply_served(request_id, frame_id, plugin, groundings, None)
}

/// [`encode_reply`], saying which replica answered and in what batch.
pub fn encode_reply_served(
    request_id: u64,
    frame_id: u64,
    plugin: &str,
    groundings: &[Grounding],
    served_by: Option<&ServedBy>,
) -> Result<Vec<u8>, WireError> {
    let header = ReplyHeader {
        served_by: served_by.cloned(),
        schema: REPLY_SCHEMA.into(),
        request_id,
        frame_id,
        plugin: plugin.to_owned(),
        groundings: groundings
            .iter()
            .map(|g| ReplyEntry { prompt: g.prompt.clone(), width: g.heatmap.width(), height: g.heatmap.height() })
            .collect(),
    };
    let json = serde_json::to_vec(&header).map_err(|e| malformed("grounding reply")(e.to_string()))?;
    let values: usize = groundings.iter().map(|g| 1 + g.heatmap.data().len()).sum();
    let mut block = Vec::with_capacity(values * 4);
    for g in groundings {
        block.extend_from_slice(&g.confidence.to_le_bytes());
        for v in g.heatmap.data() {
            block.extend_from_slice(&v.to_le_bytes());
        }
    }
    Ok(framed(REPLY_MAGIC, &json, &[&block]))
}

/// Decode a reply, checking every size, every value and every confidence.
pub fn decode_reply(bytes: &[u8]) -> Result<GroundReply, WireError> {
    let what = "grounding reply";
    let bad = malformed(what);
    let (head, mut body) = unframe(what, REPLY_MAGIC, bytes)?;
    let header: ReplyHeader = serde_json::from_slice(head).map_err(|e| bad(format!("bad header: {e}")))?;
    check_schema(what, &header.schema, REPLY_SCHEMA)?;
    if header.groundings.len() > MAX_PROMPTS {
        return Err(bad(format!(
            "{} groundings, more than the {MAX_PROMPTS} a request may ask",
            header.groundings.len()
        )));
    }
    let mut groundings = Vec::with_capacity(header.groundings.len().min(MAX_PROMPTS));
    for (i, entry) in header.groundings.into_iter().enumerate() {
        let (w, h) = (entry.width, entry.height);
        if w == 0 || h == 0 || w > MAX_SIDE || h > MAX_SIDE {
            return Err(bad(format!(
                "grounding {i} (`{}`): heatmap size {w}x{h} outside 1..={MAX_SIDE}",
                entry.prompt
            )));
        }
        let need = (1 + w * h) * 4;
        if body.len() < need {
            return Err(bad(format!(
                "grounding {i} (`{}`): {w}x{h} needs {need} bytes, {} left",
                entry.prompt,
                body.len()
            )));
        }
        let (chunk, rest) = body.split_at(need);
        body = rest;
        let mut values = chunk.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]));
        let confidence = values.next().unwrap_or(f32::NAN);
        if !(0.0..=1.0).contains(&confidence) {
            return Err(bad(format!("grounding {i} (`{}`): confidence {confidence} outside [0, 1]", entry.prompt)));
        }
        let heatmap = Heatmap::new(w, h, values.collect())
            .map_err(|e| bad(format!("grounding {i} (`{}`): {e}", entry.prompt)))?;
        groundings.push(Grounding { prompt: entry.prompt, heatmap, confidence });
    }
    if !body.is_empty() {
        return Err(bad(format!("{} bytes left after the last heatmap", body.len())));
    }
    if let Some(served) = &header.served_by
        && (served.batch == 0 || !served.forward_ms.is_finite() || served.forward_ms < 0.0)
    {
        return Err(bad(format!(
            "served by `{}` in a batch of {} in {} ms",
            served.replica, served.batch, served.forward_ms
        )));
    }
    Ok(GroundReply {
        request_id: header.request_id,
        frame_id: header.frame_id,
        plugin: header.plugin,
        groundings,
        served_by: header.served_by,
    })
}

/// Encode an error reply.
pub fn encode_error(request_id: Option<u64>, error: ErrorKind) -> Result<Vec<u8>, WireError> {
    let reply = ErrorReply { schema: ERROR_SCHEMA.into(), request_id, error };
    serde_json::to_vec(&reply).map_err(|e| malformed("grounding error reply")(e.to_string()))
}

/// Decode an error reply.
pub fn decode_error(bytes: &[u8]) -> Result<ErrorReply, WireError> {
    let what = "grounding error reply";
    let reply: ErrorReply = serde_json::from_slice(bytes).map_err(|e| malformed(what)(e.to_string()))?;
    check_schema(what, &reply.schema, ERROR_SCHEMA)?;
    Ok(reply)
}

/// Encode a describe answer.
pub fn encode_describe(
    plugin: &str,
    vocabulary: &[Affordance],
    weights_hash: Option<String>,
) -> Result<Vec<u8>, WireError> {
    encode_describe_replica(plugin, vocabulary, weights_hash, None)
}

/// [`encode_describe`] of one replica of a pool.
pub fn encode_describe_replica(
    plugin: &str,
    vocabulary: &[Affordance],
    weights_hash: Option<String>,
    replica: Option<&str>,
) -> Result<Vec<u8>, WireError> {
    let d = Describe {
        replica: replica.map(str::to_owned),
        schema: DESCRIBE_SCHEMA.into(),
        plugin: plugin.into(),
        vocabulary: vocabulary.to_vec(),
        weights_hash,
    };
    serde_json::to_vec(&d).map_err(|e| malformed("describe answer")(e.to_string()))
}

/// Decode a describe answer.
pub fn decode_describe(bytes: &[u8]) -> Result<Describe, WireError> {
    let what = "describe answer";
    let d: Describe = serde_json::from_slice(bytes).map_err(|e| malformed(what)(e.to_string()))?;
    check_schema(what, &d.schema, DESCRIBE_SCHEMA)?;
    if d.vocabulary.is_empty() || d.vocabulary.len() > MAX_VOCABULARY {
        return Err(malformed(what)(format!(
            "vocabulary of {} prompts, expected 1 to {MAX_VOCABULARY}",
            d.vocabulary.len()
        )));
    }
    Ok(d)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn frame(with_depth: bool) -> Frame {
        let rgb = image::RgbImage::from_fn(5, 4, |x, y| image::Rgb([x as u8 * 40, y as u8 * 60, 9]));
        let mm: Vec<u16> = (0..20).map(|i| if i == 3 { 0 } else { 400 + i * 37 }).collect();
        let depth = with_depth.then(|| DepthImage::from_millimetres(5, 4, &mm).unwrap());
        let intrinsics = with_depth.then_some(Intrinsics { width: 5, height: 4, fx: 6.0, fy: 6.5, ppx: 2.5, ppy: 2.0 });
        Frame { id: 11, rgb, depth, intrinsics }
    }

    fn prompts() -> Vec<Affordance> {
        vec![Affordance::new("grasp_sleeve").unwrap(), Affordance::new("put_center").unwrap()]
    }

    #[test]
    fn request_round_trips_with_and_without_depth() {
        for with_depth in [true, false] {
            let f = frame(with_depth);
            let bytes = encode_request(3, &f, &prompts()).unwrap();
            assert_eq!(&bytes[..4], REQUEST_MAGIC);
            let back = decode_request(&bytes).unwrap();
            assert_eq!((back.request_id, back.frame.id), (3, 11));
            assert_eq!(back.prompts, prompts());
            assert_eq!(back.frame.rgb, f.rgb);
            assert_eq!(back.frame.depth, f.depth);
            assert_eq!(back.frame.intrinsics, f.intrinsics);
        }
    }

    #[test]
    fn reply_round_trips_bit_for_bit() {
        let odd = [f32::MIN_POSITIVE, 1.0 / 3.0, 0.1, 1e-38, 0.999_999_94, 0.0];
        let heatmap = Heatmap::from_fn(3, 2, |x, y| odd[y * 3 + x]);
        let groundings: Vec<Grounding> = prompts()
            .into_iter()
            .zip([0.1f32, 1.0 / 3.0])
            .map(|(prompt, confidence)| Grounding { prompt, heatmap: heatmap.clone(), confidence })
            .collect();
        let bytes = encode_reply(8, 11, "scripted", &groundings).unwrap();
        let back = decode_reply(&bytes).unwrap();
        assert_eq!((back.request_id, back.frame_id, back.plugin.as_str()), (8, 11, "scripted"));
        for (b, g) in back.groundings.iter().zip(&groundings) {
            assert_eq!(b.confidence.to_bits(), g.confidence.to_bits());
            let bits = |h: &Heatmap| h.data().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&b.heatmap), bits(&g.heatmap));
        }
    }

    #[test]
    fn damaged_messages_are_refused_with_a_reason() {
        let request = encode_request(1, &frame(true), &prompts()).unwrap();
        let err = decode_request(&request[..request.len() - 1]).unwrap_err();
        assert!(err.to_string().contains("declares"), "{err}");
        let mut huge = request.clone();
        huge[4..8].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(decode_request(&huge).unwrap_err().to_string().contains("header length"));
        assert!(decode_request(b"GRD").is_err());
        let empty = encode_request(1, &frame(false), &[]).unwrap();
        assert!(decode_request(&empty).unwrap_err().to_string().contains("prompts"));

        let g = Grounding { prompt: prompts()[0].clone(), heatmap: Heatmap::zeros(2, 2), confidence: 0.5 };
        let reply = encode_reply(1, 1, "scripted", &[g]).unwrap();
        assert!(decode_reply(&reply[..reply.len() - 4]).unwrap_err().to_string().contains("needs 20 bytes"));
        let mut extra = reply.clone();
        extra.extend_from_slice(&[0; 4]);
        assert!(decode_reply(&extra).unwrap_err().to_string().contains("left after"));
        let mut nan = reply.clone();
        let at = nan.len() - 4;
        nan[at..].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(decode_reply(&nan).unwrap_err().to_string().contains("non-finite"));
        let mut conf = reply.clone();
        let at = conf.len() - 20;
        conf[at..at + 4].copy_from_slice(&1.5f32.to_le_bytes());
        assert!(decode_reply(&conf).unwrap_err().to_string().contains("confidence 1.5"));
        assert!(decode_reply(&request).unwrap_err().to_string().contains("`GRDR` magic"));
    }

    #[test]
    fn errors_keep_their_variant_across_the_wire() {
        let sent = GroundingError::UnknownPrompt {
            plugin: "os-agdo".into(),
            prompt: "grasp_sleve".into(),
            suggestion: Some("grasp_sleeve".into()),
        };
        let bytes = encode_error(Some(4), ErrorKind::from(&sent)).unwrap();
        let reply = decode_error(&bytes).unwrap();
        assert_eq!(reply.request_id, Some(4));
        let back = reply.error.into_grounding_error("remote", "k");
        assert_eq!(back.to_string(), sent.to_string());
        assert!(matches!(back, GroundingError::UnknownPrompt { .. }));
        let weights =
            GroundingError::Weights { plugin: "ooal".into(), path: "/w.safetensors".into(), reason: "gone".into() };
        let back = ErrorKind::from(&weights).into_grounding_error("remote", "k");
        assert_eq!(back.to_string(), weights.to_string());
        let bad = ErrorKind::BadRequest { reason: "no magic".into() }.into_grounding_error("remote", "lab/gpu");
        assert!(
            matches!(&bad, GroundingError::Backend { plugin, reason } if plugin == "remote" && reason.contains("lab/gpu"))
        );
        assert!(
            decode_error(
                br#"{"schema":"agdo.grounding.error/2","request_id":null,"error":{"kind":"bad_request","reason":""}}"#
            )
            .is_err()
        );
    }
}
