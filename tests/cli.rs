//! The `stairnet` binary's contract: `run` output, errors as one line with a non-zero exit,
//! and no partial output file.

use std::path::{Path, PathBuf};
use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_stairnet"))
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("stairnet-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Writes a safetensors file from a header JSON string and a data blob.
fn raw_file(path: &Path, header: &str, data: &[u8]) {
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(header.as_bytes());
    bytes.extend_from_slice(data);
    std::fs::write(path, bytes).unwrap();
}

fn read_f32(path: &Path, name: &str) -> (Vec<usize>, Vec<f32>) {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let t = st.tensor(name).unwrap();
    assert_eq!(t.dtype(), safetensors::Dtype::F32);
    let v = t.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    (t.shape().to_vec(), v)
}

/// Runs the CLI expecting failure: exit non-zero, one line on stderr, no panic.
fn expect_error(args: &[&str], what: &str) -> String {
    let out = bin().args(args).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!out.status.success(), "{what}: expected failure, got success");
    assert_eq!(out.status.code(), Some(1), "{what}: exit status {:?}, stderr {stderr}", out.status);
    assert!(!stderr.contains("panicked"), "{what}: panic: {stderr}");
    assert_eq!(stderr.trim_end().lines().count(), 1, "{what}: not one line: {stderr}");
    assert!(stderr.starts_with("stairnet: error: "), "{what}: {stderr}");
    stderr
}

#[test]
fn run_writes_pytorch_logits_for_the_full_size_fixture() {
    let d = tmpdir("run");
    let case = fixtures().join("mnv2_timm_w100_224_f16");
    let out = d.join("y.safetensors");
    let status = bin()
        .args(["run", "--arch", "mobilenetv2_100", "--weights"])
        .arg(case.join("weights.safetensors"))
        .arg("--input")
        .arg(case.join("io.safetensors"))
        .arg("--output")
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());
    let (shape, y) = read_f32(&out, "output");
    let (_, r) = read_f32(&case.join("io.safetensors"), "output");
    assert_eq!(shape, [1, 4]);
    let max_ref = r.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let diff = y.iter().zip(&r).fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(diff <= 1e-4 * max_ref, "diff {diff} vs max|ref| {max_ref}");
    // Leaves nothing but the output behind.
    let names: Vec<_> = std::fs::read_dir(&d).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(names.len(), 1, "{names:?}");
}

#[test]
fn info_reports_2_228_996_parameters() {
    let w = fixtures().join("mnv2_timm_w100_224_f16/weights.safetensors");
    let out = bin().args(["info", "--weights"]).arg(&w).output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("2,228,996"), "{text}");
    assert!(text.contains("2,263,108"), "{text}");
    assert!(text.contains("299,499,392"), "{text}");
    let json = bin().args(["info", "--json", "--weights"]).arg(&w).output().unwrap();
    let v: serde_json::Value = serde_json::from_slice(&json.stdout).unwrap();
    assert_eq!(v["params"], 2_228_996);
    assert_eq!(v["macs"], 299_499_392u64);
}

#[test]
fn ten_malformed_weight_files_give_ten_one_line_errors_and_no_output() {
    let d = tmpdir("malformed");
    let case = fixtures().join("mnv2_timm_w100_224_f16");
    let input = case.join("io.safetensors");
    let good = std::fs::read(case.join("weights.safetensors")).unwrap();
    let header_len = u64::from_le_bytes(good[..8].try_into().unwrap()) as usize;
    let header = std::str::from_utf8(&good[8..8 + header_len]).unwrap().to_string();

    let mut files: Vec<(&str, PathBuf)> = Vec::new();
    let mut add = |name: &'static str, bytes: Vec<u8>| {
        let p = d.join(format!("{name}.safetensors"));
        std::fs::write(&p, bytes).unwrap();
        files.push((name, p));
    };
    add("empty", Vec::new());
    add("truncated_header", good[..100].to_vec());
    add("truncated_data", good[..good.len() - 1000].to_vec());
    add("huge_header_length", {
        let mut b = good.clone();
        b[..8].copy_from_slice(&u64::MAX.to_le_bytes());
        b
    });
    add("not_json", {
        let mut b = good.clone();
        b[8] = b'[';
        b
    });
    add("renamed_tensor", {
        let h = header.replacen("conv_stem.weight", "conv_stex.weight", 1);
        let mut b = (h.len() as u64).to_le_bytes().to_vec();
        b.extend_from_slice(h.as_bytes());
        b.extend_from_slice(&good[8 + header_len..]);
        b
    });
    add("wrong_dtype_tag", {
        let h = header.replacen("\"F16\"", "\"I16\"", 1);
        let mut b = (h.len() as u64).to_le_bytes().to_vec();
        b.extend_from_slice(h.as_bytes());
        b.extend_from_slice(&good[8 + header_len..]);
        b
    });
    let p = d.join("tiny.safetensors");
    raw_file(
        &p,
        r#"{"__metadata__":{"arch":"mobilenetv2_100"},"conv_stem.weight":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}}"#,
        &[0; 4],
    );
    files.push(("wrong_shapes_and_missing", p));
    let p = d.join("nan.safetensors");
    raw_file(
        &p,
        r#"{"__metadata__":{"arch":"mobilenetv2_100"},"classifier.bias":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}}"#,
        &f32::NAN.to_le_bytes(),
    );
    files.push(("nan_and_missing", p));
    let p = d.join("unknown_arch.safetensors");
    raw_file(
        &p,
        r#"{"__metadata__":{"arch":"resnet50"},"x":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}}"#,
        &[0; 4],
    );
    files.push(("unknown_arch", p));
    let p = d.join("overlap.safetensors");
    raw_file(
        &p,
        r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"b":{"dtype":"F32","shape":[2],"data_offsets":[4,12]}}"#,
        &[0; 12],
    );
    files.push(("overlapping_offsets", p));

    let out = d.join("out.safetensors");
    let mut messages = Vec::new();
    for (what, w) in &files {
        let args = [
            "run",
            "--weights",
            w.to_str().unwrap(),
            "--input",
            input.to_str().unwrap(),
            "--output",
            out.to_str().unwrap(),
        ];
        messages.push(format!("{what}: {}", expect_error(&args, what).trim_end()));
        assert!(!out.exists(), "{what}: an output file was written");
    }
    assert!(files.len() >= 10);
    println!("{}", messages.join("\n"));
}

#[test]
fn bad_inputs_and_paths_are_one_line_errors() {
    let d = tmpdir("inputs");
    let case = fixtures().join("mnv2_timm_w100_224_f16");
    let w = case.join("weights.safetensors");
    let io = case.join("io.safetensors");
    let out = d.join("y.safetensors");
    let no_input = d.join("no_input.safetensors");
    raw_file(&no_input, r#"{"x":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}}"#, &[0; 4]);
    let f16_input = d.join("f16.safetensors");
    raw_file(&f16_input, r#"{"input":{"dtype":"F16","shape":[1,3,1,1],"data_offsets":[0,6]}}"#, &[0; 6]);
    let rank3 = d.join("rank3.safetensors");
    raw_file(&rank3, r#"{"input":{"dtype":"F32","shape":[3,2,2],"data_offsets":[0,48]}}"#, &[0; 48]);
    let nan = d.join("nan_input.safetensors");
    let mut data = vec![0u8; 48];
    data[4..8].copy_from_slice(&f32::NAN.to_le_bytes());
    raw_file(&nan, r#"{"input":{"dtype":"F32","shape":[1,3,2,2],"data_offsets":[0,48]}}"#, &data);
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let cases: Vec<(&str, Vec<String>)> = vec![
        ("no tensor input", vec![s(&no_input), s(&out)]),
        ("f16 input", vec![s(&f16_input), s(&out)]),
        ("rank 3 input", vec![s(&rank3), s(&out)]),
        ("nan input", vec![s(&nan), s(&out)]),
        ("missing input file", vec![s(&d.join("nope.safetensors")), s(&out)]),
        ("output dir missing", vec![s(&io), s(&d.join("missing/y.safetensors"))]),
        ("output is the input", vec![s(&io), s(&io)]),
    ];
    for (what, a) in cases {
        let args = ["run", "--weights", &s(&w), "--input", &a[0], "--output", &a[1]];
        expect_error(&args, what);
        assert!(!out.exists(), "{what}: output written");
    }
    expect_error(
        &["run", "--arch", "vgg", "--weights", &s(&w), "--input", &s(&io), "--output", &s(&out)],
        "unknown arch",
    );
    expect_error(&["classify", "--weights", &s(&w), &s(&no_input)], "not an image");
    expect_error(&["info", "--weights", &s(&d.join("nope"))], "missing weights");
    expect_error(&["bench", "--arch", "mobilenetv2_100", "--precision", "f64"], "bad precision");
}

#[test]
fn classify_prints_four_probabilities_per_image() {
    let d = tmpdir("classify");
    // A 40x30 PNG from a minimal stored-deflate encoder (the tools crate has no image dependency).
    let img = d.join("stairs.png");
    let mut buf = Vec::new();
    {
        let w = 40u32;
        let h = 30u32;
        let pixels: Vec<u8> = (0..w * h * 3).map(|i| ((i * 37) % 251) as u8).collect();
        let enc = image_png(&pixels, w, h);
        buf.extend_from_slice(&enc);
    }
    std::fs::write(&img, buf).unwrap();
    let w = fixtures().join("mnv2_timm_w100_224_f16/weights.safetensors");
    let out = bin().args(["classify", "--json", "--weights"]).arg(&w).arg(&img).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let probs = v["results"][0]["probabilities"].as_object().unwrap();
    assert_eq!(probs.len(), 4);
    let sum: f64 = probs.values().map(|p| p.as_f64().unwrap()).sum();
    assert!((sum - 1.0).abs() < 1e-5, "{sum}");
    for name in ["LG", "LG-IS", "IS", "IS-LG"] {
        assert!(probs.contains_key(name));
    }
    let text = bin().args(["classify", "--weights"]).arg(&w).arg(&img).output().unwrap();
    assert!(String::from_utf8_lossy(&text.stdout).contains("LG-IS="));
}

/// A minimal valid PNG (stored, uncompressed deflate blocks) of RGB8 pixels.
fn image_png(rgb: &[u8], w: u32, h: u32) -> Vec<u8> {
    fn crc32(data: &[u8]) -> u32 {
        let mut c = 0xFFFF_FFFFu32;
        for &b in data {
            c ^= b as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
            }
        }
        !c
    }
    fn adler32(data: &[u8]) -> u32 {
        let (mut a, mut b) = (1u32, 0u32);
        for &x in data {
            a = (a + x as u32) % 65521;
            b = (b + a) % 65521;
        }
        (b << 16) | a
    }
    fn chunk(out: &mut Vec<u8>, kind: &[u8], data: &[u8]) {
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        let mut c = kind.to_vec();
        c.extend_from_slice(data);
        out.extend_from_slice(&c);
        out.extend_from_slice(&crc32(&c).to_be_bytes());
    }
    let mut raw = Vec::new();
    for row in rgb.chunks(w as usize * 3) {
        raw.push(0);
        raw.extend_from_slice(row);
    }
    let mut z = vec![0x78, 0x01];
    let blocks: Vec<&[u8]> = raw.chunks(65535).collect();
    for (i, blk) in blocks.iter().enumerate() {
        z.push(if i + 1 == blocks.len() { 1 } else { 0 });
        z.extend_from_slice(&(blk.len() as u16).to_le_bytes());
        z.extend_from_slice(&(!(blk.len() as u16)).to_le_bytes());
        z.extend_from_slice(blk);
    }
    z.extend_from_slice(&adler32(&raw).to_be_bytes());
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&w.to_be_bytes());
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    chunk(&mut png, b"IHDR", &ihdr);
    chunk(&mut png, b"IDAT", &z);
    chunk(&mut png, b"IEND", &[]);
    png
}

/// The README's first command (`stairnet` with no arguments) runs the bundled fixture and
/// matches its PyTorch reference.
#[test]
fn default_command_runs_the_bundled_demo() {
    let out = bin().output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "stairnet demo failed: {}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("stairnet demo: mobilenetv2_100"), "{stdout}");
    assert!(stdout.contains("tolerance 1e-4"), "{stdout}");
}

/// `quantize` then `run`/`info`/`bench` on the result: the int8 MobileNetV1 made by our
/// quantizer from the reference's calibration set agrees with the float model's top class,
/// `info` reports the format and an arena under 64 KiB, and `bench --json` names the precision.
#[test]
fn quantize_then_run_info_and_bench() {
    let d = tmpdir("quantize");
    let float = fixtures().join("mnv1_timm_w025_96_f16/weights.safetensors");
    let cal = fixtures().join("q_mnv1_w025_96_int8/calibration.safetensors");
    let q = d.join("q.safetensors");
    let out = bin()
        .args(["quantize", "--mode", "int8", "--weights"])
        .arg(&float)
        .arg("--calibration")
        .arg(&cal)
        .arg("--output")
        .arg(&q)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let info = bin().args(["info", "--json", "--weights"]).arg(&q).output().unwrap();
    assert!(info.status.success());
    let v: serde_json::Value = serde_json::from_slice(&info.stdout).unwrap();
    assert_eq!(v["format"], "int8");
    assert!(v["arena_bytes"].as_u64().unwrap() <= 64 * 1024, "{}", v["arena_bytes"]);
    assert!(v["weight_bytes_file"].as_u64().unwrap() <= 256 * 1024, "{}", v["weight_bytes_file"]);
    let io = fixtures().join("q_mnv1_w025_96_int8/io.safetensors");
    for (weights, name) in [(&q, "yq.safetensors"), (&float, "yf.safetensors")] {
        let st = bin()
            .args(["run", "--weights"])
            .arg(weights)
            .arg("--input")
            .arg(&io)
            .arg("--output")
            .arg(d.join(name))
            .status()
            .unwrap();
        assert!(st.success());
    }
    let (_, yq) = read_f32(&d.join("yq.safetensors"), "output");
    let (_, yf) = read_f32(&d.join("yf.safetensors"), "output");
    let argmax = |v: &[f32]| v.iter().enumerate().fold(0, |b, (i, x)| if *x > v[b] { i } else { b });
    assert_eq!(argmax(&yq), argmax(&yf), "int8 {yq:?} vs float {yf:?}");
    let b = bin()
        .args(["bench", "--json", "--runs", "3", "--warmup", "1", "--weights"])
        .arg(&q)
        .output()
        .unwrap();
    assert!(b.status.success(), "{}", String::from_utf8_lossy(&b.stderr));
    let v: serde_json::Value = serde_json::from_slice(&b.stdout).unwrap();
    assert_eq!(v["precision"], "int8");
}

#[test]
fn quantize_errors_are_one_line_and_leave_no_file() {
    let d = tmpdir("quantize-bad");
    let float = fixtures().join("mnv1_timm_w025_96_f16/weights.safetensors");
    let qfile = fixtures().join("q_mnv1_w025_96_int8/weights.safetensors");
    let out = d.join("q.safetensors");
    let f = float.to_str().unwrap();
    let o = out.to_str().unwrap();
    expect_error(&["quantize", "--weights", f, "--mode", "int4", "--output", o], "unknown mode");
    expect_error(&["quantize", "--weights", f, "--mode", "int8", "--output", o], "no calibration");
    expect_error(
        &[
            "quantize",
            "--weights",
            qfile.to_str().unwrap(),
            "--mode",
            "int8",
            "--calibration",
            f,
            "--output",
            o,
        ],
        "already quantized",
    );
    expect_error(
        &["quantize", "--weights", f, "--mode", "int8", "--calibration", f, "--output", o],
        "calibration file without `input`",
    );
    expect_error(
        &[
            "quantize",
            "--weights",
            f,
            "--mode",
            "f16",
            "--output",
            d.join("no/such/dir/q.safetensors").to_str().unwrap(),
        ],
        "missing output directory",
    );
    expect_error(&["bench", "--weights", f, "--precision", "int8", "--runs", "1"], "precision mismatch");
    assert_eq!(std::fs::read_dir(&d).unwrap().count(), 0, "no file left behind");
}
