//! Writes the seed corpora of the fuzz targets to `fuzz/seeds/<target>/` (small files,
//! committed; regenerate with `cargo run --release --bin make_seeds` in `fuzz/`).
//!
//! Seeds are valid files plus the malformed shapes of the engine's corpus tests
//! (`engine/tests/malformed_safetensors.rs`, `engine/tests/image_input.rs`,
//! `tests/malformed_weights.rs`), rebuilt here because those live in test code.

use std::collections::BTreeMap;
use std::fs;
use std::path::Path;

use image::{ExtendedColorType, ImageEncoder};
use stairnet::engine::weight_file::WeightFile;
use stairnet_fuzz::{serialize, Edit, Entry, SMALL_MODEL};

fn write(dir: &Path, name: &str, bytes: &[u8]) {
    fs::write(dir.join(name), bytes).expect("write seed");
}

fn file(header: &str, data: &[u8]) -> Vec<u8> {
    let mut b = (header.len() as u64).to_le_bytes().to_vec();
    b.extend_from_slice(header.as_bytes());
    b.extend_from_slice(data);
    b
}

fn t(name: &str, dtype: &str, shape: &str, offsets: &str) -> String {
    format!(r#""{name}":{{"dtype":"{dtype}","shape":{shape},"data_offsets":{offsets}}}"#)
}

fn one(dtype: &str, shape: &str, offsets: &str, data: &[u8]) -> Vec<u8> {
    file(&format!("{{{}}}", t("w", dtype, shape, offsets)), data)
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn entry(name: &str, dtype: &str, shape: &[u64], data: Vec<u8>) -> Entry {
    Entry { name: name.into(), dtype: dtype.into(), shape: shape.to_vec(), data }
}

fn valid_small() -> Vec<u8> {
    let header = format!(
        "{{{},{},{},{}}}",
        r#""__metadata__":{"format":"pt"}"#,
        t("conv.weight", "F32", "[2,2]", "[0,16]"),
        t("q", "I8", "[3]", "[16,19]"),
        t("b", "BF16", "[1]", "[19,21]")
    );
    let mut data = f32_bytes(&[1.0, -2.0, 0.5, 4.0]);
    data.extend_from_slice(&[1, 0xFF, 0x80, 0x80, 0x3F]);
    file(&header, &data)
}

fn safetensors_seeds() -> Vec<(&'static str, Vec<u8>)> {
    let mut all_dtypes = Vec::new();
    for (i, d) in ["F64", "F32", "F16", "BF16", "I64", "I32", "I16", "I8", "U8", "BOOL"].iter().enumerate() {
        let size = [8, 4, 2, 2, 8, 4, 2, 1, 1, 1][i];
        all_dtypes.push(entry(
            &format!("t{i}"),
            d,
            &[2],
            vec![if *d == "BOOL" { 1 } else { 0x3C }; 2 * size],
        ));
    }
    let mut meta = BTreeMap::new();
    meta.insert("arch".to_string(), "mobilenetv2_035".to_string());
    let wrap4 = (1u64 << 62) + 1;
    vec![
        ("valid_small", valid_small()),
        ("valid_all_dtypes", serialize(&all_dtypes, &meta)),
        ("valid_empty_object", file("{}", b"")),
        (
            "valid_zero_size_and_scalar",
            file(
                &format!("{{{},{}}}", t("z", "F32", "[0,3]", "[0,0]"), t("s", "F32", "[]", "[0,4]")),
                &[0; 4],
            ),
        ),
        (
            "valid_unaligned",
            file(&format!("{{{}}}", t("w", "F32", "[2]", "[0,8]")), &f32_bytes(&[1.5, -2.5])),
        ),
        ("valid_padded_header", file(&format!("{{{}}}   ", t("w", "F32", "[1]", "[0,4]")), &[0; 4])),
        ("valid_escaped_name", file(&format!("{{{}}}", t(r#"a\u00e9\"b"#, "F32", "[1]", "[0,4]")), &[0; 4])),
        ("empty", vec![]),
        ("seven_bytes", vec![2, 0, 0, 0, 0, 0, 0]),
        ("header_len_max", [u64::MAX.to_le_bytes().as_slice(), b"{}"].concat()),
        ("header_len_past_end", [100u64.to_le_bytes().as_slice(), b"{}"].concat()),
        ("header_len_zero", 0u64.to_le_bytes().to_vec()),
        ("not_utf8", [9u64.to_le_bytes().as_slice(), b"{\"a\xFF\":{}}"].concat()),
        ("not_json", file("hello world", b"")),
        ("json_array", file("[1,2]", b"")),
        ("leading_space", file(&format!(" {{{}}}", t("w", "F32", "[1]", "[0,4]")), &[0; 4])),
        ("nul_padding", file(&format!("{{{}}}\0\0\0", t("w", "F32", "[1]", "[0,4]")), &[0; 4])),
        ("lowercase_dtype", one("f32", "[1]", "[0,4]", &[0; 4])),
        ("f8_dtype", one("F8_E4M3", "[1]", "[0,1]", &[0; 1])),
        ("negative_dim", one("F32", "[-1]", "[0,4]", &[0; 4])),
        ("fractional_dim", one("F32", "[1.5]", "[0,4]", &[0; 4])),
        ("dim_string", one("F32", r#"["1"]"#, "[0,4]", &[0; 4])),
        ("offsets_one", one("F32", "[1]", "[4]", &[0; 4])),
        ("offsets_three", one("F32", "[1]", "[0,4,8]", &[0; 4])),
        ("end_before_begin", one("F32", "[1]", "[4,0]", &[0; 4])),
        (
            "gap",
            file(
                &format!("{{{},{}}}", t("a", "F32", "[1]", "[0,4]"), t("b", "F32", "[1]", "[8,12]")),
                &[0; 12],
            ),
        ),
        (
            "overlap",
            file(
                &format!("{{{},{}}}", t("a", "F32", "[2]", "[0,8]"), t("b", "F32", "[2]", "[4,12]")),
                &[0; 12],
            ),
        ),
        (
            "alias",
            file(
                &format!("{{{},{}}}", t("a", "F32", "[2]", "[0,8]"), t("b", "F32", "[2]", "[0,8]")),
                &[0; 8],
            ),
        ),
        ("past_end", one("F32", "[4]", "[0,16]", &[0; 8])),
        ("trailing_bytes", one("F32", "[2]", "[0,8]", &[0; 12])),
        ("numel_overflow", one("F32", "[4294967296,4294967296]", "[0,4]", &[0; 4])),
        ("wrapped_numel", one("F32", &format!("[{wrap4},4]"), "[0,16]", &[0; 16])),
        ("wrapped_bytes", one("F32", &format!("[{wrap4}]"), "[0,4]", &[0; 4])),
        ("size_mismatch", one("F32", "[3]", "[0,8]", &[0; 8])),
        (
            "duplicate",
            file(
                &format!("{{{},{}}}", t("w", "F32", "[1]", "[0,4]"), t("w", "F32", "[1]", "[0,4]")),
                &[0; 4],
            ),
        ),
        ("empty_name", file(&format!("{{{}}}", t("", "F32", "[1]", "[0,4]")), &[0; 4])),
        ("nul_in_name", file(&format!("{{{}}}", t(r"a\u0000b", "F32", "[1]", "[0,4]")), &[0; 4])),
        ("rank_nine", one("F32", "[1,1,1,1,1,1,1,1,1]", "[0,4]", &[0; 4])),
        ("metadata_number", file(r#"{"__metadata__":{"epochs":3}}"#, b"")),
        ("metadata_repeated", file(r#"{"__metadata__":{"k":"a","k":"a"}}"#, b"")),
        (
            "unknown_field",
            file(r#"{"w":{"dtype":"F32","shape":[1],"data_offsets":[0,4],"scale":1}}"#, &[0; 4]),
        ),
        ("bool_two", one("BOOL", "[3]", "[0,3]", &[1, 0, 2])),
        ("nan_weight", one("F32", "[3]", "[0,12]", &f32_bytes(&[1.0, f32::NAN, 2.0]))),
        ("inf_f16", one("F16", "[2]", "[0,4]", &[0x00, 0x3C, 0x00, 0x7C])),
        ("f64_overflow", one("F64", "[1]", "[0,8]", &1e300f64.to_le_bytes())),
        ("subnormal_f32", one("F32", "[2]", "[0,8]", &f32_bytes(&[1e-40, -1e-42]))),
    ]
}

/// A deterministic input tensor file `input` of `shape` with values from `f`.
fn input_file(shape: &[u64], dtype: &str, f: impl Fn(usize) -> f32) -> Vec<u8> {
    let n: u64 = shape.iter().product();
    let v: Vec<f32> = (0..n as usize).map(f).collect();
    let data = match dtype {
        "F16" => v.iter().flat_map(|x| ((x.to_bits() >> 16) as u16).to_le_bytes()).collect(),
        _ => f32_bytes(&v),
    };
    serialize(&[entry("input", dtype, shape, data)], &BTreeMap::new())
}

fn input_seeds() -> Vec<(&'static str, Vec<u8>)> {
    let wave = |i: usize| ((i as f32) * 0.37).sin() * 2.0;
    vec![
        ("valid_1x3x16x16", input_file(&[1, 3, 16, 16], "F32", wave)),
        ("valid_2x3x9x7", input_file(&[2, 3, 9, 7], "F32", wave)),
        ("valid_1x3x1x1", input_file(&[1, 3, 1, 1], "F32", wave)),
        ("nan", input_file(&[1, 3, 8, 8], "F32", |i| if i == 17 { f32::NAN } else { 0.1 })),
        ("inf", input_file(&[1, 3, 8, 8], "F32", |i| if i == 5 { f32::NEG_INFINITY } else { 0.1 })),
        ("huge", input_file(&[1, 3, 8, 8], "F32", |_| 1e30)),
        ("max", input_file(&[1, 3, 8, 8], "F32", |i| if i % 2 == 0 { f32::MAX } else { -f32::MAX })),
        ("subnormal", input_file(&[1, 3, 8, 8], "F32", |i| 1e-40 * (i as f32))),
        ("f16_dtype", input_file(&[1, 3, 8, 8], "F16", wave)),
        ("rank3", input_file(&[3, 8, 8], "F32", wave)),
        ("four_channels", input_file(&[1, 4, 8, 8], "F32", wave)),
        ("zero_batch", input_file(&[0, 3, 8, 8], "F32", wave)),
        ("zero_height", input_file(&[1, 3, 0, 8], "F32", wave)),
        ("huge_batch_zero_height", input_file(&[1 << 40, 3, 0, 1], "F32", wave)),
        ("huge_height_zero_batch", input_file(&[0, 3, 1 << 40, 1 << 20], "F32", wave)),
        ("no_input_tensor", serialize(&[entry("x", "F32", &[1], vec![0; 4])], &BTreeMap::new())),
        ("valid_small_file", valid_small()),
    ]
}

fn png(w: u32, h: u32, c: ExtendedColorType, data: &[u8]) -> Vec<u8> {
    let mut v = Vec::new();
    image::codecs::png::PngEncoder::new(&mut v).write_image(data, w, h, c).expect("png");
    v
}

fn jpeg(w: u32, h: u32, c: ExtendedColorType, data: &[u8]) -> Vec<u8> {
    let mut v = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut v, 80).write_image(data, w, h, c).expect("jpeg");
    v
}

fn bmp(w: u32, h: u32, c: ExtendedColorType, data: &[u8]) -> Vec<u8> {
    let mut v = Vec::new();
    image::codecs::bmp::BmpEncoder::new(&mut v).write_image(data, w, h, c).expect("bmp");
    v
}

fn gradient(n: usize) -> Vec<u8> {
    (0..n).map(|i| (i * 37 % 251) as u8).collect()
}

/// `png` with the IHDR width/height patched (CRC left stale unless `fix_crc`).
fn png_patch_dims(mut p: Vec<u8>, w: u32, h: u32, fix_crc: bool) -> Vec<u8> {
    p[16..20].copy_from_slice(&w.to_be_bytes());
    p[20..24].copy_from_slice(&h.to_be_bytes());
    if fix_crc {
        let crc = crc32(&p[12..29]);
        p[29..33].copy_from_slice(&crc.to_be_bytes());
    }
    p
}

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

fn image_seeds() -> Vec<(String, Vec<u8>)> {
    use ExtendedColorType as C;
    let rgb = png(7, 5, C::Rgb8, &gradient(7 * 5 * 3));
    let valid: Vec<(&str, Vec<u8>)> = vec![
        ("png_rgb8", rgb.clone()),
        ("png_rgba8", png(4, 6, C::Rgba8, &gradient(4 * 6 * 4))),
        ("png_l8", png(9, 2, C::L8, &gradient(18))),
        ("png_la16", png(3, 3, C::La16, &gradient(3 * 3 * 4))),
        ("png_rgb16", png(2, 5, C::Rgb16, &gradient(2 * 5 * 6))),
        ("png_1x64", png(1, 64, C::Rgb8, &gradient(64 * 3))),
        ("jpeg_rgb", jpeg(17, 9, C::Rgb8, &gradient(17 * 9 * 3))),
        ("jpeg_gray", jpeg(8, 8, C::L8, &gradient(64))),
        ("bmp_rgb", bmp(5, 3, C::Rgb8, &gradient(45))),
        ("bmp_rgba", bmp(3, 5, C::Rgba8, &gradient(60))),
        ("ppm_p6", [b"P6\n3 2\n255\n".as_slice(), &gradient(18)].concat()),
        ("pgm_p5_16bit", [b"P5\n2 2\n65535\n".as_slice(), &gradient(8)].concat()),
        ("ppm_p3", b"P3\n2 1\n255\n1 2 3 4 5 6\n".to_vec()),
        ("pbm_p4", b"P4\n9 2\n\xAA\x80\x55\x00".to_vec()),
        (
            "pam_p7",
            b"P7\nWIDTH 2\nHEIGHT 1\nDEPTH 4\nMAXVAL 255\nTUPLTYPE RGB_ALPHA\nENDHDR\n12345678".to_vec(),
        ),
    ];
    let mut out: Vec<(String, Vec<u8>)> = Vec::new();
    for (name, bytes) in &valid {
        out.push((format!("valid_{name}"), bytes.clone()));
        // A few truncations of each (the corpus test does every prefix).
        for frac in [2usize, 3] {
            out.push((format!("trunc{frac}_{name}"), bytes[..bytes.len() * (frac - 1) / frac].to_vec()));
        }
    }
    let mut bad_crc = rgb.clone();
    bad_crc[29] ^= 0xFF;
    let extra: Vec<(&str, Vec<u8>)> = vec![
        ("empty", vec![]),
        ("text", b"hello, world".to_vec()),
        ("bare_soi", vec![0xFF, 0xD8]),
        ("tiff", b"II*\0\x08\0\0\0".to_vec()),
        ("webp", b"RIFF\x1a\0\0\0WEBPVP8 ".to_vec()),
        ("gif", b"GIF89a\x01\0\x01\0\0\0\0".to_vec()),
        ("png_bad_crc", bad_crc),
        ("png_zero_width", png_patch_dims(rgb.clone(), 0, 5, true)),
        ("png_60000_square", png_patch_dims(rgb.clone(), 60_000, 60_000, true)),
        ("png_8192_square", png_patch_dims(rgb.clone(), 8192, 8192, true)),
        ("pnm_zero", b"P6\n0 0\n255\n".to_vec()),
        ("pnm_4e9", b"P6\n4000000000 4000000000\n255\n".to_vec()),
        ("bmp_huge", {
            let mut b = bmp(5, 3, C::Rgb8, &gradient(45));
            b[18..22].copy_from_slice(&(1u32 << 31).to_le_bytes());
            b[22..26].copy_from_slice(&(1u32 << 31).to_le_bytes());
            b
        }),
        ("bmp_negative_height", {
            let mut b = bmp(5, 3, C::Rgb8, &gradient(45));
            b[22..26].copy_from_slice(&(-3i32).to_le_bytes());
            b
        }),
    ];
    out.extend(extra.into_iter().map(|(n, b)| (n.to_string(), b)));
    out
}

fn model_seeds() -> Vec<(String, Vec<u8>)> {
    let base = WeightFile::from_bytes(SMALL_MODEL).expect("fixture");
    let idx = |name: &str| base.names().position(|n| n == name).expect(name) as u16;
    let stem = idx("conv_stem.weight");
    let cls_w = idx("classifier.weight");
    let cls_b = idx("classifier.bias");
    let var = idx("bn1.running_var");
    let dw = idx("blocks.1.0.conv_dw.weight");
    let pw = idx("blocks.2.1.conv_pw.weight");
    let mut seeds: Vec<(String, Vec<Edit>)> = vec![
        ("unchanged".into(), vec![]),
        (
            "shape_classifier_4".into(),
            vec![
                Edit::Reshape { tensor: cls_w, shape: vec![4, 1280] },
                Edit::Reshape { tensor: cls_b, shape: vec![4] },
            ],
        ),
        ("shape_stem_transposed".into(), vec![Edit::Transpose { tensor: stem, a: 0, b: 1 }]),
        ("shape_dw_zero".into(), vec![Edit::Reshape { tensor: dw, shape: vec![0, 1, 3, 3] }]),
        ("shape_pw_scalar".into(), vec![Edit::Reshape { tensor: pw, shape: vec![] }]),
        ("shape_stem_5x5".into(), vec![Edit::Reshape { tensor: stem, shape: vec![16, 3, 5, 5] }]),
        ("dtype_stem_i8".into(), vec![Edit::Retype { tensor: stem, dtype: 7 }]),
        ("dtype_stem_f32".into(), vec![Edit::Retype { tensor: stem, dtype: 1 }]),
        ("remove_stem".into(), vec![Edit::Remove { tensor: stem }]),
        (
            "rename_stem".into(),
            vec![Edit::Rename { tensor: stem, to: stem, suffix: "conv_stem.weightx".into() }],
        ),
        ("duplicate_name".into(), vec![Edit::Rename { tensor: stem, to: cls_w, suffix: String::new() }]),
        ("nan_variance".into(), vec![Edit::Poke { tensor: var, index: 3, value: 0 }]),
        ("negative_variance".into(), vec![Edit::Poke { tensor: var, index: 3, value: 4 }]),
        ("huge_weight".into(), vec![Edit::Poke { tensor: stem, index: 0, value: 5 }]),
        ("subnormal_weight".into(), vec![Edit::Poke { tensor: stem, index: 1, value: 7 }]),
        ("arch_torchvision".into(), vec![Edit::Arch { choice: 2 }]),
        ("arch_unknown".into(), vec![Edit::Arch { choice: 4 }]),
        ("remove_arch".into(), vec![Edit::RemoveMeta { key: 0 }]),
    ];
    for (k, key) in stairnet_fuzz::META_KEYS.iter().enumerate() {
        for v in [0u8, 1, 2, 6, 7, 9, 10, 11, 15, 19, 20, 21] {
            seeds.push((
                format!("meta_{key}_{v}"),
                vec![Edit::SetMeta { key: k as u8, value: Some(v), raw: String::new() }],
            ));
        }
    }
    seeds.push(("meta_raw_eps".into(), vec![Edit::SetMeta { key: 1, value: None, raw: "1e-3".into() }]));
    seeds
        .into_iter()
        .map(|(n, e)| {
            let bytes = Edit::encode(&e);
            assert_eq!(Edit::decode(&bytes), e, "round trip of seed {n}");
            (n, bytes)
        })
        .collect()
}

/// Named seed files.
type Seeds = Vec<(String, Vec<u8>)>;

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("seeds");
    let groups: Vec<(&str, Seeds)> = vec![
        (
            "safetensors_load",
            safetensors_seeds().into_iter().chain(input_seeds()).map(|(n, b)| (n.to_string(), b)).collect(),
        ),
        ("input_tensor", input_seeds().into_iter().map(|(n, b)| (n.to_string(), b)).collect()),
        ("image_decode", image_seeds()),
        ("model_build", model_seeds()),
    ];
    for (target, seeds) in groups {
        let dir = root.join(target);
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).expect("mkdir");
        let mut total = 0;
        for (name, bytes) in &seeds {
            write(&dir, name, bytes);
            total += bytes.len();
        }
        println!("{target}: {} seeds, {total} bytes", seeds.len());
    }
}
