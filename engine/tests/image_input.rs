//! Bad-input corpus and golden values for `engine::image_input` (RELIABILITY.md items 36–46).
//!
//! Every input is generated here: small images encoded with `image`'s encoders or assembled by
//! hand (PNG chunks with a hand-written CRC-32 and zlib stream, PNM text headers, BMP headers),
//! then truncated or patched.

use std::path::{Path, PathBuf};

use image::{ExtendedColorType, ImageEncoder};
use proptest::prelude::*;
use stairnet_engine::image_input::{
    decode_image, detect_format, load_batch, preprocess, read_image, DecodedImage, DetectedFormat,
    ImageError, ImageFormatName, ImageLimits, Normalization, SourceColor,
};

// ---------------------------------------------------------------------------------------------
// Builders
// ---------------------------------------------------------------------------------------------

/// CRC-32 (IEEE 802.3, reflected, as PNG uses), bit by bit.
fn crc32(data: &[u8]) -> u32 {
    let mut crc = 0xFFFF_FFFFu32;
    for &b in data {
        crc ^= u32::from(b);
        for _ in 0..8 {
            let mask = (crc & 1).wrapping_neg();
            crc = (crc >> 1) ^ (0xEDB8_8320 & mask);
        }
    }
    !crc
}

fn adler32(data: &[u8]) -> u32 {
    let (mut a, mut b) = (1u32, 0u32);
    for &x in data {
        a = (a + u32::from(x)) % 65521;
        b = (b + a) % 65521;
    }
    (b << 16) | a
}

fn png_chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    let mut crc_input = kind.to_vec();
    crc_input.extend_from_slice(data);
    out.extend_from_slice(&crc_input);
    out.extend_from_slice(&crc32(&crc_input).to_be_bytes());
}

/// A zlib stream of stored (uncompressed) deflate blocks.
fn zlib_stored(data: &[u8]) -> Vec<u8> {
    let mut out = vec![0x78, 0x01];
    let chunks: Vec<&[u8]> = if data.is_empty() { vec![&[][..]] } else { data.chunks(65535).collect() };
    for (i, c) in chunks.iter().enumerate() {
        out.push(u8::from(i + 1 == chunks.len()));
        let len = c.len() as u16;
        out.extend_from_slice(&len.to_le_bytes());
        out.extend_from_slice(&(!len).to_le_bytes());
        out.extend_from_slice(c);
    }
    out.extend_from_slice(&adler32(data).to_be_bytes());
    out
}

fn ihdr(width: u32, height: u32, bit_depth: u8, color_type: u8) -> Vec<u8> {
    let mut d = Vec::new();
    d.extend_from_slice(&width.to_be_bytes());
    d.extend_from_slice(&height.to_be_bytes());
    d.extend_from_slice(&[bit_depth, color_type, 0, 0, 0]);
    d
}

/// A PNG assembled by hand: IHDR, optional extra chunks (PLTE, tRNS), one IDAT, IEND.
/// `rows` are the unfiltered scanlines (a filter byte 0 is prepended to each).
fn png_raw(
    width: u32,
    height: u32,
    bit_depth: u8,
    color_type: u8,
    extra: &[(&[u8; 4], Vec<u8>)],
    rows: &[Vec<u8>],
) -> Vec<u8> {
    let mut raw = Vec::new();
    for r in rows {
        raw.push(0);
        raw.extend_from_slice(r);
    }
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    png_chunk(&mut out, b"IHDR", &ihdr(width, height, bit_depth, color_type));
    for (kind, data) in extra {
        png_chunk(&mut out, kind, data);
    }
    png_chunk(&mut out, b"IDAT", &zlib_stored(&raw));
    png_chunk(&mut out, b"IEND", &[]);
    out
}

fn encode_png(w: u32, h: u32, c: ExtendedColorType, data: &[u8]) -> Vec<u8> {
    let mut v = Vec::new();
    let r = image::codecs::png::PngEncoder::new(&mut v).write_image(data, w, h, c);
    assert!(r.is_ok(), "PNG encode failed: {r:?}");
    v
}

fn encode_jpeg(w: u32, h: u32, c: ExtendedColorType, data: &[u8], quality: u8) -> Vec<u8> {
    let mut v = Vec::new();
    let r = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut v, quality).write_image(data, w, h, c);
    assert!(r.is_ok(), "JPEG encode failed: {r:?}");
    v
}

fn encode_bmp(w: u32, h: u32, c: ExtendedColorType, data: &[u8]) -> Vec<u8> {
    let mut v = Vec::new();
    let r = image::codecs::bmp::BmpEncoder::new(&mut v).write_image(data, w, h, c);
    assert!(r.is_ok(), "BMP encode failed: {r:?}");
    v
}

fn pnm(header: &str, data: &[u8]) -> Vec<u8> {
    let mut v = header.as_bytes().to_vec();
    v.extend_from_slice(data);
    v
}

/// Deterministic "photo-like" RGB8 test pattern.
fn pattern(w: u32, h: u32) -> Vec<u8> {
    (0..w * h * 3).map(|i| ((i * 37 + i / 3 * 11) % 251) as u8).collect()
}

fn small_png() -> Vec<u8> {
    encode_png(8, 8, ExtendedColorType::Rgb8, &pattern(8, 8))
}

fn small_jpeg() -> Vec<u8> {
    encode_jpeg(16, 16, ExtendedColorType::Rgb8, &pattern(16, 16), 90)
}

fn small_bmp() -> Vec<u8> {
    encode_bmp(8, 8, ExtendedColorType::Rgb8, &pattern(8, 8))
}

fn small_ppm() -> Vec<u8> {
    pnm("P6\n8 8\n255\n", &pattern(8, 8))
}

/// Little deflate bit writer (LSB first, as RFC 1951 packs).
struct Bits {
    out: Vec<u8>,
    acc: u64,
    n: u32,
}

impl Bits {
    fn new() -> Self {
        Bits { out: Vec::new(), acc: 0, n: 0 }
    }
    fn put(&mut self, value: u32, bits: u32) {
        self.acc |= u64::from(value) << self.n;
        self.n += bits;
        while self.n >= 8 {
            self.out.push(self.acc as u8);
            self.acc >>= 8;
            self.n -= 8;
        }
    }
    /// Huffman codes are sent most significant bit first.
    fn code(&mut self, code: u32, len: u32) {
        for i in (0..len).rev() {
            self.put((code >> i) & 1, 1);
        }
    }
    fn finish(mut self) -> Vec<u8> {
        if self.n > 0 {
            self.out.push(self.acc as u8);
        }
        self.out
    }
}

/// A zlib stream inflating to `n` zero bytes at the maximum deflate ratio (~1032:1): one
/// dynamic-Huffman block whose length code 258 and distance code 1 have 1-bit codes.
fn zlib_zeros(n: u64) -> Vec<u8> {
    assert!(n >= 1);
    let mut b = Bits::new();
    b.put(1, 1); // BFINAL
    b.put(2, 2); // BTYPE = dynamic
    b.put(286 - 257, 5); // HLIT
    b.put(2 - 1, 5); // HDIST
    b.put(18 - 4, 4); // HCLEN
                      // Code-length code lengths in the RFC's order 16,17,18,0,8,7,9,6,10,5,11,4,12,3,13,2,14,1:
                      // symbol 18 → 1 bit (code 0), 1 → 2 bits (code 10), 2 → 2 bits (code 11).
    for len in [0, 0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 2, 0, 2] {
        b.put(len, 3);
    }
    let (cl1, cl2, cl18) = ((0b10, 2), (0b11, 2), (0b0, 1));
    // Literal/length lengths: 0 → 2, 1..=255 → 0, 256 → 2, 257..=284 → 0, 285 → 1.
    b.code(cl2.0, cl2.1);
    b.code(cl18.0, cl18.1);
    b.put(138 - 11, 7);
    b.code(cl18.0, cl18.1);
    b.put(117 - 11, 7);
    b.code(cl2.0, cl2.1);
    b.code(cl18.0, cl18.1);
    b.put(28 - 11, 7);
    b.code(cl1.0, cl1.1);
    // Distance lengths: codes 0 and 1 → 1 bit each.
    b.code(cl1.0, cl1.1);
    b.code(cl1.0, cl1.1);
    // Canonical codes: 285 → "0", literal 0 → "10", 256 → "11"; distance 0 → "0".
    let lit0 = (0b10, 2);
    b.code(lit0.0, lit0.1);
    let copies = (n - 1) / 258;
    let rest = (n - 1) % 258;
    for _ in 0..copies {
        b.code(0, 1); // length 258
        b.code(0, 1); // distance 1
    }
    for _ in 0..rest {
        b.code(lit0.0, lit0.1);
    }
    b.code(0b11, 2); // end of block
    let mut out = vec![0x78, 0x01];
    out.extend_from_slice(&b.finish());
    let adler = (((n % 65521) as u32) << 16) | 1;
    out.extend_from_slice(&adler.to_be_bytes());
    out
}

/// An 8-bit grey PNG of `w x h` black pixels whose IDAT is a maximal-ratio zlib stream.
fn png_zlib_bomb(w: u32, h: u32) -> Vec<u8> {
    let raw = u64::from(h) * (1 + u64::from(w));
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    png_chunk(&mut out, b"IHDR", &ihdr(w, h, 8, 0));
    png_chunk(&mut out, b"IDAT", &zlib_zeros(raw));
    png_chunk(&mut out, b"IEND", &[]);
    out
}

/// Patch IHDR field bytes (offset inside the IHDR data) and fix the CRC.
fn patch_ihdr(png: &[u8], offset: usize, bytes: &[u8]) -> Vec<u8> {
    let mut p = png.to_vec();
    p[16 + offset..16 + offset + bytes.len()].copy_from_slice(bytes);
    let crc = crc32(&p[12..29]);
    p[29..33].copy_from_slice(&crc.to_be_bytes());
    p
}

fn bmp_with_dims(w: u32, h: u32) -> Vec<u8> {
    let mut b = small_bmp();
    b[18..22].copy_from_slice(&w.to_le_bytes());
    b[22..26].copy_from_slice(&h.to_le_bytes());
    b
}

// ---------------------------------------------------------------------------------------------
// Expectations
// ---------------------------------------------------------------------------------------------

#[derive(Clone, Debug, PartialEq)]
enum Expect {
    /// `UnsupportedImageFormat { detected }`.
    Unsupported(Option<&'static str>),
    /// `Decode { format }`.
    Decode(&'static str),
    /// `EmptyImage`.
    Empty,
    /// `ImageTooLarge { width, height }` (0, 0 when the decoder refused before dimensions).
    TooLarge(u64, u64),
    /// `Decode { format }` or `ImageTooLarge` (the decoder rejects the header itself).
    DecodeOrTooLarge(&'static str),
}

fn check(name: &str, result: Result<DecodedImage, ImageError>, expect: &Expect) {
    let err = match result {
        Ok(img) => {
            panic!("{name}: decoded {}x{} {:?}, expected {expect:?}", img.width, img.height, img.format)
        }
        Err(e) => e,
    };
    let msg = err.to_string();
    assert!(!msg.contains('\n'), "{name}: Display is not one line: {msg:?}");
    let ok = match (expect, &err) {
        (Expect::Unsupported(want), ImageError::UnsupportedImageFormat { detected }) => {
            detected.as_deref() == *want
        }
        (Expect::Decode(f), ImageError::Decode { format, .. }) => format == f && msg.contains(f),
        (Expect::Empty, ImageError::EmptyImage { width, height }) => {
            (*width == 0 || *height == 0) && msg.contains(&format!("{width}x{height}"))
        }
        (Expect::TooLarge(w, h), ImageError::ImageTooLarge { width, height, .. }) => {
            (width, height) == (w, h) && (*w == 0 || msg.contains(&format!("{w}x{h}")))
        }
        (Expect::DecodeOrTooLarge(f), ImageError::Decode { format, .. }) => format == f,
        (Expect::DecodeOrTooLarge(_), ImageError::ImageTooLarge { .. }) => true,
        _ => false,
    };
    assert!(ok, "{name}: got {err:?} ({msg}), expected {expect:?}");
}

fn small_limits() -> ImageLimits {
    ImageLimits { max_width: 512, max_height: 512, max_alloc_bytes: 16 << 20 }
}

/// One corpus entry: name, bytes, limits, expected error.
struct Case {
    name: String,
    bytes: Vec<u8>,
    limits: ImageLimits,
    expect: Expect,
}

fn case(name: impl Into<String>, bytes: Vec<u8>, expect: Expect) -> Case {
    Case { name: name.into(), bytes, limits: ImageLimits::default(), expect }
}

fn prefix_cases(label: &str, full: &[u8], min_recognised: usize, format: &'static str) -> Vec<Case> {
    (0..full.len())
        .map(|n| {
            let expect = if n < min_recognised { Expect::Unsupported(None) } else { Expect::Decode(format) };
            case(format!("{label} prefix {n}/{}", full.len()), full[..n].to_vec(), expect)
        })
        .collect()
}

fn unrecognised_cases() -> Vec<Case> {
    vec![
        case("empty file", Vec::new(), Expect::Unsupported(None)),
        case("text file", b"stairs: up, down, level\n".to_vec(), Expect::Unsupported(None)),
        case("bare JPEG SOI FF D8", vec![0xFF, 0xD8], Expect::Unsupported(None)),
        case("JPEG SOI + 00", vec![0xFF, 0xD8, 0x00, 0x00], Expect::Unsupported(None)),
        case("one zero byte", vec![0], Expect::Unsupported(None)),
        case("P8 is not PNM", b"P8\n1 1\n255\n\0".to_vec(), Expect::Unsupported(None)),
        case("RIFF WAVE", b"RIFF\x24\0\0\0WAVEfmt ".to_vec(), Expect::Unsupported(None)),
    ]
}

fn unsupported_format_cases() -> Vec<Case> {
    let mut webp = b"RIFF\x1a\0\0\0WEBPVP8L".to_vec();
    webp.extend_from_slice(&[
        0x0d, 0, 0, 0, 0x2f, 0, 0, 0, 0x10, 0x07, 0x10, 0x11, 0x11, 0x88, 0x88, 0xfe, 0x07,
    ]);
    vec![
        case("TIFF little-endian", b"II*\0\x08\0\0\0\0\0".to_vec(), Expect::Unsupported(Some("TIFF"))),
        case("TIFF big-endian", b"MM\0*\0\0\0\x08\0\0".to_vec(), Expect::Unsupported(Some("TIFF"))),
        case("BigTIFF", b"II+\0\x08\0\0\0".to_vec(), Expect::Unsupported(Some("BigTIFF"))),
        case("WebP lossless", webp, Expect::Unsupported(Some("WebP"))),
        case("GIF89a", b"GIF89a\x01\0\x01\0\0\0\0;".to_vec(), Expect::Unsupported(Some("GIF"))),
        case("GIF87a", b"GIF87a\x01\0\x01\0\0\0\0;".to_vec(), Expect::Unsupported(Some("GIF"))),
        case(
            "Radiance HDR",
            b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 1 +X 1\n".to_vec(),
            Expect::Unsupported(Some("HDR")),
        ),
        case("OpenEXR", vec![0x76, 0x2F, 0x31, 0x01, 2, 0, 0, 0], Expect::Unsupported(Some("OpenEXR"))),
        case("QOI", b"qoif\0\0\0\x01\0\0\0\x01\x03\0".to_vec(), Expect::Unsupported(Some("QOI"))),
        case("AVIF", b"\0\0\0\x1cftypavif\0\0\0\0avifmif1".to_vec(), Expect::Unsupported(Some("AVIF"))),
        case("HEIC", b"\0\0\0\x18ftypheic\0\0\0\0mif1heic".to_vec(), Expect::Unsupported(Some("HEIF"))),
        case("JPEG XL codestream", vec![0xFF, 0x0A, 0xFA, 0x7F], Expect::Unsupported(Some("JPEG XL"))),
        case(
            "JPEG 2000",
            b"\0\0\0\x0cjP  \r\n\x87\n\0\0\0\x14ftypjp2 ".to_vec(),
            Expect::Unsupported(Some("JPEG 2000")),
        ),
        case("PSD", b"8BPS\0\x01\0\0\0\0\0\0".to_vec(), Expect::Unsupported(Some("PSD"))),
        case("ICO", vec![0, 0, 1, 0, 1, 0, 16, 16], Expect::Unsupported(Some("ICO"))),
        case("DDS", b"DDS |\0\0\0".to_vec(), Expect::Unsupported(Some("DDS"))),
        case("farbfeld", b"farbfeld\0\0\0\x01\0\0\0\x01".to_vec(), Expect::Unsupported(Some("farbfeld"))),
    ]
}

fn malformed_png_cases() -> Vec<Case> {
    let good = small_png();
    let mut bad_ihdr_crc = good.clone();
    bad_ihdr_crc[29] ^= 0x01;
    let mut bad_idat_crc = good.clone();
    let n = good.len();
    bad_idat_crc[n - 13] ^= 0x80; // last byte of the IDAT CRC (IEND is the last 12 bytes)
    let mut bad_idat_data = good.clone();
    bad_idat_data[45] ^= 0xFF; // inside the IDAT data, CRC no longer matches
    let mut cases = vec![
        case("PNG bad IHDR CRC", bad_ihdr_crc, Expect::Decode("PNG")),
        case("PNG bad IDAT CRC", bad_idat_crc, Expect::Decode("PNG")),
        case("PNG corrupt IDAT byte", bad_idat_data, Expect::Decode("PNG")),
        case("PNG bit depth 7", patch_ihdr(&good, 8, &[7]), Expect::Decode("PNG")),
        case("PNG colour type 5", patch_ihdr(&good, 9, &[5]), Expect::Decode("PNG")),
        case("PNG colour type 1", patch_ihdr(&good, 9, &[1]), Expect::Decode("PNG")),
        case("PNG RGB bit depth 4", patch_ihdr(&good, 8, &[4]), Expect::Decode("PNG")),
        case("PNG compression method 1", patch_ihdr(&good, 10, &[1]), Expect::Decode("PNG")),
        case("PNG interlace method 2", patch_ihdr(&good, 12, &[2]), Expect::Decode("PNG")),
        case("PNG palette without PLTE", png_raw(2, 1, 8, 3, &[], &[vec![0, 1]]), Expect::Decode("PNG")),
        case(
            "PNG IDAT shorter than the image",
            png_raw(4, 4, 8, 0, &[], &[vec![1, 2, 3, 4]]),
            Expect::Decode("PNG"),
        ),
        case(
            "PNG width 2^31 (invalid per spec)",
            patch_ihdr(&good, 0, &0x8000_0000u32.to_be_bytes()),
            Expect::DecodeOrTooLarge("PNG"),
        ),
    ];
    // Signature only, and signature + IHDR without IEND.
    cases.push(case("PNG signature only", good[..8].to_vec(), Expect::Decode("PNG")));
    cases.push(case("PNG without IDAT/IEND", good[..33].to_vec(), Expect::Decode("PNG")));
    cases
}

fn empty_image_cases() -> Vec<Case> {
    let good = small_png();
    let mut jpeg_zero_w = small_jpeg();
    let mut jpeg_zero_h = small_jpeg();
    if let Some(sof) = jpeg_zero_w.windows(2).position(|w| w == [0xFF, 0xC0]) {
        jpeg_zero_w[sof + 7..sof + 9].copy_from_slice(&[0, 0]);
        jpeg_zero_h[sof + 5..sof + 7].copy_from_slice(&[0, 0]);
    }
    vec![
        case("PNG width 0", patch_ihdr(&good, 0, &0u32.to_be_bytes()), Expect::Empty),
        case("PNG height 0", patch_ihdr(&good, 4, &0u32.to_be_bytes()), Expect::Empty),
        case("PNG 0x0", patch_ihdr(&patch_ihdr(&good, 0, &[0; 4]), 4, &[0; 4]), Expect::Empty),
        case("PGM 0x0", pnm("P5\n0 0\n255\n", &[]), Expect::Empty),
        case("PPM width 0", pnm("P6\n0 4\n255\n", &[]), Expect::Empty),
        case("PPM height 0", pnm("P6 4 0 255\n", &[]), Expect::Empty),
        case("PBM 0x0 ASCII", pnm("P1\n0 0\n", &[]), Expect::Empty),
        case(
            "PAM 0x0",
            pnm("P7\nWIDTH 0\nHEIGHT 0\nDEPTH 3\nMAXVAL 255\nTUPLTYPE RGB\nENDHDR\n", &[]),
            Expect::Empty,
        ),
        case("BMP width 0", bmp_with_dims(0, 8), Expect::Empty),
        case("BMP height 0", bmp_with_dims(8, 0), Expect::Empty),
        case("JPEG width 0", jpeg_zero_w, Expect::Empty),
        case("JPEG height 0", jpeg_zero_h, Expect::Empty),
    ]
}

/// An 83-byte PNG: IHDR says 60000 x 60000 RGB, IDAT holds 26 bytes of a zlib stream.
fn png_83_bytes_60000() -> Vec<u8> {
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    png_chunk(&mut out, b"IHDR", &ihdr(60000, 60000, 8, 2));
    let z = zlib_zeros(60000 * 60001 * 3);
    png_chunk(&mut out, b"IDAT", &z[..26]);
    png_chunk(&mut out, b"IEND", &[]);
    out
}

fn too_large_cases() -> Vec<Case> {
    let device = ImageLimits { max_width: 8192, max_height: 8192, max_alloc_bytes: 64 << 20 };
    let mut bomb_device = case(
        "zlib bomb 8192x8192 grey (64 MiB) under a 64 MiB device limit",
        png_zlib_bomb(8192, 8192),
        Expect::TooLarge(8192, 8192),
    );
    bomb_device.limits = device;
    let mut small = case("PNG 8x8 under 4x4 limits", small_png(), Expect::TooLarge(8, 8));
    small.limits = ImageLimits { max_width: 4, max_height: 4, max_alloc_bytes: 1 << 20 };
    let mut bytes_limit =
        case("PNG 8x8 under a 100-byte allocation limit", small_png(), Expect::TooLarge(8, 8));
    bytes_limit.limits = ImageLimits { max_width: 64, max_height: 64, max_alloc_bytes: 100 };
    vec![
        case("83-byte PNG claiming 60000x60000", png_83_bytes_60000(), Expect::TooLarge(60000, 60000)),
        case(
            "zlib bomb PNG 20000x20000 grey (400 MB)",
            png_zlib_bomb(20000, 20000),
            Expect::TooLarge(20000, 20000),
        ),
        bomb_device,
        small,
        bytes_limit,
        case("BMP claiming 60000x60000", bmp_with_dims(60000, 60000), Expect::TooLarge(60000, 60000)),
        case("BMP claiming 2^31 x 2^31", bmp_with_dims(1 << 31, 1 << 31), Expect::DecodeOrTooLarge("BMP")),
        case(
            "BMP claiming (2^31-1) x (2^31-1)",
            bmp_with_dims(i32::MAX as u32, i32::MAX as u32),
            Expect::DecodeOrTooLarge("BMP"),
        ),
        case(
            "PPM claiming 4e9 x 4e9",
            pnm("P6\n4000000000 4000000000\n255\n", &[0; 16]),
            Expect::DecodeOrTooLarge("PNM"),
        ),
        case(
            "PPM claiming 60000x60000",
            pnm("P6\n60000 60000\n255\n", &[0; 16]),
            Expect::TooLarge(60000, 60000),
        ),
        case(
            "PGM claiming 2^32 wide",
            pnm("P5\n4294967296 1\n255\n", &[0; 16]),
            Expect::DecodeOrTooLarge("PNM"),
        ),
        case(
            "PAM claiming 9000x9000",
            pnm("P7\nWIDTH 9000\nHEIGHT 9000\nDEPTH 1\nMAXVAL 255\nTUPLTYPE GRAYSCALE\nENDHDR\n", &[0; 16]),
            Expect::TooLarge(9000, 9000),
        ),
    ]
}

fn truncation_cases() -> Vec<Case> {
    let mut v = Vec::new();
    v.extend(prefix_cases("PNG", &small_png(), 8, "PNG"));
    v.extend(prefix_cases("JPEG", &small_jpeg(), 3, "JPEG"));
    v.extend(prefix_cases("BMP", &small_bmp(), 2, "BMP"));
    v.extend(prefix_cases("PPM", &small_ppm(), 3, "PNM"));
    v
}

fn corpus() -> Vec<(&'static str, Vec<Case>)> {
    vec![
        ("unrecognised", unrecognised_cases()),
        ("unsupported formats", unsupported_format_cases()),
        ("truncations", truncation_cases()),
        ("malformed PNG", malformed_png_cases()),
        ("empty images", empty_image_cases()),
        ("too large", too_large_cases()),
    ]
}

fn run_cases(cases: &[Case]) {
    for c in cases {
        check(&c.name, decode_image(&c.bytes, &c.limits), &c.expect);
    }
}

// ---------------------------------------------------------------------------------------------
// Item 36: unrecognised content
// ---------------------------------------------------------------------------------------------

#[test]
fn empty_text_and_bare_soi_are_unsupported_with_no_detected_format() {
    run_cases(&unrecognised_cases());
}

// ---------------------------------------------------------------------------------------------
// Item 37: truncation
// ---------------------------------------------------------------------------------------------

#[test]
fn every_prefix_of_a_small_png_is_a_typed_error() {
    let full = small_png();
    assert!(decode_image(&full, &ImageLimits::default()).is_ok());
    run_cases(&prefix_cases("PNG", &full, 8, "PNG"));
}

#[test]
fn every_prefix_of_a_small_jpeg_is_a_typed_error() {
    let full = small_jpeg();
    assert!(decode_image(&full, &ImageLimits::default()).is_ok());
    run_cases(&prefix_cases("JPEG", &full, 3, "JPEG"));
}

#[test]
fn every_prefix_of_a_progressive_style_jpeg_with_restart_markers_is_a_typed_error() {
    // A larger JPEG (several MCU rows) so cuts land in the middle of entropy-coded data.
    let full = encode_jpeg(64, 48, ExtendedColorType::Rgb8, &pattern(64, 48), 75);
    assert!(decode_image(&full, &ImageLimits::default()).is_ok());
    run_cases(&prefix_cases("JPEG 64x48", &full, 3, "JPEG"));
}

#[test]
fn every_prefix_of_a_small_bmp_and_binary_ppm_is_a_typed_error() {
    for (label, full, min, f) in [
        ("BMP", small_bmp(), 2, "BMP"),
        ("PPM", small_ppm(), 3, "PNM"),
        ("PGM16", pnm("P5 3 2 65535\n", &[7; 12]), 3, "PNM"),
    ] {
        assert!(decode_image(&full, &ImageLimits::default()).is_ok(), "{label} full file");
        run_cases(&prefix_cases(label, &full, min, f));
    }
}

#[test]
fn jpeg_with_bytes_after_eoi_is_accepted() {
    let mut j = small_jpeg();
    j.extend_from_slice(b"trailing garbage \xFF\x00\xFF");
    let img = decode_image(&j, &ImageLimits::default());
    assert!(img.is_ok(), "{img:?}");
}

// ---------------------------------------------------------------------------------------------
// Item 38: malformed PNG headers and checksums
// ---------------------------------------------------------------------------------------------

#[test]
fn png_bad_crc_bit_depth_7_colour_type_5_are_decode_errors() {
    run_cases(&malformed_png_cases());
}

#[test]
fn crc32_helper_matches_known_vectors() {
    assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
    assert_eq!(crc32(b"IEND"), 0xAE42_6082);
}

// ---------------------------------------------------------------------------------------------
// Item 39: zero dimensions
// ---------------------------------------------------------------------------------------------

#[test]
fn png_pnm_bmp_jpeg_with_zero_width_or_height_are_empty_image() {
    run_cases(&empty_image_cases());
}

// ---------------------------------------------------------------------------------------------
// Items 40–42: limits
// ---------------------------------------------------------------------------------------------

#[test]
fn png_of_83_bytes_claiming_60000_squared_is_too_large() {
    let p = png_83_bytes_60000();
    assert_eq!(p.len(), 83);
    check("83-byte PNG", decode_image(&p, &ImageLimits::default()), &Expect::TooLarge(60000, 60000));
}

#[test]
fn zlib_bomb_generator_makes_valid_pngs() {
    // The same generator as the bombs, at a size that may decode: all black, exact size.
    for (w, h) in [(1, 1), (300, 200), (1000, 3)] {
        let p = png_zlib_bomb(w, h);
        let img = decode_image(&p, &ImageLimits::default());
        let Ok(img) = img else { panic!("{w}x{h}: {img:?}") };
        assert_eq!((img.width, img.height, img.source_color), (w, h, SourceColor::Gray8));
        assert!(img.rgb.iter().all(|&v| v == 0));
    }
}

#[test]
fn zlib_bombs_are_too_large_under_limits() {
    let big = png_zlib_bomb(20000, 20000);
    assert!(big.len() < 400_000, "20000x20000 bomb is {} bytes", big.len());
    let device_bomb = png_zlib_bomb(8192, 8192);
    // RELIABILITY item 41: ~62 KB inflating to 64 MiB.
    assert!(device_bomb.len() < 70_000, "8192x8192 bomb is {} bytes", device_bomb.len());
    run_cases(&too_large_cases());
}

#[test]
fn bmp_claiming_2_pow_31_and_pnm_claiming_4e9_are_typed_errors() {
    let cases: Vec<Case> =
        too_large_cases().into_iter().filter(|c| c.name.contains("2^31") || c.name.contains("4e9")).collect();
    assert_eq!(cases.len(), 3);
    run_cases(&cases);
}

// ---------------------------------------------------------------------------------------------
// Item 43: recognised formats we do not decode
// ---------------------------------------------------------------------------------------------

#[test]
fn tiff_webp_gif_hdr_exr_magic_are_unsupported_with_detected_name() {
    run_cases(&unsupported_format_cases());
    assert_eq!(detect_format(b"II*\0"), DetectedFormat::Unsupported("TIFF"));
}

// ---------------------------------------------------------------------------------------------
// Item 44: float images
// ---------------------------------------------------------------------------------------------

#[test]
fn float_rgb_with_nan_or_inf_is_non_finite_input_and_finite_values_round() {
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let r = DecodedImage::from_rgb_f32(1, 1, ImageFormatName::Pnm, &[0.5, bad, 0.0]);
        assert!(matches!(r, Err(ImageError::NonFiniteInput)), "{bad}: {r:?}");
    }
    let r = DecodedImage::from_rgb_f32(2, 1, ImageFormatName::Pnm, &[0.0, 0.5, 1.0, -3.0, 2.0, 0.2]);
    let Ok(img) = r else { panic!("{r:?}") };
    assert_eq!(img.rgb, vec![0, 128, 255, 0, 255, 51]);
    assert_eq!(img.source_color, SourceColor::Rgb32F);
    let r = DecodedImage::from_rgb_f32(2, 1, ImageFormatName::Pnm, &[0.0; 5]);
    assert!(matches!(r, Err(ImageError::InvalidSize { .. })), "{r:?}");
}

// ---------------------------------------------------------------------------------------------
// Item 45: colour policy golden values
// ---------------------------------------------------------------------------------------------

fn decode_ok(name: &str, bytes: &[u8]) -> DecodedImage {
    match decode_image(bytes, &ImageLimits::default()) {
        Ok(img) => img,
        Err(e) => panic!("{name}: {e}"),
    }
}

fn be16(v: &[u16]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_be_bytes()).collect()
}

#[test]
fn gray8_png_is_replicated_to_rgb() {
    let img = decode_ok("gray8", &encode_png(3, 1, ExtendedColorType::L8, &[0, 200, 255]));
    assert_eq!(
        (img.width, img.height, img.format, img.source_color),
        (3, 1, ImageFormatName::Png, SourceColor::Gray8)
    );
    assert_eq!(img.rgb, vec![0, 0, 0, 200, 200, 200, 255, 255, 255]);
}

#[test]
fn gray16_png_is_scaled_by_round_v_over_257() {
    let vals = [0u16, 65535, 32896, 128, 129, 1000, 257, 385];
    let img = decode_ok("gray16", &png_raw(8, 1, 16, 0, &[], &[be16(&vals)]));
    assert_eq!(img.source_color, SourceColor::Gray16);
    // 32896/257 = 128; 128/257 = 0.498; 129/257 = 0.502; 1000/257 = 3.89; 385/257 = 1.498.
    let want = [0u8, 255, 128, 0, 1, 4, 1, 1];
    let got: Vec<u8> = img
        .rgb
        .chunks(3)
        .map(|p| {
            assert!(p[0] == p[1] && p[1] == p[2]);
            p[0]
        })
        .collect();
    assert_eq!(got, want);
    // Same through image's own encoder (native-endian input).
    let img2 =
        decode_ok("gray16 enc", &encode_png(8, 1, ExtendedColorType::L16, bytemuck::cast_slice(&vals)));
    assert_eq!(img2.rgb, img.rgb);
}

#[test]
fn graya8_png_drops_alpha_without_compositing() {
    let img = decode_ok("graya8", &encode_png(3, 1, ExtendedColorType::La8, &[10, 0, 20, 255, 30, 128]));
    assert_eq!(img.source_color, SourceColor::GrayA8);
    assert!(img.source_color.has_alpha());
    assert_eq!(img.rgb, vec![10, 10, 10, 20, 20, 20, 30, 30, 30]);
}

#[test]
fn graya16_png_drops_alpha_and_scales() {
    let img = decode_ok("graya16", &png_raw(2, 1, 16, 4, &[], &[be16(&[65535, 0, 32896, 65535])]));
    assert_eq!(img.source_color, SourceColor::GrayA16);
    assert_eq!(img.rgb, vec![255, 255, 255, 128, 128, 128]);
}

#[test]
fn rgb16_png_is_scaled_per_channel() {
    let img = decode_ok("rgb16", &png_raw(2, 1, 16, 2, &[], &[be16(&[65535, 0, 32896, 129, 128, 1000])]));
    assert_eq!(img.source_color, SourceColor::Rgb16);
    assert_eq!(img.rgb, vec![255, 0, 128, 1, 0, 4]);
}

#[test]
fn rgba8_png_with_alpha_0_and_255_keeps_stored_colour() {
    let data = [255, 0, 0, 0, 0, 255, 0, 255, 1, 2, 3, 128, 0, 0, 0, 0];
    let img = decode_ok("rgba8", &encode_png(4, 1, ExtendedColorType::Rgba8, &data));
    assert_eq!(img.source_color, SourceColor::Rgba8);
    // Fully transparent red stays red (no compositing on black or white).
    assert_eq!(img.rgb, vec![255, 0, 0, 0, 255, 0, 1, 2, 3, 0, 0, 0]);
}

#[test]
fn rgba16_png_drops_alpha_and_scales() {
    let img = decode_ok("rgba16", &png_raw(1, 1, 16, 6, &[], &[be16(&[65535, 32896, 0, 0])]));
    assert_eq!(img.source_color, SourceColor::Rgba16);
    assert_eq!(img.rgb, vec![255, 128, 0]);
}

#[test]
fn palette_png_with_trns_expands_and_drops_alpha() {
    let plte = vec![10, 20, 30, 40, 50, 60];
    let img = decode_ok(
        "palette",
        &png_raw(2, 1, 8, 3, &[(b"PLTE", plte.clone()), (b"tRNS", vec![0])], &[vec![0, 1]]),
    );
    assert_eq!(img.rgb, vec![10, 20, 30, 40, 50, 60]);
    assert!(img.source_color.has_alpha());
    let img = decode_ok("palette 2-bit", &png_raw(3, 1, 2, 3, &[(b"PLTE", plte)], &[vec![0b0001_0000]]));
    assert_eq!(img.source_color, SourceColor::Rgb8);
    assert_eq!(img.rgb, vec![10, 20, 30, 40, 50, 60, 10, 20, 30]);
}

#[test]
fn one_bit_grey_png_expands_to_0_and_255() {
    let img = decode_ok("gray1", &png_raw(4, 1, 1, 0, &[], &[vec![0b1010_0000]]));
    assert_eq!(img.source_color, SourceColor::Gray8);
    assert_eq!(img.rgb, vec![255, 255, 255, 0, 0, 0, 255, 255, 255, 0, 0, 0]);
}

#[test]
fn bmp_rgb8_rgba8_and_gray_golden_values() {
    let rgb = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12];
    let img = decode_ok("bmp rgb", &encode_bmp(2, 2, ExtendedColorType::Rgb8, &rgb));
    assert_eq!((img.format, img.rgb.as_slice()), (ImageFormatName::Bmp, &rgb[..]));
    let rgba = [255, 0, 0, 0, 0, 255, 0, 255];
    let img = decode_ok("bmp rgba", &encode_bmp(2, 1, ExtendedColorType::Rgba8, &rgba));
    assert_eq!(img.rgb, vec![255, 0, 0, 0, 255, 0]);
    let img = decode_ok("bmp gray", &encode_bmp(3, 1, ExtendedColorType::L8, &[0, 77, 255]));
    assert_eq!(img.rgb, vec![0, 0, 0, 77, 77, 77, 255, 255, 255]);
}

#[test]
fn pnm_variants_golden_values() {
    let img = decode_ok("P5", &pnm("P5\n2 1\n255\n", &[9, 250]));
    assert_eq!((img.format, img.source_color), (ImageFormatName::Pnm, SourceColor::Gray8));
    assert_eq!(img.rgb, vec![9, 9, 9, 250, 250, 250]);
    let img = decode_ok("P5 16-bit", &pnm("P5 3 1 65535\n", &be16(&[65535, 32896, 129])));
    assert_eq!(img.source_color, SourceColor::Gray16);
    assert_eq!(img.rgb, vec![255, 255, 255, 128, 128, 128, 1, 1, 1]);
    let img = decode_ok("P6", &pnm("P6\n1 1\n255\n", &[1, 2, 3]));
    assert_eq!(img.rgb, vec![1, 2, 3]);
    // PBM: 1 is black.
    let img = decode_ok("P1", &pnm("P1\n3 1\n1 0 1\n", &[]));
    assert_eq!(img.rgb, vec![0, 0, 0, 255, 255, 255, 0, 0, 0]);
    // maxval 100 is stretched by the decoder to 255: 50 → round(127.5) = 128.
    let img = decode_ok("P2 maxval 100", &pnm("P2\n2 1\n100\n50 100\n", &[]));
    assert_eq!(img.rgb, vec![128, 128, 128, 255, 255, 255]);
    let img = decode_ok(
        "P7 grey+alpha",
        &pnm(
            "P7\nWIDTH 2\nHEIGHT 1\nDEPTH 2\nMAXVAL 255\nTUPLTYPE GRAYSCALE_ALPHA\nENDHDR\n",
            &[40, 0, 60, 255],
        ),
    );
    assert_eq!(img.source_color, SourceColor::GrayA8);
    assert_eq!(img.rgb, vec![40, 40, 40, 60, 60, 60]);
}

#[test]
fn jpeg_constant_colour_and_grey_decode_close_to_source() {
    let w = 16;
    let data: Vec<u8> = (0..w * w).flat_map(|_| [200u8, 100, 50]).collect();
    let img = decode_ok("jpeg rgb", &encode_jpeg(w, w, ExtendedColorType::Rgb8, &data, 95));
    assert_eq!((img.format, img.source_color), (ImageFormatName::Jpeg, SourceColor::Rgb8));
    for p in img.rgb.chunks(3) {
        for (got, want) in p.iter().zip([200u8, 100, 50]) {
            assert!(got.abs_diff(want) <= 3, "{p:?}");
        }
    }
    let grey = vec![90u8; (w * w) as usize];
    let img = decode_ok("jpeg grey", &encode_jpeg(w, w, ExtendedColorType::L8, &grey, 95));
    assert_eq!(img.source_color, SourceColor::Gray8);
    assert!(img.rgb.chunks(3).all(|p| p[0] == p[1] && p[1] == p[2] && p[0].abs_diff(90) <= 2));
}

#[test]
fn one_by_one_image_is_accepted_and_resizes_to_a_constant() {
    let img = decode_ok("1x1", &encode_png(1, 1, ExtendedColorType::Rgb8, &[255, 0, 51]));
    let t = preprocess(&img, 224, 224, Normalization::ZeroOne);
    let Ok(t) = t else { panic!("{t:?}") };
    assert_eq!(t.len(), 3 * 224 * 224);
    let plane = 224 * 224;
    assert!(t[..plane].iter().all(|&v| v == 1.0));
    assert!(t[plane..2 * plane].iter().all(|&v| v == 0.0));
    assert!(t[2 * plane..].iter().all(|&v| v == 51.0 / 255.0));
}

#[test]
fn thin_1x4096_and_4096x1_images_crop_to_their_centre_pixel() {
    // Value at index i is i % 256; the centre crop of a 1 x 4096 image is pixel (4096-1)/2 = 2047.
    let line: Vec<u8> = (0..4096u32).map(|i| (i % 256) as u8).collect();
    for (w, h) in [(1u32, 4096u32), (4096, 1)] {
        let img = decode_ok("thin", &encode_png(w, h, ExtendedColorType::L8, &line));
        assert_eq!((img.width, img.height), (w, h));
        let t = preprocess(&img, 4, 3, Normalization::ZeroOne);
        let Ok(t) = t else { panic!("{t:?}") };
        assert_eq!(t.len(), 3 * 4 * 3);
        assert!(t.iter().all(|&v| v == 255.0 / 255.0), "{w}x{h}: {t:?}");
    }
}

// ---------------------------------------------------------------------------------------------
// Item 46: format from content, not name
// ---------------------------------------------------------------------------------------------

struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> TempDir {
        let p = std::env::temp_dir().join(format!("stairnet-image-input-{}-{tag}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        let made = std::fs::create_dir_all(&p);
        assert!(made.is_ok(), "{made:?}");
        TempDir(p)
    }
    fn write(&self, name: &str, bytes: &[u8]) -> PathBuf {
        let p = self.0.join(name);
        let r = std::fs::write(&p, bytes);
        assert!(r.is_ok(), "{r:?}");
        p
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

#[test]
fn png_bytes_named_jpg_are_decoded_by_content() {
    let dir = TempDir::new("content");
    let cases: [(&str, Vec<u8>, ImageFormatName); 4] = [
        ("stairs.jpg", small_png(), ImageFormatName::Png),
        ("stairs.png", small_jpeg(), ImageFormatName::Jpeg),
        ("stairs.ppm", small_bmp(), ImageFormatName::Bmp),
        ("no_extension", small_ppm(), ImageFormatName::Pnm),
    ];
    for (name, bytes, want) in cases {
        let path = dir.write(name, &bytes);
        let r = read_image(&path, &ImageLimits::default());
        let Ok(img) = r else { panic!("{name}: {r:?}") };
        assert_eq!(img.format, want, "{name}");
        assert_eq!(img.format.name(), want.name());
        let direct = decode_ok(name, &bytes);
        assert_eq!(img, direct);
    }
    let text = dir.write("photo.jpg", b"not an image");
    check("text named .jpg", read_image(&text, &ImageLimits::default()), &Expect::Unsupported(None));
}

#[test]
fn missing_file_and_directory_are_io_errors_naming_the_path() {
    let dir = TempDir::new("io");
    let missing = dir.0.join("does-not-exist.png");
    let r = read_image(&missing, &ImageLimits::default());
    match &r {
        Err(e @ ImageError::Io { path, .. }) => {
            assert!(path.contains("does-not-exist.png"));
            assert!(e.to_string().contains("does-not-exist.png"));
        }
        other => panic!("{other:?}"),
    }
    let r = read_image(&dir.0, &ImageLimits::default());
    assert!(matches!(r, Err(ImageError::Io { .. })), "{r:?}");
}

#[test]
fn file_larger_than_the_allocation_limit_is_refused_before_reading_it_whole() {
    let dir = TempDir::new("big");
    let p = dir.write("big.png", &vec![0u8; 4096]);
    let limits = ImageLimits { max_width: 64, max_height: 64, max_alloc_bytes: 1000 };
    check("big file", read_image(&p, &limits), &Expect::TooLarge(0, 0));
}

// ---------------------------------------------------------------------------------------------
// Preprocessing: crop, resize, normalisation
// ---------------------------------------------------------------------------------------------

/// An RGB image whose channel c at (x, y) is f(c, x, y).
fn synth(w: u32, h: u32, f: impl Fn(usize, u32, u32) -> u8) -> DecodedImage {
    let mut rgb = Vec::new();
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                rgb.push(f(c, x, y));
            }
        }
    }
    match DecodedImage::from_rgb8(w, h, ImageFormatName::Png, rgb) {
        Ok(img) => img,
        Err(e) => panic!("{e}"),
    }
}

fn pre(img: &DecodedImage, h: usize, w: usize, n: Normalization) -> Vec<f32> {
    match preprocess(img, h, w, n) {
        Ok(t) => t,
        Err(e) => panic!("{e}"),
    }
}

/// Channel 0 of a CHW tensor in 0..255 units (ZeroOne * 255).
fn plane255(t: &[f32], c: usize, h: usize, w: usize) -> Vec<f32> {
    t[c * h * w..(c + 1) * h * w].iter().map(|v| v * 255.0).collect()
}

fn assert_close(got: &[f32], want: &[f32], tol: f32, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!((g - w).abs() <= tol, "{what}[{i}]: got {g}, want {w}\n got {got:?}\nwant {want:?}");
    }
}

#[test]
fn identity_size_preprocess_is_exact() {
    let img = synth(5, 5, |c, x, y| (c as u32 * 50 + x * 7 + y * 31) as u8);
    let t = pre(&img, 5, 5, Normalization::ZeroOne);
    for c in 0..3 {
        for y in 0..5u32 {
            for x in 0..5u32 {
                let want = f32::from((c as u32 * 50 + x * 7 + y * 31) as u8) / 255.0;
                assert_eq!(t[c * 25 + (y * 5 + x) as usize], want);
            }
        }
    }
}

#[test]
fn upscale_2x2_to_4x4_is_bilinear_align_corners_false() {
    // R channel [[0, 100], [200, 40]].
    let vals = [[0u8, 100], [200, 40]];
    let img = synth(2, 2, |c, x, y| if c == 0 { vals[y as usize][x as usize] } else { 0 });
    let t = pre(&img, 4, 4, Normalization::ZeroOne);
    #[rustfmt::skip]
    let want = [
        0.0, 25.0, 75.0, 100.0,
        50.0, 58.75, 76.25, 85.0,
        150.0, 126.25, 78.75, 55.0,
        200.0, 160.0, 80.0, 40.0,
    ];
    assert_close(&plane255(&t, 0, 4, 4), &want, 1e-4, "2x2->4x4");
}

#[test]
fn downscale_4x4_to_2x2_is_antialiased_triangle() {
    // R = 10 * x, G = 10 * y, B = 77. Triangle weights with support 2: [3/7, 3/7, 1/7] on
    // inputs 0..3 and [1/7, 3/7, 3/7] on inputs 1..4 → 50/7 and 160/7 (non-antialiased bilinear
    // would give 5 and 25).
    let img = synth(4, 4, |c, x, y| match c {
        0 => (10 * x) as u8,
        1 => (10 * y) as u8,
        _ => 77,
    });
    let t = pre(&img, 2, 2, Normalization::ZeroOne);
    let (a, b) = (50.0 / 7.0, 160.0 / 7.0);
    assert_close(&plane255(&t, 0, 2, 2), &[a, b, a, b], 1e-4, "R");
    assert_close(&plane255(&t, 1, 2, 2), &[a, a, b, b], 1e-4, "G");
    assert_close(&plane255(&t, 2, 2, 2), &[77.0; 4], 1e-4, "B");
}

/// PIL 13.0 reference: `Image.fromarray(channel.astype(float32), "F").crop((1, 0, 6, 5))
/// .resize((8, 3), Image.BILINEAR)` per channel, printed to 4 decimals. Input is the 7x5
/// `pattern()`; the 5x5 crop is downscaled to 3 rows and upscaled to 8 columns at once.
#[rustfmt::skip]
const PIL_7X5_TO_3X8: [f64; 72] = [
    165.2857, 171.5982, 178.3750, 164.9821, 162.7946, 171.8125, 160.6607, 151.2857,
    128.7778, 133.3472, 138.1320, 127.2292, 125.0417, 131.5695, 122.4097, 114.7778,
    88.2857, 94.5982, 101.3750, 87.9821, 85.7946, 94.8125, 83.6607, 74.2857,
    94.7143, 85.3393, 74.1875, 83.2054, 81.0179, 67.6250, 134.9107, 188.2857,
    110.0000, 138.9722, 171.6458, 125.8819, 123.6944, 165.0833, 159.4097, 151.7778,
    125.2857, 131.5982, 138.3750, 124.9821, 122.7946, 131.8125, 120.6607, 111.2857,
    131.7143, 122.3393, 111.1875, 120.2054, 118.0179, 104.6250, 111.4018, 117.7143,
    147.0000, 114.9653, 77.9167, 119.3056, 117.1181, 71.3542, 104.0278, 133.0000,
    162.2857, 168.5982, 175.3750, 161.9821, 159.7946, 168.8125, 157.6607, 148.2857,
];

#[test]
fn resize_matches_pil_bilinear_reference_for_mixed_up_and_down_scaling() {
    let img = match DecodedImage::from_rgb8(7, 5, ImageFormatName::Png, pattern(7, 5)) {
        Ok(i) => i,
        Err(e) => panic!("{e}"),
    };
    let t = pre(&img, 3, 8, Normalization::ZeroOne);
    let got: Vec<f32> = t.iter().map(|v| v * 255.0).collect();
    let want: Vec<f32> = PIL_7X5_TO_3X8.iter().map(|&v| v as f32).collect();
    assert_close(&got, &want, 1e-3, "PIL reference");
}

#[test]
fn centre_crop_of_wide_and_tall_images_takes_the_middle_square() {
    // 6x2: columns 2 and 3 are the centre square; the rest is 255.
    let wide = synth(6, 2, |_, x, y| if x == 2 || x == 3 { (x * 10 + y) as u8 } else { 255 });
    let t = pre(&wide, 2, 2, Normalization::ZeroOne);
    assert_close(&plane255(&t, 0, 2, 2), &[20.0, 30.0, 21.0, 31.0], 1e-4, "wide");
    // 3x6: side 3, rows 1..4 ((6 - 3) / 2 = 1).
    let tall = synth(3, 6, |_, x, y| if (1..4).contains(&y) { (x + 10 * y) as u8 } else { 255 });
    let t = pre(&tall, 3, 3, Normalization::ZeroOne);
    assert_close(
        &plane255(&t, 0, 3, 3),
        &[10.0, 11.0, 12.0, 20.0, 21.0, 22.0, 30.0, 31.0, 32.0],
        1e-4,
        "tall",
    );
    // Odd leftover: 5x2 → side 2, x0 = (5 - 2) / 2 = 1 (rounded down).
    let odd = synth(5, 2, |_, x, _| (x * 10) as u8);
    let t = pre(&odd, 2, 2, Normalization::ZeroOne);
    assert_close(&plane255(&t, 0, 2, 2), &[10.0, 20.0, 10.0, 20.0], 1e-4, "odd");
}

#[test]
fn non_square_output_and_large_downscale_stay_in_range_and_preserve_constants() {
    let img = synth(640, 480, |c, _, _| [12u8, 130, 250][c]);
    let t = pre(&img, 7, 11, Normalization::ZeroOne);
    assert_eq!(t.len(), 3 * 7 * 11);
    for c in 0..3 {
        let want = f32::from([12u8, 130, 250][c]);
        assert_close(&plane255(&t, c, 7, 11), &vec![want; 77], 2e-3, "constant");
    }
    let noisy = synth(1000, 700, |c, x, y| ((x * 13 + y * 7 + c as u32 * 101) % 256) as u8);
    let t = pre(&noisy, 224, 224, Normalization::ZeroOne);
    assert!(t.iter().all(|v| (0.0..=1.0 + 1e-6).contains(v)));
}

#[test]
fn normalizations_map_0_and_255_to_documented_values() {
    // 2x2 at identity size: column 0 is 0, column 1 is 255.
    let img = synth(2, 2, |_, x, _| if x == 0 { 0 } else { 255 });
    let t = pre(&img, 2, 2, Normalization::IMAGENET);
    let (mean, std) = ([0.485f32, 0.456, 0.406], [0.229f32, 0.224, 0.225]);
    for c in 0..3 {
        let lo = (0.0 - mean[c]) / std[c];
        let hi = (1.0 - mean[c]) / std[c];
        assert_eq!(&t[c * 4..c * 4 + 4], &[lo, hi, lo, hi]);
    }
    assert!((t[0] - -2.117_904).abs() < 1e-5 && (t[1] - 2.248_908_3).abs() < 1e-5);
    let t = pre(&img, 2, 2, Normalization::SymmetricUnit);
    assert_eq!(t, [-1.0, 1.0].repeat(6));
    let t = pre(&img, 2, 2, Normalization::ZeroOne);
    assert_eq!(t, [0.0, 1.0].repeat(6));
    let mid = synth(1, 1, |_, _, _| 51);
    let t = pre(&mid, 1, 1, Normalization::SymmetricUnit);
    assert_eq!(t, vec![51.0 / 127.5 - 1.0; 3]);
}

#[test]
fn normalization_names_round_trip() {
    for n in [Normalization::IMAGENET, Normalization::SymmetricUnit, Normalization::ZeroOne] {
        assert_eq!(Normalization::from_name(n.name()), Some(n));
    }
    assert_eq!(Normalization::from_name("unit"), Some(Normalization::ZeroOne));
    assert_eq!(Normalization::from_name("ImageNet"), Some(Normalization::IMAGENET));
    assert_eq!(Normalization::from_name("bgr"), None);
    let custom = Normalization::MeanStd { mean: [0.0; 3], std: [1.0; 3] };
    assert_eq!(custom.name(), "mean_std");
}

#[test]
fn invalid_sizes_buffers_and_normalizations_are_typed_errors() {
    let img = synth(4, 4, |_, _, _| 1);
    for (h, w) in [(0, 4), (4, 0), (0, 0), (1 << 17, 1)] {
        let r = preprocess(&img, h, w, Normalization::ZeroOne);
        assert!(matches!(r, Err(ImageError::InvalidSize { .. })), "{h}x{w}: {r:?}");
    }
    let mut broken = img.clone();
    broken.rgb.pop();
    let r = preprocess(&broken, 2, 2, Normalization::ZeroOne);
    assert!(matches!(r, Err(ImageError::InvalidSize { .. })), "{r:?}");
    let mut empty = img.clone();
    empty.width = 0;
    let r = preprocess(&empty, 2, 2, Normalization::ZeroOne);
    assert!(matches!(r, Err(ImageError::EmptyImage { width: 0, height: 4 })), "{r:?}");
    for bad in [
        Normalization::MeanStd { mean: [0.5; 3], std: [0.2, 0.0, 0.2] },
        Normalization::MeanStd { mean: [f32::NAN, 0.5, 0.5], std: [0.2; 3] },
    ] {
        let r = preprocess(&img, 2, 2, bad);
        assert!(matches!(r, Err(ImageError::InvalidSize { .. })), "{r:?}");
    }
    let r = DecodedImage::from_rgb8(2, 2, ImageFormatName::Png, vec![0; 11]);
    assert!(matches!(r, Err(ImageError::InvalidSize { .. })), "{r:?}");
}

#[test]
fn load_batch_concatenates_in_order_and_names_the_failing_file() {
    let dir = TempDir::new("batch");
    let a = dir.write("a.png", &small_png());
    let b = dir.write("b.jpg", &small_bmp());
    let norm = Normalization::IMAGENET;
    let limits = ImageLimits::default();
    let r = load_batch(&[a.as_path(), b.as_path(), a.as_path()], 8, 6, norm, &limits);
    let Ok(batch) = r else { panic!("{r:?}") };
    let one = |p: &Path| match read_image(p, &limits).and_then(|i| preprocess(&i, 8, 6, norm)) {
        Ok(t) => t,
        Err(e) => panic!("{e}"),
    };
    let mut want = one(&a);
    want.extend(one(&b));
    want.extend(one(&a));
    assert_eq!(batch, want);

    let bad = dir.write("bad.png", b"GIF89a....");
    let r = load_batch(&[a.as_path(), bad.as_path()], 8, 6, norm, &limits);
    match &r {
        Err(e @ ImageError::InFile { index: 1, path, .. }) => {
            assert!(path.ends_with("bad.png"));
            assert!(
                matches!(e.root(), ImageError::UnsupportedImageFormat { detected: Some(n) } if n == "GIF")
            );
            let msg = e.to_string();
            assert!(msg.contains("bad.png") && msg.contains("GIF") && !msg.contains('\n'), "{msg}");
            assert!(std::error::Error::source(e).is_some());
        }
        other => panic!("{other:?}"),
    }
    let missing = dir.0.join("missing.bmp");
    let r = load_batch(&[missing.as_path()], 8, 6, norm, &limits);
    assert!(matches!(r.as_ref().map_err(|e| e.root()), Err(ImageError::Io { .. })), "{r:?}");
    let r = load_batch(&[], 8, 6, norm, &limits);
    assert!(matches!(r, Err(ImageError::InvalidSize { .. })), "{r:?}");
}

// ---------------------------------------------------------------------------------------------
// No panics on arbitrary input
// ---------------------------------------------------------------------------------------------

const SIGNATURE_PREFIXES: &[&[u8]] = &[
    b"\x89PNG\r\n\x1a\n",
    b"\x89PNG\r\n\x1a\n\0\0\0\x0dIHDR",
    &[0xFF, 0xD8, 0xFF],
    &[0xFF, 0xD8, 0xFF, 0xE0],
    &[0xFF, 0xD8, 0xFF, 0xDB],
    b"BM",
    b"P1 ",
    b"P2 ",
    b"P3 ",
    b"P4 ",
    b"P5 ",
    b"P6 ",
    b"P7\n",
];

fn decode_must_not_panic(bytes: &[u8]) {
    let limits = small_limits();
    let r = decode_image(bytes, &limits);
    match r {
        Ok(img) => {
            assert!(img.width > 0 && img.height > 0);
            assert!(img.width <= limits.max_width && img.height <= limits.max_height);
            assert_eq!(img.rgb.len(), 3 * img.width as usize * img.height as usize);
            let t = preprocess(&img, 5, 7, Normalization::IMAGENET);
            assert!(matches!(&t, Ok(v) if v.len() == 105 && v.iter().all(|x| x.is_finite())), "{t:?}");
        }
        Err(e) => {
            let msg = e.to_string();
            assert!(!msg.is_empty() && !msg.contains('\n'), "{msg:?}");
        }
    }
}

fn valid_files() -> Vec<Vec<u8>> {
    vec![
        small_png(),
        small_jpeg(),
        small_bmp(),
        small_ppm(),
        encode_png(5, 3, ExtendedColorType::La16, &[7u8; 5 * 3 * 4]),
        png_raw(3, 1, 2, 3, &[(b"PLTE", vec![1, 2, 3, 4, 5, 6])], &[vec![0b0001_0000]]),
        encode_jpeg(9, 17, ExtendedColorType::L8, &[99u8; 9 * 17], 50),
        encode_bmp(3, 5, ExtendedColorType::Rgba8, &[200u8; 3 * 5 * 4]),
        pnm("P3\n2 1\n255\n1 2 3 4 5 6\n", &[]),
        pnm("P4\n9 2\n", &[0xAA, 0x80, 0x55, 0x00]),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    #[test]
    fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        decode_must_not_panic(&bytes);
    }

    #[test]
    fn random_bytes_behind_a_valid_signature_never_panic(
        sig in 0..SIGNATURE_PREFIXES.len(),
        tail in proptest::collection::vec(any::<u8>(), 0..512),
    ) {
        let mut bytes = SIGNATURE_PREFIXES[sig].to_vec();
        bytes.extend_from_slice(&tail);
        decode_must_not_panic(&bytes);
    }

    #[test]
    fn mutated_valid_files_never_panic(
        which in 0..10usize,
        edits in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>(), 0..4u8), 1..6),
        cut in any::<prop::sample::Index>(),
        do_cut in any::<bool>(),
    ) {
        let mut bytes = valid_files().swap_remove(which);
        for (at, val, kind) in edits {
            let i = at.index(bytes.len());
            match kind {
                0 => bytes[i] = val,
                1 => bytes[i] ^= 1 << (val % 8),
                2 => bytes.insert(i, val),
                _ => { bytes.remove(i); }
            }
            if bytes.is_empty() { break; }
        }
        if do_cut && !bytes.is_empty() {
            let n = cut.index(bytes.len());
            bytes.truncate(n);
        }
        decode_must_not_panic(&bytes);
    }
}

// ---------------------------------------------------------------------------------------------
// Summary
// ---------------------------------------------------------------------------------------------

#[test]
fn bad_input_corpus_summary_counts_every_case_and_all_give_the_expected_typed_error() {
    let corpus = corpus();
    let mut total = 0;
    let mut counts = Vec::new();
    for (group, cases) in &corpus {
        run_cases(cases);
        counts.push((*group, cases.len()));
        total += cases.len();
    }
    let png = small_png().len();
    let jpeg = small_jpeg().len();
    let bmp = small_bmp().len();
    let ppm = small_ppm().len();
    eprintln!("image_input bad-input corpus: {counts:?}, total {total}");
    assert_eq!(
        counts,
        vec![
            ("unrecognised", 7),
            ("unsupported formats", 17),
            ("truncations", png + jpeg + bmp + ppm),
            ("malformed PNG", 14),
            ("empty images", 12),
            ("too large", 12),
        ]
    );
    assert_eq!(total, 62 + png + jpeg + bmp + ppm);
    assert!(total > 1000, "corpus has only {total} cases");
}

#[test]
fn display_of_every_error_variant_is_one_line_and_names_what_failed() {
    let inner = ImageError::Decode { format: "PNG".into(), message: "CRC error\nin IDAT".into() };
    let cases: Vec<(ImageError, &[&str])> = vec![
        (
            ImageError::Io { path: "/x/a.png".into(), message: "No such file".into() },
            &["/x/a.png", "No such file"],
        ),
        (
            ImageError::UnsupportedImageFormat { detected: Some("TIFF".into()) },
            &["TIFF", "PNG, JPEG, BMP, PNM"],
        ),
        (ImageError::UnsupportedImageFormat { detected: None }, &["unrecognised"]),
        (
            ImageError::Decode { format: "JPEG".into(), message: "bad huffman".into() },
            &["JPEG", "bad huffman"],
        ),
        (ImageError::EmptyImage { width: 0, height: 7 }, &["0x7"]),
        (
            ImageError::ImageTooLarge { width: 60000, height: 60000, limit: "max 8192x8192".into() },
            &["60000x60000", "8192"],
        ),
        (ImageError::ImageTooLarge { width: 0, height: 0, limit: "file too big".into() }, &["file too big"]),
        (ImageError::NonFiniteInput, &["NaN"]),
        (ImageError::InvalidSize { reason: "output size 0x4".into() }, &["0x4"]),
        (
            ImageError::InFile { index: 3, path: "b.jpg".into(), source: Box::new(inner) },
            &["3", "b.jpg", "PNG", "CRC error in IDAT"],
        ),
    ];
    for (e, needles) in cases {
        let msg = e.to_string();
        assert!(!msg.contains('\n'), "{msg:?}");
        for n in needles {
            assert!(msg.contains(n), "{msg:?} lacks {n:?}");
        }
    }
}
