//! RELIABILITY items 40–42, measured: refusing an oversized header or a zlib bomb must not
//! allocate its pixels. This is its own test binary (one test, so one thread) and reads the
//! process's peak resident set (`VmHWM` in `/proc/self/status`, Linux) before and after.

/// CRC-32 as PNG uses it.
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

fn png_chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    let mut crc_input = kind.to_vec();
    crc_input.extend_from_slice(data);
    out.extend_from_slice(&crc_input);
    out.extend_from_slice(&crc32(&crc_input).to_be_bytes());
}

// Same generator as in `image_input.rs` (each test file is its own crate).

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

fn png_zlib_bomb(w: u32, h: u32) -> Vec<u8> {
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&w.to_be_bytes());
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[8, 0, 0, 0, 0]);
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    png_chunk(&mut out, b"IHDR", &ihdr);
    png_chunk(&mut out, b"IDAT", &zlib_zeros(u64::from(h) * (1 + u64::from(w))));
    png_chunk(&mut out, b"IEND", &[]);
    out
}

#[cfg(target_os = "linux")]
fn peak_rss_kib() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let line = status.lines().find(|l| l.starts_with("VmHWM:"));
    let kib = line.and_then(|l| l.split_whitespace().nth(1)).and_then(|v| v.parse().ok());
    assert!(kib.is_some(), "no VmHWM in /proc/self/status");
    kib.unwrap_or(0)
}

#[cfg(target_os = "linux")]
#[test]
fn refusing_bombs_and_huge_headers_does_not_allocate_their_pixels_but_a_real_decode_does() {
    use stairnet_engine::image_input::{decode_image, ImageError, ImageLimits};

    let bomb_400mb = png_zlib_bomb(20000, 20000);
    let bomb_64mib = png_zlib_bomb(8192, 8192);
    let control = png_zlib_bomb(2048, 2048);
    let bmp_huge = {
        let mut b = vec![0u8; 54];
        b[..2].copy_from_slice(b"BM");
        b[2..6].copy_from_slice(&54u32.to_le_bytes());
        b[10..14].copy_from_slice(&54u32.to_le_bytes());
        b[14..18].copy_from_slice(&40u32.to_le_bytes());
        b[18..22].copy_from_slice(&60000u32.to_le_bytes());
        b[22..26].copy_from_slice(&60000u32.to_le_bytes());
        b[26..28].copy_from_slice(&1u16.to_le_bytes());
        b[28..30].copy_from_slice(&24u16.to_le_bytes());
        b
    };
    let ppm_huge = b"P6\n60000 60000\n255\n\0\0\0".to_vec();
    let device = ImageLimits { max_width: 8192, max_height: 8192, max_alloc_bytes: 64 << 20 };

    let before = peak_rss_kib();
    for (name, bytes, limits) in [
        ("400 MB bomb", &bomb_400mb, ImageLimits::default()),
        ("64 MiB bomb under device limit", &bomb_64mib, device),
        ("BMP 60000x60000", &bmp_huge, ImageLimits::default()),
        ("PPM 60000x60000", &ppm_huge, ImageLimits::default()),
    ] {
        let r = decode_image(bytes, &limits);
        assert!(matches!(r, Err(ImageError::ImageTooLarge { .. })), "{name}: {r:?}");
    }
    let after_refusals = peak_rss_kib();
    assert!(
        after_refusals.saturating_sub(before) < 8 * 1024,
        "refusals raised peak RSS from {before} KiB to {after_refusals} KiB"
    );

    // Positive control: a 2048x2048 grey image really is decoded (4 MiB + 12 MiB RGB), and
    // the probe sees it, so the check above cannot pass by measuring nothing.
    let r = decode_image(&control, &ImageLimits::default());
    assert!(matches!(&r, Ok(img) if img.width == 2048 && img.rgb.len() == 3 * 2048 * 2048), "{r:?}");
    drop(r);
    let after_control = peak_rss_kib();
    assert!(
        after_control.saturating_sub(after_refusals) >= 12 * 1024,
        "control decode raised peak RSS only from {after_refusals} KiB to {after_control} KiB"
    );
    eprintln!(
        "peak RSS: start {before} KiB, after refusals {after_refusals} KiB, after 2048^2 control \
         {after_control} KiB; bombs {} / {} bytes",
        bomb_400mb.len(),
        bomb_64mib.len()
    );
}
