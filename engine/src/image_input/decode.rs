//! Decoding with header checks first, then conversion to RGB8 by the module's colour policy.

use std::io::{Cursor, Read};
use std::path::Path;

use image::{DynamicImage, ImageDecoder, ImageFormat, ImageReader, Limits};

use super::detect::{detect_format, DetectedFormat};
use super::f32_to_u8;
use super::{DecodedImage, ImageError, ImageFormatName, ImageLimits, SourceColor};

/// Decodes an image from memory. The format is detected from the content
/// ([`super::detect_format`]); the header is checked against `limits` (and for a zero
/// dimension) before any pixel data is decoded; the pixels are converted to RGB8 by the colour
/// policy of the module documentation.
pub fn decode_image(bytes: &[u8], limits: &ImageLimits) -> Result<DecodedImage, ImageError> {
    let format = match detect_format(bytes) {
        DetectedFormat::Supported(f) => f,
        DetectedFormat::Unsupported(name) => {
            return Err(ImageError::UnsupportedImageFormat { detected: Some(name.to_string()) })
        }
        DetectedFormat::Unknown => return Err(ImageError::UnsupportedImageFormat { detected: None }),
    };
    super::structure::check(format, bytes)?;

    // Open the decoder with no dimension limits so that we learn the dimensions and can report
    // them; only the header is read here. The allocation limit still applies to whatever the
    // decoder buffers while reading the header (PNG text / ICC chunks).
    let mut header_limits = Limits::no_limits();
    header_limits.max_alloc = Some(limits.max_alloc_bytes);
    let mut reader = ImageReader::with_format(Cursor::new(bytes), to_image_format(format));
    reader.limits(header_limits);
    let mut decoder = reader.into_decoder().map_err(|e| map_image_error(format, None, limits, e))?;

    let (width, height) = decoder.dimensions();
    if width == 0 || height == 0 {
        return Err(ImageError::EmptyImage { width, height });
    }
    check_limits(
        width,
        height,
        decoder.total_bytes(),
        decoder.color_type() != image::ColorType::Rgb8,
        limits,
    )?;

    let mut full = Limits::no_limits();
    full.max_image_width = Some(limits.max_width);
    full.max_image_height = Some(limits.max_height);
    full.max_alloc = Some(limits.max_alloc_bytes);
    decoder.set_limits(full).map_err(|e| map_image_error(format, Some((width, height)), limits, e))?;
    let dynamic = decode_contained(format.name(), || DynamicImage::from_decoder(decoder))?
        .map_err(|e| map_image_error(format, Some((width, height)), limits, e))?;
    if dynamic.width() != width || dynamic.height() != height {
        return Err(ImageError::Decode {
            format: format.name().to_string(),
            message: format!(
                "decoder produced {}x{} for a {width}x{height} header",
                dynamic.width(),
                dynamic.height()
            ),
        });
    }
    let (source_color, rgb) = to_rgb8(dynamic)?;
    let img = DecodedImage { width, height, format, source_color, rgb };
    img.validate()?;
    Ok(img)
}

/// Reads a file and decodes it with [`decode_image`]. The format is detected from the
/// content, never from the extension. Files larger than `limits.max_alloc_bytes` are refused
/// with [`ImageError::ImageTooLarge`] without being read whole.
pub fn read_image(path: &Path, limits: &ImageLimits) -> Result<DecodedImage, ImageError> {
    let io_err =
        |e: std::io::Error| ImageError::Io { path: path.display().to_string(), message: e.to_string() };
    let file = std::fs::File::open(path).map_err(io_err)?;
    let meta = file.metadata().map_err(io_err)?;
    if meta.is_dir() {
        return Err(ImageError::Io {
            path: path.display().to_string(),
            message: "is a directory".to_string(),
        });
    }
    let cap = limits.max_alloc_bytes;
    let mut bytes = Vec::new();
    // `take` rather than trusting the metadata length (pipes, devices, growing files).
    file.take(cap.saturating_add(1)).read_to_end(&mut bytes).map_err(io_err)?;
    if bytes.len() as u64 > cap {
        return Err(ImageError::ImageTooLarge {
            width: 0,
            height: 0,
            limit: format!("file `{}` is larger than max_alloc_bytes = {cap}", path.display()),
        });
    }
    decode_image(&bytes, limits)
}

fn to_image_format(f: ImageFormatName) -> ImageFormat {
    match f {
        ImageFormatName::Png => ImageFormat::Png,
        ImageFormatName::Jpeg => ImageFormat::Jpeg,
        ImageFormatName::Bmp => ImageFormat::Bmp,
        ImageFormatName::Pnm => ImageFormat::Pnm,
    }
}

fn check_limits(
    width: u32,
    height: u32,
    decoder_bytes: u64,
    needs_rgb_copy: bool,
    limits: &ImageLimits,
) -> Result<(), ImageError> {
    if width > limits.max_width || height > limits.max_height {
        return Err(ImageError::ImageTooLarge {
            width: u64::from(width),
            height: u64::from(height),
            limit: format!("max {}x{}", limits.max_width, limits.max_height),
        });
    }
    let copy =
        if needs_rgb_copy { u64::from(width).saturating_mul(u64::from(height)).saturating_mul(3) } else { 0 };
    let need = decoder_bytes.saturating_add(copy);
    if need > limits.max_alloc_bytes {
        return Err(ImageError::ImageTooLarge {
            width: u64::from(width),
            height: u64::from(height),
            limit: format!("max_alloc_bytes = {} (decoding needs {need} bytes)", limits.max_alloc_bytes),
        });
    }
    Ok(())
}

fn map_image_error(
    format: ImageFormatName,
    dims: Option<(u32, u32)>,
    limits: &ImageLimits,
    e: image::ImageError,
) -> ImageError {
    match e {
        image::ImageError::Limits(l) => {
            let (w, h) = dims.unwrap_or((0, 0));
            ImageError::ImageTooLarge {
                width: u64::from(w),
                height: u64::from(h),
                limit: format!(
                    "{} decoder limit ({l}; max {}x{}, max_alloc_bytes = {})",
                    format.name(),
                    limits.max_width,
                    limits.max_height,
                    limits.max_alloc_bytes
                ),
            }
        }
        other => ImageError::Decode { format: format.name().to_string(), message: other.to_string() },
    }
}

/// 16-bit to 8-bit: `round(v / 257)`, exact in integers (no ties are possible).
#[inline]
pub(super) fn u16_to_u8(v: u16) -> u8 {
    ((u32::from(v) + 128) / 257) as u8
}

/// Converts by the colour policy: grey replicated, 16-bit scaled, alpha dropped (no
/// compositing), floats checked for finiteness.
fn to_rgb8(img: DynamicImage) -> Result<(SourceColor, Vec<u8>), ImageError> {
    fn gray<T: Copy>(src: &[T], stride: usize, f: impl Fn(T) -> u8) -> Vec<u8> {
        let mut out = Vec::with_capacity(src.len() / stride * 3);
        for px in src.chunks_exact(stride) {
            let v = f(px[0]);
            out.extend_from_slice(&[v, v, v]);
        }
        out
    }
    fn color<T: Copy>(src: &[T], stride: usize, f: impl Fn(T) -> u8) -> Vec<u8> {
        let mut out = Vec::with_capacity(src.len() / stride * 3);
        for px in src.chunks_exact(stride) {
            out.extend_from_slice(&[f(px[0]), f(px[1]), f(px[2])]);
        }
        out
    }
    let id = |v: u8| v;
    Ok(match img {
        DynamicImage::ImageLuma8(b) => (SourceColor::Gray8, gray(b.as_raw(), 1, id)),
        DynamicImage::ImageLumaA8(b) => (SourceColor::GrayA8, gray(b.as_raw(), 2, id)),
        DynamicImage::ImageLuma16(b) => (SourceColor::Gray16, gray(b.as_raw(), 1, u16_to_u8)),
        DynamicImage::ImageLumaA16(b) => (SourceColor::GrayA16, gray(b.as_raw(), 2, u16_to_u8)),
        DynamicImage::ImageRgb8(b) => (SourceColor::Rgb8, b.into_raw()),
        DynamicImage::ImageRgba8(b) => (SourceColor::Rgba8, color(b.as_raw(), 4, id)),
        DynamicImage::ImageRgb16(b) => (SourceColor::Rgb16, color(b.as_raw(), 3, u16_to_u8)),
        DynamicImage::ImageRgba16(b) => (SourceColor::Rgba16, color(b.as_raw(), 4, u16_to_u8)),
        DynamicImage::ImageRgb32F(b) => (SourceColor::Rgb32F, f32_to_u8(b.as_raw())?),
        DynamicImage::ImageRgba32F(b) => {
            let rgb: Vec<f32> = b.as_raw().chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect();
            (SourceColor::Rgba32F, f32_to_u8(&rgb)?)
        }
        other => (SourceColor::Other, other.to_rgb8().into_raw()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn u16_to_u8_is_round_of_v_over_257() {
        for v in 0..=u16::MAX {
            let exact = (f64::from(v) / 257.0).round() as u8;
            assert_eq!(u16_to_u8(v), exact, "v = {v}");
        }
    }

    #[test]
    fn f32_to_u8_rejects_nan_and_inf() {
        assert!(matches!(f32_to_u8(&[0.5, f32::NAN]), Err(ImageError::NonFiniteInput)));
        assert!(matches!(f32_to_u8(&[f32::INFINITY]), Err(ImageError::NonFiniteInput)));
        assert!(matches!(f32_to_u8(&[f32::NEG_INFINITY]), Err(ImageError::NonFiniteInput)));
        assert_eq!(f32_to_u8(&[-1.0, 0.0, 0.5, 1.0, 7.0]).ok(), Some(vec![0, 0, 128, 255, 255]));
    }
}

thread_local! {
    /// Set while this thread runs a third-party decoder inside [`decode_contained`].
    static IN_DECODER: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs a third-party decoder, turning a panic inside it into [`ImageError::Decode`].
///
/// zune-jpeg 0.5.15 panics on some malformed JPEGs (an IDCT slice index; upstream
/// zune-image #362, found by our `image_decode` fuzz target). A panic hook installed once
/// keeps such contained panics silent (a caller's stderr stays one line per error) and
/// passes every other panic to the previous hook.
fn decode_contained<T>(format: &str, f: impl FnOnce() -> T) -> Result<T, ImageError> {
    static HOOK: std::sync::Once = std::sync::Once::new();
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !IN_DECODER.with(|d| d.get()) {
                previous(info);
            }
        }));
    });
    IN_DECODER.with(|d| d.set(true));
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
    IN_DECODER.with(|d| d.set(false));
    result.map_err(|payload| {
        let what = payload
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "unknown".to_string());
        ImageError::Decode {
            format: format.to_string(),
            message: format!("the decoder failed internally ({what:?})"),
        }
    })
}
