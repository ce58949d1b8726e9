//! Cheap structural checks on the raw bytes, run before the decoder sees them.
//!
//! They close gaps where the decoders are lenient or report a generic error:
//!
//! * **PNG**: the chunk sequence must reach a complete `IEND` chunk. The `png` crate accepts a
//!   file cut inside the `IEND` CRC; we call any file without a whole `IEND` truncated. A zero
//!   width or height in `IHDR` is [`ImageError::EmptyImage`] (the `png` crate gives a generic
//!   format error).
//! * **JPEG**: the marker sequence must reach an `EOI` (`FF D9`) marker. `zune-jpeg` in the
//!   non-strict mode that `image` uses decodes a file cut anywhere in the entropy-coded data
//!   and fills the rest with grey; we refuse it as truncated (PIL does the same by default:
//!   "image file is truncated"). A zero dimension in the SOF header is `EmptyImage`.
//! * **BMP**: a zero width or height in the DIB header is `EmptyImage` (the `image` BMP
//!   decoder reports it as "dimensions too large").
//!
//! Each walk touches only marker/chunk headers and allocates nothing.

use super::{ImageError, ImageFormatName};

/// Runs the check for `format`; PNM needs none (its decoder is strict about truncation of
/// binary data; an ASCII PNM cut right after a digit of its last sample is indistinguishable
/// from a complete file and is accepted).
pub(super) fn check(format: ImageFormatName, bytes: &[u8]) -> Result<(), ImageError> {
    match format {
        ImageFormatName::Png => png(bytes),
        ImageFormatName::Jpeg => jpeg(bytes),
        ImageFormatName::Bmp => bmp(bytes),
        ImageFormatName::Pnm => Ok(()),
    }
}

fn decode_err(format: ImageFormatName, message: String) -> ImageError {
    ImageError::Decode { format: format.name().to_string(), message }
}

fn be_u32(b: &[u8], at: usize) -> Option<u32> {
    let s = b.get(at..at.checked_add(4)?)?;
    Some(u32::from_be_bytes([s[0], s[1], s[2], s[3]]))
}

fn be_u16(b: &[u8], at: usize) -> Option<u16> {
    let s = b.get(at..at.checked_add(2)?)?;
    Some(u16::from_be_bytes([s[0], s[1]]))
}

fn le_u32(b: &[u8], at: usize) -> Option<u32> {
    let s = b.get(at..at.checked_add(4)?)?;
    Some(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
}

fn le_u16(b: &[u8], at: usize) -> Option<u16> {
    let s = b.get(at..at.checked_add(2)?)?;
    Some(u16::from_le_bytes([s[0], s[1]]))
}

fn png(bytes: &[u8]) -> Result<(), ImageError> {
    const F: ImageFormatName = ImageFormatName::Png;
    if bytes.get(12..16) == Some(b"IHDR") {
        if let (Some(w), Some(h)) = (be_u32(bytes, 16), be_u32(bytes, 20)) {
            if w == 0 || h == 0 {
                return Err(ImageError::EmptyImage { width: w, height: h });
            }
        }
    }
    let mut pos: usize = 8;
    loop {
        let Some(len) = be_u32(bytes, pos) else {
            return Err(decode_err(F, format!("truncated at byte {pos}: no IEND chunk")));
        };
        let Some(kind) = bytes.get(pos + 4..pos + 8) else {
            return Err(decode_err(F, format!("truncated inside chunk header at byte {pos}")));
        };
        // length (4) + type (4) + data (len) + CRC (4); len < 2^31 by the spec, u64 math avoids
        // overflow on 32-bit targets.
        let end = pos as u64 + 12 + u64::from(len);
        if end > bytes.len() as u64 {
            return Err(decode_err(
                F,
                format!(
                    "truncated: chunk {} at byte {pos} needs {} bytes, file has {}",
                    String::from_utf8_lossy(kind),
                    end,
                    bytes.len()
                ),
            ));
        }
        if kind == b"IEND" {
            return Ok(());
        }
        pos = end as usize;
    }
}

fn jpeg(bytes: &[u8]) -> Result<(), ImageError> {
    const F: ImageFormatName = ImageFormatName::Jpeg;
    let n = bytes.len();
    let truncated = |at: usize| decode_err(F, format!("truncated at byte {at} of {n}: no EOI marker"));
    let mut i: usize = 2; // after SOI
    loop {
        // Skip anything up to the next marker prefix (decoders tolerate stray bytes here).
        while i < n && bytes[i] != 0xFF {
            i += 1;
        }
        // Skip fill bytes.
        while i < n && bytes[i] == 0xFF {
            i += 1;
        }
        if i >= n {
            return Err(truncated(n));
        }
        let marker = bytes[i];
        i += 1;
        match marker {
            0xD9 => return Ok(()),
            0x00 | 0x01 | 0xD0..=0xD8 => continue,
            _ => {}
        }
        let Some(len) = be_u16(bytes, i) else {
            return Err(truncated(n));
        };
        if len < 2 {
            return Err(decode_err(F, format!("segment FF{marker:02X} at byte {i} has length {len} < 2")));
        }
        let seg_end = i + usize::from(len);
        if seg_end > n {
            return Err(truncated(n));
        }
        let is_sof = matches!(marker, 0xC0..=0xCF) && !matches!(marker, 0xC4 | 0xC8 | 0xCC);
        if is_sof {
            // len(2) precision(1) height(2) width(2)
            if let (Some(h), Some(w)) = (be_u16(bytes, i + 3), be_u16(bytes, i + 5)) {
                if i + 7 <= seg_end && (w == 0 || h == 0) {
                    return Err(ImageError::EmptyImage { width: u32::from(w), height: u32::from(h) });
                }
            }
        }
        i = seg_end;
        if marker == 0xDA {
            // Entropy-coded data runs until a marker other than a stuffed 0x00 or RSTn.
            loop {
                if i + 1 >= n {
                    return Err(truncated(n));
                }
                if bytes[i] == 0xFF {
                    let next = bytes[i + 1];
                    if next != 0x00 && next != 0xFF && !(0xD0..=0xD7).contains(&next) {
                        break;
                    }
                }
                i += 1;
            }
        }
    }
}

fn bmp(bytes: &[u8]) -> Result<(), ImageError> {
    let Some(dib) = le_u32(bytes, 14) else { return Ok(()) };
    let dims = if dib == 12 {
        le_u16(bytes, 18).zip(le_u16(bytes, 20)).map(|(w, h)| (u32::from(w), u32::from(h)))
    } else if dib >= 40 {
        le_u32(bytes, 18)
            .zip(le_u32(bytes, 22))
            .map(|(w, h)| ((w as i32).unsigned_abs(), (h as i32).unsigned_abs()))
    } else {
        None
    };
    if let Some((w, h)) = dims {
        if w == 0 || h == 0 {
            return Err(ImageError::EmptyImage { width: w, height: h });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jpeg_walk_skips_stuffed_bytes_and_restarts() {
        // SOI, SOS (len 2), data with FF00 and RST0, then EOI.
        let ok = [0xFF, 0xD8, 0xFF, 0xDA, 0x00, 0x02, 0x12, 0xFF, 0x00, 0x34, 0xFF, 0xD0, 0x56, 0xFF, 0xD9];
        assert!(jpeg(&ok).is_ok());
        assert!(jpeg(&ok[..ok.len() - 1]).is_err());
        assert!(jpeg(&ok[..ok.len() - 2]).is_err());
    }

    #[test]
    fn png_walk_needs_whole_iend() {
        let mut b = b"\x89PNG\r\n\x1a\n".to_vec();
        b.extend_from_slice(&[0, 0, 0, 0]);
        b.extend_from_slice(b"IEND");
        b.extend_from_slice(&[0xAE, 0x42, 0x60, 0x82]);
        assert!(png(&b).is_ok());
        for n in 0..b.len() {
            assert!(png(&b[..n]).is_err(), "prefix {n}");
        }
    }
}
