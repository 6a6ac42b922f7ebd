//! The low-level checks every reader of outside input uses: text and `.npy` lengths against
//! their limits, and image decoding (depth images and intrinsics are read in
//! [`crate::frame`]). Each returns a reason instead of panicking, and every length it reads is
//! checked against a limit before anything is allocated. The readers themselves, one per kind
//! of input, are listed in [`crate::inputs`], which also holds the fuzz entry points; this
//! module depends on nothing above it.

/// Largest text file read as YAML or JSON (strategies, calibrations, problems, scripts,
/// annotations, intrinsics): 4 MiB, a thousand times the largest the project writes.
pub const MAX_TEXT_BYTES: usize = 4 << 20;
/// Largest image side decoded (pixels); a D435i colour stream is at most 1920 x 1080.
pub const MAX_IMAGE_SIDE: u32 = 8192;
/// Largest allocation an image decoder may make (bytes).
pub const MAX_IMAGE_ALLOC: u64 = 256 << 20;
/// Largest `.npy` file read (heatmaps, one-shot heatmap stacks).
pub const MAX_NPY_BYTES: usize = 512 << 20;
/// Largest `.npy` header read (NumPy writes about 128 bytes).
pub const MAX_NPY_HEADER: usize = 4096;

/// Refuse a text longer than [`MAX_TEXT_BYTES`], naming what it is.
pub fn check_text_len(what: &str, len: usize) -> Result<(), String> {
    if len > MAX_TEXT_BYTES {
        return Err(format!("{what} is {len} bytes, more than the {MAX_TEXT_BYTES} accepted"));
    }
    Ok(())
}

/// Decode any image the `image` crate reads, within [`MAX_IMAGE_SIDE`] and [`MAX_IMAGE_ALLOC`].
pub fn decode_image(bytes: &[u8]) -> Result<image::DynamicImage, String> {
    let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| format!("not a readable image: {e}"))?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    limits.max_alloc = Some(MAX_IMAGE_ALLOC);
    reader.limits(limits);
    let img = reader.decode().map_err(|e| format!("not a readable image: {e}"))?;
    if img.width() == 0 || img.height() == 0 {
        return Err("image is empty".into());
    }
    Ok(img)
}

/// Decode a colour image (PNG or JPEG) to 8-bit RGB.
pub fn decode_rgb(bytes: &[u8]) -> Result<image::RgbImage, String> {
    Ok(decode_image(bytes)?.to_rgb8())
}

/// Decode a grey mask (8-bit, or converted to it) such as a ground-truth PNG.
pub fn decode_grey(bytes: &[u8]) -> Result<image::GrayImage, String> {
    Ok(decode_image(bytes)?.to_luma8())
}

/// Open an `.npy` array after checking that the elements its header announces fit in the
/// bytes actually there (so the reader never allocates more than the file holds).
pub fn open_npy(bytes: &[u8]) -> Result<npyz::NpyFile<&[u8]>, String> {
    if bytes.len() > MAX_NPY_BYTES {
        return Err(format!("{} bytes, more than the {MAX_NPY_BYTES} accepted", bytes.len()));
    }
    // The header length field is read before anything else; the reader allocates that much.
    let (length_at, width) = match bytes.get(6) {
        Some(1) => (8, 2),
        Some(2 | 3) => (8, 4),
        _ => return Err("not an .npy array (magic or version)".into()),
    };
    let field = bytes.get(length_at..length_at + width).ok_or("truncated .npy header")?;
    let header_len = field.iter().rev().fold(0usize, |n, &b| (n << 8) | usize::from(b));
    if length_at + width + header_len > bytes.len() {
        return Err(format!("the header announces {header_len} bytes, the file has {}", bytes.len()));
    }
    // A plain array's header is one flat dict with one shape tuple. Anything nested is refused
    // before the header parser, whose backtracking grows exponentially with nesting.
    let header = &bytes[length_at + width..length_at + width + header_len];
    let count = |c: u8| header.iter().filter(|&&b| b == c).count();
    if header_len > MAX_NPY_HEADER || count(b'{') != 1 || count(b'}') != 1 || count(b'(') > 1 || count(b'[') > 0 {
        return Err("the header is not the flat dict of a plain array".into());
    }
    // The shape's product is checked here too: the reader multiplies it unchecked.
    if let Some(dims) = header_shape(header) {
        let dims = dims.ok_or("the header's shape is not a tuple of whole numbers")?;
        let fits = dims.iter().try_fold(1u64, |n, &d| n.checked_mul(d)).is_some_and(|n| n <= bytes.len() as u64);
        if !fits {
            return Err(format!("shape {dims:?} needs more data than the {} bytes of the file", bytes.len()));
        }
    }
    let npy = npyz::NpyFile::new(bytes).map_err(|e| e.to_string())?;
    let elements = npy.shape().iter().try_fold(1u64, |n, &d| n.checked_mul(d));
    let item = match npy.dtype() {
        npyz::DType::Plain(t) => t.num_bytes().unwrap_or(1) as u64,
        _ => 1,
    };
    match elements.and_then(|n| n.checked_mul(item)) {
        Some(need) if need <= bytes.len() as u64 => Ok(npy),
        _ => Err(format!("shape {:?} needs more data than the {} bytes of the file", npy.shape(), bytes.len())),
    }
}

/// The `shape` tuple of an `.npy` header: `None` without one, `Some(None)` when a dimension
/// is not a whole number that fits 64 bits.
fn header_shape(header: &[u8]) -> Option<Option<Vec<u64>>> {
    let text = std::str::from_utf8(header).ok()?;
    let at = text.find("shape")?;
    let open = at + text[at..].find('(')?;
    let close = open + text[open..].find(')')?;
    let dims = text[open + 1..close]
        .split(',')
        .map(str::trim)
        .filter(|d| !d.is_empty())
        .map(|d| d.parse::<u64>().ok())
        .collect::<Option<Vec<u64>>>();
    Some(dims)
}
