//! Format detection from the first bytes of the content.

use super::ImageFormatName;

/// What the first bytes of a file say it is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DetectedFormat {
    /// A format whose decoder is compiled in.
    Supported(ImageFormatName),
    /// A recognised format whose decoder is not compiled in; the name is used in
    /// [`super::ImageError::UnsupportedImageFormat`].
    Unsupported(&'static str),
    /// Nothing recognised (empty, text, bare `FF D8`, ...).
    Unknown,
}

/// Signatures: (bytes at offset 0, mask or empty for "all ones", result).
/// A mask byte of 0 means "any byte here".
const SIGNATURES: &[(&[u8], &[u8], DetectedFormat)] = &[
    (b"\x89PNG\r\n\x1a\n", b"", DetectedFormat::Supported(ImageFormatName::Png)),
    // SOI followed by the first byte of the next marker; a bare `FF D8` is not enough.
    (&[0xFF, 0xD8, 0xFF], b"", DetectedFormat::Supported(ImageFormatName::Jpeg)),
    (b"GIF87a", b"", DetectedFormat::Unsupported("GIF")),
    (b"GIF89a", b"", DetectedFormat::Unsupported("GIF")),
    (b"RIFF\0\0\0\0WEBP", b"\xFF\xFF\xFF\xFF\0\0\0\0\xFF\xFF\xFF\xFF", DetectedFormat::Unsupported("WebP")),
    (b"II*\0", b"", DetectedFormat::Unsupported("TIFF")),
    (b"MM\0*", b"", DetectedFormat::Unsupported("TIFF")),
    (b"II+\0", b"", DetectedFormat::Unsupported("BigTIFF")),
    (b"MM\0+", b"", DetectedFormat::Unsupported("BigTIFF")),
    (b"#?RADIANCE", b"", DetectedFormat::Unsupported("HDR")),
    (b"#?RGBE", b"", DetectedFormat::Unsupported("HDR")),
    (&[0x76, 0x2F, 0x31, 0x01], b"", DetectedFormat::Unsupported("OpenEXR")),
    (b"qoif", b"", DetectedFormat::Unsupported("QOI")),
    (b"DDS ", b"", DetectedFormat::Unsupported("DDS")),
    (b"farbfeld", b"", DetectedFormat::Unsupported("farbfeld")),
    (b"8BPS", b"", DetectedFormat::Unsupported("PSD")),
    (&[0xFF, 0x0A], b"", DetectedFormat::Unsupported("JPEG XL")),
    (b"\0\0\0\x0cJXL \r\n\x87\n", b"", DetectedFormat::Unsupported("JPEG XL")),
    (b"\0\0\0\x0cjP  \r\n\x87\n", b"", DetectedFormat::Unsupported("JPEG 2000")),
    (&[0xFF, 0x4F, 0xFF, 0x51], b"", DetectedFormat::Unsupported("JPEG 2000")),
    (&[0, 0, 1, 0], b"", DetectedFormat::Unsupported("ICO")),
    (&[0, 0, 2, 0], b"", DetectedFormat::Unsupported("CUR")),
];

/// ISO-BMFF brands (`....ftypXXXX` at offset 4) of image formats we do not decode.
const FTYP_BRANDS: &[(&[u8; 4], &str)] = &[
    (b"avif", "AVIF"),
    (b"avis", "AVIF"),
    (b"heic", "HEIF"),
    (b"heix", "HEIF"),
    (b"hevc", "HEIF"),
    (b"heim", "HEIF"),
    (b"heis", "HEIF"),
    (b"mif1", "HEIF"),
    (b"msf1", "HEIF"),
];

/// Detects the format from the content only (the first 16 bytes suffice).
///
/// Supported: PNG (`89 50 4E 47 0D 0A 1A 0A`), JPEG (`FF D8 FF`), BMP (`BM`), PNM (`P1`..`P7`
/// followed by whitespace or `#`, as the Netpbm spec requires). Recognised but unsupported:
/// GIF, WebP, TIFF, BigTIFF, HDR, OpenEXR, QOI, DDS, farbfeld, PSD, JPEG XL, JPEG 2000, ICO,
/// CUR, AVIF, HEIF. Everything else is [`DetectedFormat::Unknown`].
pub fn detect_format(bytes: &[u8]) -> DetectedFormat {
    for &(sig, mask, result) in SIGNATURES {
        if matches_signature(bytes, sig, mask) {
            return result;
        }
    }
    if bytes.len() >= 12 && &bytes[4..8] == b"ftyp" {
        for &(brand, name) in FTYP_BRANDS {
            if &bytes[8..12] == brand {
                return DetectedFormat::Unsupported(name);
            }
        }
    }
    if bytes.starts_with(b"BM") {
        return DetectedFormat::Supported(ImageFormatName::Bmp);
    }
    if bytes.len() >= 3
        && bytes[0] == b'P'
        && (b'1'..=b'7').contains(&bytes[1])
        && (bytes[2].is_ascii_whitespace() || bytes[2] == b'#')
    {
        return DetectedFormat::Supported(ImageFormatName::Pnm);
    }
    DetectedFormat::Unknown
}

fn matches_signature(bytes: &[u8], sig: &[u8], mask: &[u8]) -> bool {
    if bytes.len() < sig.len() {
        return false;
    }
    sig.iter().enumerate().all(|(i, &s)| {
        let m = mask.get(i).copied().unwrap_or(0xFF);
        bytes[i] & m == s & m
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bare_soi_is_unknown_but_soi_plus_marker_is_jpeg() {
        assert_eq!(detect_format(&[0xFF, 0xD8]), DetectedFormat::Unknown);
        assert_eq!(detect_format(&[0xFF, 0xD8, 0xFF]), DetectedFormat::Supported(ImageFormatName::Jpeg));
    }

    #[test]
    fn webp_mask_ignores_riff_size() {
        assert_eq!(detect_format(b"RIFF\x12\x34\x56\x78WEBPVP8 "), DetectedFormat::Unsupported("WebP"));
        assert_eq!(detect_format(b"RIFF\x12\x34\x56\x78WAVEfmt "), DetectedFormat::Unknown);
    }

    #[test]
    fn pnm_needs_whitespace_after_magic() {
        assert_eq!(detect_format(b"P6\n1 1\n255\n"), DetectedFormat::Supported(ImageFormatName::Pnm));
        assert_eq!(detect_format(b"P6x"), DetectedFormat::Unknown);
        assert_eq!(detect_format(b"P8 "), DetectedFormat::Unknown);
    }

    #[test]
    fn heif_brand_is_recognised() {
        assert_eq!(detect_format(b"\0\0\0\x18ftypheic\0\0\0\0"), DetectedFormat::Unsupported("HEIF"));
    }
}
