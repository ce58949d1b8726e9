//! Image decoding and preprocessing: bytes or a file in, a CHW / NCHW `f32` tensor out.
//!
//! # Pipeline
//!
//! 1. **Format detection from content** ([`detect_format`]): the first bytes decide the format;
//!    the file name and extension are never consulted. PNG, JPEG, BMP and PNM (PBM/PGM/PPM/PAM)
//!    decoders are compiled in. A recognised format whose decoder is not compiled in (TIFF,
//!    WebP, GIF, HDR, OpenEXR, AVIF, HEIF, JPEG XL, JPEG 2000, QOI, DDS, ICO, farbfeld, PSD)
//!    gives [`ImageError::UnsupportedImageFormat`] with `detected: Some(name)`; anything
//!    unrecognised (empty file, text, a bare JPEG SOI `FF D8` without a third marker byte)
//!    gives `detected: None`.
//! 2. **Header check before any pixel is decoded** ([`decode_image`]): the decoder reads only
//!    the header; a width or height of 0 is [`ImageError::EmptyImage`]; a width or height above
//!    [`ImageLimits`], or a decoded size (decoder buffer plus our RGB8 copy) above
//!    [`ImageLimits::max_alloc_bytes`], is [`ImageError::ImageTooLarge`]. An 83-byte PNG that
//!    claims 60000 x 60000 or a zlib bomb is refused without allocating its pixels. The same
//!    limits are also handed to the decoder for the decode itself.
//! 3. **Colour policy**, applied to whatever the decoder produced, to get 8-bit RGB:
//!    * grey (`Gray8`, `Gray16`, `GrayA8`, `GrayA16`) is replicated to R = G = B;
//!    * 16-bit samples are scaled to 8 bit as `round(v / 257)` (computed exactly as
//!      `(v + 128) / 257` in integers; 65535 → 255, 32896 → 128, 128 → 0, 129 → 1);
//!    * alpha is **dropped, with no compositing**: the stored colour of a pixel is used as-is
//!      whatever its alpha (a fully transparent red pixel stays red). This is what PIL's
//!      `Image.convert("RGB")` and torchvision's `ImageReadMode.RGB` do, i.e. what the
//!      training pipelines saw;
//!    * palette and sub-byte PNGs are expanded by the decoder to 8-bit (PNG `tRNS` becomes
//!      alpha, then dropped as above); CMYK / YCbCr JPEG are converted to RGB by the decoder;
//!    * float images (only reachable if an HDR/EXR decoder is ever compiled in, or through
//!      [`DecodedImage::from_rgb_f32`]) must be finite — any NaN or ±Inf sample is
//!      [`ImageError::NonFiniteInput`], never silently "white" — and map to
//!      `round(clamp(v, 0, 1) * 255)`;
//!    * no colour management (ICC profiles, PNG `gAMA`/`cHRM`/`sRGB` are ignored) and no EXIF
//!      orientation is applied: pixels are used as stored, like PIL's `Image.open` without
//!      `exif_transpose`.
//! 4. **Crop, resize, normalise** ([`preprocess`]): centre square crop, separable triangle
//!    (bilinear) resize in `f32`, antialiased when downscaling, then [`Normalization`]. The
//!    filter is specified exactly in [`resize`]: it equals PyTorch
//!    `F.interpolate(x, size, mode="bilinear", align_corners=False, antialias=True)` and PIL
//!    `Image.resize(size, Image.BILINEAR)` on float images; when upscaling (or at identity size)
//!    it is plain bilinear with `align_corners=False`, identical to `antialias=False`.
//!
//! # Strictness and limits, precisely
//!
//! * A PNG must contain a complete `IEND` chunk and a JPEG an `EOI` marker; a file cut
//!   anywhere is [`ImageError::Decode`] (the decoders alone accept some cut files: `zune-jpeg`
//!   fills a cut scan with grey). Bytes after `IEND` / `EOI` are ignored. An ASCII PNM
//!   (`P1`..`P3`) cut right after a digit of its last sample cannot be told from a complete
//!   file and is accepted.
//! * [`ImageLimits`] bounds the header dimensions and the decoded output (decoder buffer plus
//!   RGB8 copy), checked before decoding; [`read_image`] also refuses files larger than
//!   `max_alloc_bytes`. Allocations internal to a decoder (JPEG component planes, PNG row
//!   buffers) are bounded by the `image` crate's non-strict `max_alloc` only.
//! * The preprocessing cost is linear in the crop area: about 60 ms for 4000 x 3000 → 224 x 224
//!   on one core of the development machine (scalar, no SIMD).
//!
//! Very small and very thin images are accepted: 1 x 1 and 1 x 4096 crop to 1 x 1 and are then
//! resized (a constant image).
//!
//! Nothing here panics on malformed input and nothing uses `catch_unwind`; every failure is an
//! [`ImageError`].
//!
//! The decoders (`decode_image`, `read_image`, `load_batch`) need the default cargo feature
//! `image`; without it, detection, [`DecodedImage::from_rgb_f32`] and [`preprocess`] remain
//! (for callers that decode pixels themselves).

use std::fmt;
#[cfg(feature = "image")]
use std::path::Path;

#[cfg(feature = "image")]
mod decode;
mod detect;
pub mod resize;
#[cfg(feature = "image")]
mod structure;

#[cfg(feature = "image")]
pub use decode::{decode_image, read_image};
pub use detect::{detect_format, DetectedFormat};

/// Float to 8-bit: NaN/Inf is an error; otherwise `round(clamp(v, 0, 1) * 255)`.
fn f32_to_u8(src: &[f32]) -> Result<Vec<u8>, ImageError> {
    if src.iter().any(|v| !v.is_finite()) {
        return Err(ImageError::NonFiniteInput);
    }
    Ok(src.iter().map(|&v| (v.clamp(0.0, 1.0) * 255.0).round() as u8).collect())
}

/// How pixels become model input values.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Normalization {
    /// `x/255`, then `(x - mean) / std` per channel (timm/torchvision ImageNet: mean
    /// (0.485, 0.456, 0.406), std (0.229, 0.224, 0.225)).
    MeanStd {
        /// Per-channel mean (R, G, B) subtracted after scaling to [0, 1].
        mean: [f32; 3],
        /// Per-channel standard deviation (R, G, B) divided by after subtracting the mean.
        std: [f32; 3],
    },
    /// Keras mobilenet `preprocess_input`: `x/127.5 - 1`, range [-1, 1].
    SymmetricUnit,
    /// `x/255` in [0, 1] (MobileViT, MoViNet).
    ZeroOne,
}

impl Normalization {
    /// timm / torchvision ImageNet statistics.
    pub const IMAGENET: Normalization =
        Normalization::MeanStd { mean: [0.485, 0.456, 0.406], std: [0.229, 0.224, 0.225] };

    /// Parses a name as stored in model metadata: `"imagenet"`, `"keras"` (also
    /// `"symmetric_unit"`, `"tf"`), `"zero_one"` (also `"unit"`). ASCII case-insensitive.
    pub fn from_name(s: &str) -> Option<Normalization> {
        let s = s.trim().to_ascii_lowercase();
        match s.as_str() {
            "imagenet" => Some(Normalization::IMAGENET),
            "keras" | "symmetric_unit" | "tf" => Some(Normalization::SymmetricUnit),
            "zero_one" | "unit" => Some(Normalization::ZeroOne),
            _ => None,
        }
    }

    /// Canonical name: `"imagenet"` for [`Normalization::IMAGENET`], `"mean_std"` for any other
    /// mean/std, `"keras"`, `"zero_one"`. `from_name(n.name())` round-trips except for custom
    /// mean/std.
    pub fn name(&self) -> &'static str {
        match self {
            Normalization::MeanStd { .. } if *self == Normalization::IMAGENET => "imagenet",
            Normalization::MeanStd { .. } => "mean_std",
            Normalization::SymmetricUnit => "keras",
            Normalization::ZeroOne => "zero_one",
        }
    }

    /// Per-channel affine map `v * scale[c] + offset[c]` from an 8-bit-range value `v` in
    /// [0, 255] to the model input value. Fails on a zero or non-finite std / mean.
    pub fn affine(&self) -> Result<([f32; 3], [f32; 3]), ImageError> {
        match *self {
            Normalization::MeanStd { mean, std } => {
                let mut scale = [0.0f32; 3];
                let mut offset = [0.0f32; 3];
                for c in 0..3 {
                    if !mean[c].is_finite() || !std[c].is_finite() || std[c] == 0.0 {
                        return Err(ImageError::InvalidSize {
                            reason: format!(
                                "normalization channel {c}: mean {} / std {} must be finite \
                                 with std != 0",
                                mean[c], std[c]
                            ),
                        });
                    }
                    scale[c] = 1.0 / (255.0 * std[c]);
                    offset[c] = -mean[c] / std[c];
                }
                Ok((scale, offset))
            }
            Normalization::SymmetricUnit => Ok(([1.0 / 127.5; 3], [-1.0; 3])),
            Normalization::ZeroOne => Ok(([1.0 / 255.0; 3], [0.0; 3])),
        }
    }

    /// Maps one resized value `v` (8-bit range, channel `c` in 0..3) exactly as [`preprocess`]
    /// does: `MeanStd`: `(v/255 - mean) / std`; `SymmetricUnit`: `v/127.5 - 1`; `ZeroOne`:
    /// `v/255`. Computed in `f32` in that order.
    pub fn apply(&self, v: f32, c: usize) -> f32 {
        match *self {
            Normalization::MeanStd { mean, std } => {
                let c = c.min(2);
                (v / 255.0 - mean[c]) / std[c]
            }
            Normalization::SymmetricUnit => v / 127.5 - 1.0,
            Normalization::ZeroOne => v / 255.0,
        }
    }
}

/// Decoder limits (device limits): max width, max height, max decoded bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ImageLimits {
    /// Largest accepted width in pixels (checked against the header, before decoding).
    pub max_width: u32,
    /// Largest accepted height in pixels (checked against the header, before decoding).
    pub max_height: u32,
    /// Largest accepted decoded size in bytes: the decoder's output buffer
    /// (`width * height * bytes_per_pixel` of the native colour type) plus, when that is not
    /// already RGB8, our `width * height * 3` RGB8 copy. Checked before decoding and also
    /// handed to the decoder.
    pub max_alloc_bytes: u64,
}

impl ImageLimits {
    /// 8192 x 8192, 256 MiB.
    pub const DEFAULT: ImageLimits =
        ImageLimits { max_width: 8192, max_height: 8192, max_alloc_bytes: 256 * 1024 * 1024 };
}

impl Default for ImageLimits {
    fn default() -> Self {
        ImageLimits::DEFAULT
    }
}

/// An image format whose decoder is compiled in.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ImageFormatName {
    /// Portable Network Graphics.
    Png,
    /// JPEG / JFIF / EXIF.
    Jpeg,
    /// Windows bitmap.
    Bmp,
    /// Netpbm PBM / PGM / PPM / PAM (`P1`..`P7`).
    Pnm,
}

impl ImageFormatName {
    /// Upper-case name used in messages: `"PNG"`, `"JPEG"`, `"BMP"`, `"PNM"`.
    pub fn name(&self) -> &'static str {
        match self {
            ImageFormatName::Png => "PNG",
            ImageFormatName::Jpeg => "JPEG",
            ImageFormatName::Bmp => "BMP",
            ImageFormatName::Pnm => "PNM",
        }
    }
}

impl fmt::Display for ImageFormatName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The pixel layout the decoder produced, before our conversion to RGB8.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum SourceColor {
    /// 8-bit grey.
    Gray8,
    /// 8-bit grey + alpha.
    GrayA8,
    /// 16-bit grey.
    Gray16,
    /// 16-bit grey + alpha.
    GrayA16,
    /// 8-bit RGB.
    Rgb8,
    /// 8-bit RGBA.
    Rgba8,
    /// 16-bit RGB.
    Rgb16,
    /// 16-bit RGBA.
    Rgba16,
    /// 32-bit float RGB.
    Rgb32F,
    /// 32-bit float RGBA.
    Rgba32F,
    /// A layout added to the `image` crate after this code was written, converted with
    /// `image`'s own `to_rgb8`.
    Other,
}

impl SourceColor {
    /// Short name: `"Gray8"`, `"GrayA16"`, `"RGB8"`, `"RGBA32F"`, ...
    pub fn name(&self) -> &'static str {
        match self {
            SourceColor::Gray8 => "Gray8",
            SourceColor::GrayA8 => "GrayA8",
            SourceColor::Gray16 => "Gray16",
            SourceColor::GrayA16 => "GrayA16",
            SourceColor::Rgb8 => "RGB8",
            SourceColor::Rgba8 => "RGBA8",
            SourceColor::Rgb16 => "RGB16",
            SourceColor::Rgba16 => "RGBA16",
            SourceColor::Rgb32F => "RGB32F",
            SourceColor::Rgba32F => "RGBA32F",
            SourceColor::Other => "other",
        }
    }

    /// Whether the source had an alpha channel (dropped by our colour policy).
    pub fn has_alpha(&self) -> bool {
        matches!(
            self,
            SourceColor::GrayA8
                | SourceColor::GrayA16
                | SourceColor::Rgba8
                | SourceColor::Rgba16
                | SourceColor::Rgba32F
        )
    }
}

impl fmt::Display for SourceColor {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A decoded 8-bit RGB image plus what it was.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DecodedImage {
    /// Width in pixels (> 0).
    pub width: u32,
    /// Height in pixels (> 0).
    pub height: u32,
    /// The format detected from the content.
    pub format: ImageFormatName,
    /// The decoder's pixel layout before conversion to RGB8.
    pub source_color: SourceColor,
    /// Row-major RGB8, `3 * width * height` bytes, `rgb[3 * (y * width + x) + c]`.
    pub rgb: Vec<u8>,
}

impl DecodedImage {
    /// Wraps an RGB8 buffer produced elsewhere (e.g. a camera frame). `format` is recorded as
    /// given. Fails if a dimension is 0 or `rgb.len() != 3 * width * height`.
    pub fn from_rgb8(
        width: u32,
        height: u32,
        format: ImageFormatName,
        rgb: Vec<u8>,
    ) -> Result<DecodedImage, ImageError> {
        let img = DecodedImage { width, height, format, source_color: SourceColor::Rgb8, rgb };
        img.validate()?;
        Ok(img)
    }

    /// Converts a float RGB image (row-major, 3 values per pixel, nominal range [0, 1]) to RGB8
    /// with the float policy of this module: any NaN / ±Inf is [`ImageError::NonFiniteInput`];
    /// otherwise `round(clamp(v, 0, 1) * 255)`. Recorded with `source_color` `RGB32F`.
    pub fn from_rgb_f32(
        width: u32,
        height: u32,
        format: ImageFormatName,
        rgb: &[f32],
    ) -> Result<DecodedImage, ImageError> {
        check_dims_nonzero(width, height)?;
        let n = expected_rgb_len(width, height)?;
        if rgb.len() != n {
            return Err(ImageError::InvalidSize {
                reason: format!("float RGB buffer has {} values, {width}x{height}x3 needs {n}", rgb.len()),
            });
        }
        let out = f32_to_u8(rgb)?;
        Ok(DecodedImage { width, height, format, source_color: SourceColor::Rgb32F, rgb: out })
    }

    /// RGB of pixel (x, y), or `None` outside the image.
    pub fn pixel(&self, x: u32, y: u32) -> Option<[u8; 3]> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let i = 3 * (y as usize * self.width as usize + x as usize);
        let p = self.rgb.get(i..i + 3)?;
        Some([p[0], p[1], p[2]])
    }

    /// Checks the invariants `preprocess` relies on (the fields are public).
    pub fn validate(&self) -> Result<(), ImageError> {
        check_dims_nonzero(self.width, self.height)?;
        let n = expected_rgb_len(self.width, self.height)?;
        if self.rgb.len() != n {
            return Err(ImageError::InvalidSize {
                reason: format!(
                    "RGB8 buffer has {} bytes, {}x{}x3 needs {n}",
                    self.rgb.len(),
                    self.width,
                    self.height
                ),
            });
        }
        Ok(())
    }
}

fn check_dims_nonzero(width: u32, height: u32) -> Result<(), ImageError> {
    if width == 0 || height == 0 {
        return Err(ImageError::EmptyImage { width, height });
    }
    Ok(())
}

fn expected_rgb_len(width: u32, height: u32) -> Result<usize, ImageError> {
    (width as usize).checked_mul(height as usize).and_then(|p| p.checked_mul(3)).ok_or_else(|| {
        ImageError::ImageTooLarge {
            width: u64::from(width),
            height: u64::from(height),
            limit: "width * height * 3 overflows usize".to_string(),
        }
    })
}

/// Everything that can go wrong reading or preprocessing an image. `Display` is one line naming
/// the file, dimensions or format involved.
#[derive(Debug)]
#[non_exhaustive]
pub enum ImageError {
    /// The file could not be read.
    Io {
        /// The path as given.
        path: String,
        /// The OS error message.
        message: String,
    },
    /// The content is not a format we decode. `detected` names a recognised format whose
    /// decoder is not compiled in (`"TIFF"`, `"WebP"`, ...); `None` when nothing was recognised
    /// (empty, text, bare `FF D8`, unknown).
    UnsupportedImageFormat {
        /// Name of the recognised but unsupported format.
        detected: Option<String>,
    },
    /// The decoder rejected the data (truncated, bad CRC, invalid header field, unsupported
    /// feature of a supported format, ...).
    Decode {
        /// The detected format (`"PNG"`, `"JPEG"`, `"BMP"`, `"PNM"`).
        format: String,
        /// The decoder's message.
        message: String,
    },
    /// Width or height is 0.
    EmptyImage {
        /// Width from the header.
        width: u32,
        /// Height from the header.
        height: u32,
    },
    /// The header's dimensions or decoded size exceed [`ImageLimits`]. Width and height are 0
    /// when the decoder refused before reporting dimensions.
    ImageTooLarge {
        /// Width from the header.
        width: u64,
        /// Height from the header.
        height: u64,
        /// Which limit was exceeded, human readable.
        limit: String,
    },
    /// A float image contained NaN or ±Inf.
    NonFiniteInput,
    /// Bad arguments: output size 0, inconsistent buffer length, invalid normalization, ...
    InvalidSize {
        /// What was wrong.
        reason: String,
    },
    /// An error from one file of [`load_batch`], with its position and path.
    InFile {
        /// Index of the file in the `paths` slice.
        index: usize,
        /// The path as given.
        path: String,
        /// The underlying error.
        source: Box<ImageError>,
    },
}

impl ImageError {
    /// The underlying error, looking through [`ImageError::InFile`] wrappers.
    pub fn root(&self) -> &ImageError {
        match self {
            ImageError::InFile { source, .. } => source.root(),
            other => other,
        }
    }
}

impl fmt::Display for ImageError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ImageError::Io { path, message } => write!(f, "cannot read image `{path}`: {message}"),
            ImageError::UnsupportedImageFormat { detected: Some(name) } => {
                write!(f, "unsupported image format {name} (decoders compiled in: PNG, JPEG, BMP, PNM)")
            }
            ImageError::UnsupportedImageFormat { detected: None } => {
                write!(f, "unrecognised image format (not PNG, JPEG, BMP or PNM by its first bytes)")
            }
            ImageError::Decode { format, message } => {
                write!(f, "cannot decode {format} image: {}", one_line(message))
            }
            ImageError::EmptyImage { width, height } => {
                write!(f, "image is empty: {width}x{height} pixels")
            }
            ImageError::ImageTooLarge { width: 0, height: 0, limit } => {
                write!(f, "image too large: {}", one_line(limit))
            }
            ImageError::ImageTooLarge { width, height, limit } => {
                write!(f, "image too large: {width}x{height} exceeds {}", one_line(limit))
            }
            ImageError::NonFiniteInput => write!(f, "image contains NaN or infinite pixel values"),
            ImageError::InvalidSize { reason } => write!(f, "invalid size: {}", one_line(reason)),
            ImageError::InFile { index, path, source } => {
                write!(f, "image {index} `{path}`: {source}")
            }
        }
    }
}

impl std::error::Error for ImageError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            ImageError::InFile { source, .. } => Some(source.as_ref()),
            _ => None,
        }
    }
}

/// Collapses line breaks so `Display` stays on one line.
fn one_line(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// Centre square crop (side = `min(w, h)`, offset `((w - side) / 2, (h - side) / 2)` rounded
/// down), resize to `out_h x out_w` with the triangle filter of [`resize`] (bilinear,
/// `align_corners=False`, antialiased when downscaling, `f32` throughout), then normalise with
/// `norm` ([`Normalization::apply`]). Returns CHW `f32` of length `3 * out_h * out_w`
/// (channel order R, G, B).
pub fn preprocess(
    img: &DecodedImage,
    out_h: usize,
    out_w: usize,
    norm: Normalization,
) -> Result<Vec<f32>, ImageError> {
    let mut out = Vec::new();
    preprocess_into(img, out_h, out_w, norm, &mut out)?;
    Ok(out)
}

/// Like [`preprocess`] but appends the CHW values to `out` (used by [`load_batch`]).
/// On error `out` is left as it was.
pub fn preprocess_into(
    img: &DecodedImage,
    out_h: usize,
    out_w: usize,
    norm: Normalization,
    out: &mut Vec<f32>,
) -> Result<(), ImageError> {
    img.validate()?;
    check_out_size(out_h, out_w)?;
    norm.affine()?;
    let side = img.width.min(img.height) as usize;
    let x0 = (img.width as usize - side) / 2;
    let y0 = (img.height as usize - side) / 2;
    let planes = resize::resize_rgb8_crop_to_chw(
        &img.rgb,
        img.width as usize,
        resize::Crop { x0, y0, width: side, height: side },
        out_h,
        out_w,
    )?;
    let start = out.len();
    out.reserve(planes.len());
    let plane = out_h * out_w;
    for (i, v) in planes.into_iter().enumerate() {
        out.push(norm.apply(v, i / plane));
    }
    if out[start..].iter().any(|v| !v.is_finite()) {
        out.truncate(start);
        return Err(ImageError::NonFiniteInput);
    }
    Ok(())
}

fn check_out_size(out_h: usize, out_w: usize) -> Result<(), ImageError> {
    const MAX_SIDE: usize = 1 << 16;
    if out_h == 0 || out_w == 0 || out_h > MAX_SIDE || out_w > MAX_SIDE {
        return Err(ImageError::InvalidSize {
            reason: format!("output size {out_h}x{out_w}: each side must be in 1..={MAX_SIDE}"),
        });
    }
    Ok(())
}

#[cfg(feature = "image")]
/// Convenience: [`read_image`] + [`preprocess`] each path, concatenated into one NCHW batch of
/// length `paths.len() * 3 * out_h * out_w`, in the order given. The first failing file stops
/// the batch with [`ImageError::InFile`] naming its index and path. An empty `paths` is
/// [`ImageError::InvalidSize`].
pub fn load_batch(
    paths: &[&Path],
    out_h: usize,
    out_w: usize,
    norm: Normalization,
    limits: &ImageLimits,
) -> Result<Vec<f32>, ImageError> {
    if paths.is_empty() {
        return Err(ImageError::InvalidSize { reason: "load_batch needs at least one path".to_string() });
    }
    check_out_size(out_h, out_w)?;
    norm.affine()?;
    let per = 3 * out_h * out_w;
    let total = per.checked_mul(paths.len()).ok_or_else(|| ImageError::InvalidSize {
        reason: format!("batch of {} x 3x{out_h}x{out_w} overflows", paths.len()),
    })?;
    let mut out = Vec::with_capacity(total);
    for (index, path) in paths.iter().enumerate() {
        let wrap = |e: ImageError| ImageError::InFile {
            index,
            path: path.display().to_string(),
            source: Box::new(e),
        };
        let img = read_image(path, limits).map_err(wrap)?;
        preprocess_into(&img, out_h, out_w, norm, &mut out).map_err(wrap)?;
    }
    Ok(out)
}
