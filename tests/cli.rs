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
    let probs = v["results"][0]["probabilities"].as_array().unwrap();
    assert_eq!(probs.len(), 4);
    let sum: f64 = probs.iter().map(|p| p.as_f64().unwrap()).sum();
    assert!((sum - 1.0).abs() < 1e-5, "{sum}");
    assert_eq!(v["classes"], serde_json::json!(["LG", "LG-IS", "IS", "IS-LG"]));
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

// ---- issue #18: everyday use ----

fn s(p: &Path) -> String {
    p.to_str().unwrap().to_string()
}

fn run_ok(args: &[&str]) -> std::process::Output {
    let out = bin().args(args).output().unwrap();
    assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
    out
}

fn json_of(out: &std::process::Output) -> serde_json::Value {
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)))
}

/// A valid 40x30 PNG whose pixels depend on `seed`.
fn png(seed: u32) -> Vec<u8> {
    let pixels: Vec<u8> = (0..40 * 30 * 3).map(|i| ((i * 37 + seed * 101) % 251) as u8).collect();
    image_png(&pixels, 40, 30)
}

/// The default job runs from a copy of the binary outside the build tree, with no fixture
/// path inside it: the bundled fixture is compiled in (an installed binary works after the
/// clone is moved away).
#[test]
fn installed_binary_needs_no_source_tree() {
    let d = tmpdir("installed");
    let copy = d.join("stairnet");
    std::fs::copy(env!("CARGO_BIN_EXE_stairnet"), &copy).unwrap();
    let bytes = std::fs::read(&copy).unwrap();
    let needle = b"tests/fixtures";
    assert!(
        !bytes.windows(needle.len()).any(|w| w == needle),
        "the binary refers to files under tests/fixtures"
    );
    let out = Command::new(&copy).current_dir(&d).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("on the bundled mnv2_timm_w100_224_f16 fixture"), "{stdout}");
    assert!(stdout.contains("tolerance 1e-4"), "{stdout}");
}

/// `classify` over a folder (recursive, name order) with one truncated PNG and one text file:
/// every good image is printed, the bad one is one line naming it, the text file is skipped
/// with a count, and the exit status is 1 at the end. `--strict` stops at the bad one.
#[test]
fn classify_keeps_going_and_names_the_bad_file() {
    let d = tmpdir("classify-batch");
    let dir = d.join("images");
    std::fs::create_dir_all(dir.join("sub")).unwrap();
    std::fs::write(dir.join("a.png"), png(1)).unwrap();
    let good = png(2);
    std::fs::write(dir.join("b_truncated.png"), &good[..good.len() / 2]).unwrap();
    std::fs::write(dir.join("notes.txt"), "not an image").unwrap();
    std::fs::write(dir.join("sub").join("c.png"), png(3)).unwrap();
    let w = fixtures().join("mnv1_timm_w025_96_f16/weights.safetensors");

    let out = bin().args(["classify", "--weights", &s(&w), &s(&dir)]).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), 2, "{stdout}");
    assert!(lines[0].starts_with(&format!("{}:", s(&dir.join("a.png")))), "{stdout}");
    assert!(lines[1].starts_with(&format!("{}:", s(&dir.join("sub").join("c.png")))), "{stdout}");
    let bad: Vec<&str> = stderr.lines().filter(|l| l.contains("b_truncated.png")).collect();
    assert_eq!(bad.len(), 1, "{stderr}");
    assert!(bad[0].starts_with("stairnet: error: ") && bad[0].contains("PNG"), "{stderr}");
    assert!(stderr.contains("skipped 1 file "), "{stderr}");
    assert!(stderr.trim_end().ends_with("1 of 3 images could not be classified"), "{stderr}");

    // The same with the files named one by one.
    let files = [dir.join("a.png"), dir.join("b_truncated.png"), dir.join("sub").join("c.png")];
    let mut args = vec!["classify".to_string(), "--weights".into(), s(&w)];
    args.extend(files.iter().map(|p| s(p)));
    let out = bin().args(&args).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert_eq!(String::from_utf8_lossy(&out.stdout).lines().count(), 2);

    // --json: the bad file is an `error` entry, the others are results; exit 1.
    args.insert(1, "--json".into());
    let out = bin().args(&args).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    let v = json_of(&out);
    let results = v["results"].as_array().unwrap();
    assert_eq!(results.len(), 3);
    assert!(results[1]["error"].as_str().unwrap().contains("b_truncated.png"));
    assert_eq!(results[2]["probabilities"].as_array().unwrap().len(), 4);

    // --strict: one line, stops at the bad file (the first result was already printed).
    args.remove(1);
    args.insert(1, "--strict".into());
    let out = bin().args(&args).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1));
    assert_eq!(stderr.trim_end().lines().count(), 1, "{stderr}");
    assert!(stderr.contains("b_truncated.png"), "{stderr}");
    assert_eq!(String::from_utf8_lossy(&out.stdout).lines().count(), 1);
}

/// `classify --json`: `classes` in model order, and per image `probabilities` and `logits`
/// in that order (probabilities are the softmax of the logits, the class is their argmax).
#[test]
fn classify_json_gives_classes_probabilities_and_logits_in_model_order() {
    let d = tmpdir("classify-json");
    let img = d.join("x.png");
    std::fs::write(&img, png(7)).unwrap();
    // A 7-class head with names from metadata: the order must be the file's.
    let w = fixtures().join("mnv2_timm_w035_33x47_b3_c7_bf16/weights.safetensors");
    let v = json_of(&run_ok(&["classify", "--json", "--weights", &s(&w), &s(&img)]));
    let classes: Vec<String> = (0..7).map(|i| format!("class{i}")).collect();
    assert_eq!(v["classes"], serde_json::json!(classes));
    let r = &v["results"][0];
    let probs: Vec<f64> =
        r["probabilities"].as_array().unwrap().iter().map(|p| p.as_f64().unwrap()).collect();
    let logits: Vec<f64> = r["logits"].as_array().unwrap().iter().map(|p| p.as_f64().unwrap()).collect();
    assert_eq!((probs.len(), logits.len()), (7, 7));
    let max = logits.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let z: f64 = logits.iter().map(|l| (l - max).exp()).sum();
    for (p, l) in probs.iter().zip(&logits) {
        assert!((p - (l - max).exp() / z).abs() < 1e-5, "{probs:?} vs softmax({logits:?})");
    }
    let best = logits.iter().enumerate().fold(0, |b, (i, l)| if *l > logits[b] { i } else { b });
    assert_eq!(r["index"], best);
    assert_eq!(r["class"], classes[best]);
}

/// `quantize --calibration DIR` walks sub-folders, skips non-images with a count, and says
/// "1 calibration input" for one.
#[test]
fn calibration_folder_is_walked_recursively_and_skips_non_images() {
    let d = tmpdir("calibration-walk");
    let cal = d.join("cal");
    std::fs::create_dir_all(cal.join("deeper/still")).unwrap();
    std::fs::write(cal.join("deeper/still/one.png"), png(4)).unwrap();
    std::fs::write(cal.join("labels.csv"), "a,b\n").unwrap();
    let w = fixtures().join("mnv1_timm_w025_96_f16/weights.safetensors");
    let q = d.join("q.safetensors");
    let out = run_ok(&[
        "quantize",
        "--mode",
        "int8",
        "--weights",
        &s(&w),
        "--calibration",
        &s(&cal),
        "--output",
        &s(&q),
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("skipped 1 file in"), "{stderr}");
    assert!(stderr.contains(", 1 calibration input,"), "{stderr}");
    assert!(!stderr.contains('\r') && !stderr.contains('\x1b'), "a progress line on a pipe: {stderr:?}");
    std::fs::write(cal.join("deeper/two.png"), png(5)).unwrap();
    std::fs::remove_file(&q).unwrap();
    let out = run_ok(&[
        "quantize",
        "--mode",
        "int8",
        "--weights",
        &s(&w),
        "--calibration",
        &s(&cal),
        "--output",
        &s(&q),
    ]);
    assert!(String::from_utf8_lossy(&out.stderr).contains(", 2 calibration inputs,"));
    // A bad image in the folder: one line naming it, no output.
    std::fs::remove_file(cal.join("labels.csv")).unwrap();
    std::fs::write(cal.join("deeper/bad.png"), &png(6)[..100]).unwrap();
    std::fs::remove_file(&q).unwrap();
    let e = expect_error(
        &["quantize", "--mode", "int8", "--weights", &s(&w), "--calibration", &s(&cal), "--output", &s(&q)],
        "bad calibration image",
    );
    assert!(e.contains("bad.png"), "{e}");
    assert!(!q.exists());
}

/// `--help` (top level and every command taking `--arch`) lists every architecture.
#[test]
fn help_lists_every_architecture() {
    for cmd in [&[][..], &["run"], &["classify"], &["info"], &["bench"], &["quantize"]] {
        let mut args: Vec<&str> = cmd.to_vec();
        args.push("--help");
        let text = String::from_utf8_lossy(&run_ok(&args).stdout).to_string();
        for arch in stairnet::models::ARCHITECTURES {
            assert!(text.contains(arch), "`stairnet {}` does not list {arch}: {text}", args.join(" "));
        }
    }
}

/// Every command with `--threads` has the same default, and one above the cores warns.
#[test]
fn one_thread_default_and_a_warning_above_the_cores() {
    let mut defaults = Vec::new();
    for cmd in ["run", "classify", "bench", "quantize", "demo"] {
        let text = String::from_utf8_lossy(&run_ok(&[cmd, "--help"]).stdout).to_string();
        let line = text.lines().find(|l| l.trim_start().starts_with("--threads")).unwrap_or_default();
        let i = text.find(line).unwrap();
        // The default is printed at the end of the (possibly wrapped) help entry.
        let entry: String = text[i..].lines().take(3).collect::<Vec<_>>().join(" ");
        let default = entry.split("[default: ").nth(1).and_then(|r| r.split(']').next()).map(str::to_string);
        defaults.push((cmd, default));
    }
    assert!(defaults.iter().all(|(_, d)| d.is_some() && d == &defaults[0].1), "{defaults:?}");
    let cores = std::thread::available_parallelism().unwrap().get();
    let more = (cores + 1).to_string();
    let out =
        run_ok(&["bench", "--arch", "mobilenetv1_025", "--runs", "1", "--warmup", "0", "--threads", &more]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains(&format!("warning: --threads {more} is more than the")), "{stderr}");
    let out =
        run_ok(&["bench", "--arch", "mobilenetv1_025", "--runs", "1", "--warmup", "0", "--threads", "1"]);
    assert!(!String::from_utf8_lossy(&out.stderr).contains("warning"));
    expect_error(&["bench", "--arch", "mobilenetv1_025", "--threads", "1000000"], "a million threads");
}

/// A PNG given where a safetensors file goes: "not a safetensors file", naming the file.
#[test]
fn an_image_as_weights_is_not_a_safetensors_file() {
    let d = tmpdir("png-weights");
    let p = d.join("photo.png");
    std::fs::write(&p, png(1)).unwrap();
    let io = fixtures().join("mnv2_timm_w100_224_f16/io.safetensors");
    let w = fixtures().join("mnv1_timm_w025_96_f16/weights.safetensors");
    let out = d.join("out.safetensors");
    for args in [
        vec!["info", "--weights", &s(&p)],
        vec!["bench", "--weights", &s(&p)],
        vec!["run", "--weights", &s(&p), "--input", &s(&io), "--output", &s(&out)],
        vec!["run", "--weights", &s(&w), "--input", &s(&p), "--output", &s(&out)],
        vec!["classify", "--weights", &s(&p), &s(&p)],
        vec!["quantize", "--mode", "f16", "--weights", &s(&p), "--output", &s(&out)],
        vec![
            "quantize",
            "--mode",
            "int8",
            "--weights",
            &s(&w),
            "--calibration",
            &s(&p),
            "--output",
            &s(&out),
        ],
    ] {
        let e = expect_error(&args, &args.join(" "));
        assert!(e.contains("not a safetensors file (a PNG image)") && e.contains(&s(&p)), "{args:?}: {e}");
        assert!(!e.contains("header"), "{args:?}: {e}");
        assert!(!out.exists());
    }
}

/// `bench --precision` mismatches say what to do, and never suggest a mode that does not exist.
#[test]
fn bench_precision_mismatch_says_what_to_do() {
    let q = fixtures().join("q_mnv1_w025_96_int8/weights.safetensors");
    let f = fixtures().join("mnv1_timm_w025_96_f16/weights.safetensors");
    let e = expect_error(&["bench", "--weights", &s(&q), "--precision", "f32"], "f32 on int8");
    assert!(!e.contains("--mode f32"), "{e}");
    assert!(e.contains("the weights are int8"), "{e}");
    let e = expect_error(&["bench", "--weights", &s(&f), "--precision", "int8"], "int8 on float");
    assert!(e.contains("stairnet quantize --mode int8"), "{e}");
    let e = expect_error(&["bench", "--weights", &s(&f), "--precision", "fp32"], "unknown precision");
    assert!(e.contains("unknown --precision `fp32`"), "{e}");
    // An F16 state_dict is what --precision f16 names.
    run_ok(&["bench", "--weights", &s(&f), "--precision", "f16", "--runs", "1", "--warmup", "0"]);
}

/// A width name that contradicts the weights is an error naming the width found.
#[test]
fn arch_width_name_must_match_the_weights() {
    let w = fixtures().join("mnv2_timm_w100_224_f16/weights.safetensors");
    let e = expect_error(&["info", "--arch", "mobilenetv2_050", "--weights", &s(&w)], "wrong width");
    assert!(e.contains("width 1.0") && e.contains("mobilenetv2_100") && e.contains(&s(&w)), "{e}");
    let e = expect_error(&["bench", "--arch", "mobilenetv2_140", "--weights", &s(&w)], "wrong width");
    assert!(e.contains("width 1.0"), "{e}");
}

/// `info` and `bench` print the same packed-weight figure, for int8 and float files, on
/// every run; `info` names the storage format of float files.
#[test]
fn weight_figures_agree_and_info_names_the_storage_format() {
    let packed = |args: &[&str]| json_of(&run_ok(args))["weight_bytes_packed"].as_u64().unwrap();
    for case in ["q_mnv1_w025_96_int8", "mnv2_timm_w100_224_f16"] {
        let w = s(&fixtures().join(case).join("weights.safetensors"));
        let info: Vec<u64> = (0..3).map(|_| packed(&["info", "--json", "--weights", &w])).collect();
        let bench = packed(&["bench", "--json", "--runs", "1", "--warmup", "0", "--weights", &w]);
        assert!(info.iter().all(|&b| b == bench), "{case}: info {info:?} vs bench {bench}");
    }
    let format = |case: &str| {
        let w = s(&fixtures().join(case).join("weights.safetensors"));
        json_of(&run_ok(&["info", "--json", "--weights", &w]))["format"].as_str().unwrap().to_string()
    };
    assert_eq!(format("mnv2_timm_w100_224_f16"), "f16");
    assert_eq!(format("mnv2_timm_w035_64x48_b2_f32"), "f32");
    assert_eq!(format("mnv2_timm_w035_33x47_b3_c7_bf16"), "bf16");
    assert_eq!(format("q_mnv1_w025_96_int16x8"), "int16x8");
}

/// `bench --profile --json` carries the per-layer and per-kind tables.
#[test]
fn bench_profile_json_carries_the_layer_table() {
    let w = s(&fixtures().join("mnv1_timm_w025_96_f16/weights.safetensors"));
    let out = run_ok(&["bench", "--profile", "--json", "--runs", "2", "--warmup", "0", "--weights", &w]);
    assert!(out.stderr.is_empty(), "{}", String::from_utf8_lossy(&out.stderr));
    let v = json_of(&out);
    let p = &v["profile"];
    let layers = p["layers"].as_array().unwrap();
    assert!(layers.len() >= 10, "{p}");
    assert!(layers
        .iter()
        .all(|l| l["name"].is_string() && l["kind"].is_string() && l["median_ms"].is_number()));
    let sum: f64 = layers.iter().map(|l| l["median_ms"].as_f64().unwrap()).sum();
    let kinds: f64 = p["kinds"].as_array().unwrap().iter().map(|k| k["ms"].as_f64().unwrap()).sum();
    let total = p["sum_of_layer_medians_ms"].as_f64().unwrap();
    assert!((sum - total).abs() <= 1e-9 * total.max(1.0) && (kinds - total).abs() <= 1e-9 * total.max(1.0));
    assert_eq!(p["macs"], v["macs"]);
}

/// The README's table of `quantize` modes per architecture is what `quantize` does.
#[test]
fn readme_quantize_table_matches_quantize() {
    let readme = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md")).unwrap();
    let start = readme.find("| architecture | quantize modes |").expect("README has the quantize table");
    let rows: Vec<(String, Vec<String>)> = readme[start..]
        .lines()
        .skip(2)
        .take_while(|l| l.starts_with('|'))
        .map(|l| {
            let cells: Vec<&str> = l.trim_matches('|').split('|').map(str::trim).collect();
            (cells[0].to_string(), cells[1].split(", ").map(str::to_string).collect())
        })
        .collect();
    let d = tmpdir("readme-quantize");
    // The temporal model's state_dict: the backbone fixture under `backbone.` plus the head.
    let temporal = d.join("temporal.safetensors");
    joined_temporal_weights("tmp_mnv2_w035_lstm_48x40_t5_b2", &temporal);
    // One weight file per row, with a calibration tensor of its input size.
    let cases = [
        (
            "mobilenetv2",
            fixtures().join("mnv2_timm_w035_64x48_b2_f32/weights.safetensors"),
            "mnv2_timm_w035_64x48_b2_f32/io.safetensors",
        ),
        (
            "mobilenetv1_025",
            fixtures().join("mnv1_timm_w025_96_f16/weights.safetensors"),
            "q_mnv1_w025_96_int8/calibration.safetensors",
        ),
        ("mobilevit", fixtures().join("mvit_xs_64_f16/weights.safetensors"), "mvit_xs_64_f16/io.safetensors"),
        ("lstm", temporal, "mnv2_timm_w035_64x48_b2_f32/io.safetensors"),
    ];
    assert_eq!(rows.len(), cases.len(), "{rows:?}");
    for ((row, modes), (family, weights, cal)) in rows.iter().zip(cases) {
        assert!(row.contains(family), "row {row} vs {family}");
        let case = weights.file_stem().unwrap().to_string_lossy().to_string() + family;
        let w = s(&weights);
        for mode in ["f16", "dynamic-int8", "int16x8", "int8"] {
            let q = d.join(format!("{case}_{mode}.safetensors"));
            let cal = s(&fixtures().join(cal));
            let out = bin()
                .args([
                    "quantize",
                    "--mode",
                    mode,
                    "--weights",
                    &w,
                    "--calibration",
                    &cal,
                    "--output",
                    &s(&q),
                ])
                .output()
                .unwrap();
            let claimed = modes.iter().any(|m| m == mode);
            assert_eq!(
                out.status.success(),
                claimed,
                "{row} {mode}: README says {claimed}; {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
    }
}

/// RELIABILITY.md's hostile-use list: every command with absurd counts, wrong files in every
/// file argument, bad output paths and huge sizes gives one line on stderr, exit status 1
/// (2 for a malformed command line), no panic or abort, and writes nothing.
#[test]
fn hostile_use_of_every_command_is_one_line_and_writes_nothing() {
    let d = tmpdir("hostile");
    let out_dir = d.join("out");
    std::fs::create_dir_all(&out_dir).unwrap();
    let png_file = d.join("photo.png");
    std::fs::write(&png_file, png(1)).unwrap();
    let text = d.join("notes.txt");
    std::fs::write(&text, "hello\n").unwrap();
    let empty = d.join("empty.safetensors");
    std::fs::write(&empty, b"").unwrap();
    let folder = d.join("folder");
    std::fs::create_dir_all(&folder).unwrap();
    std::fs::write(folder.join("readme.md"), "no images here").unwrap();
    let missing = d.join("missing.safetensors");
    // Copies, so that a command that wrongly writes over an input cannot touch the fixtures.
    let copy = |from: &str, name: &str| {
        let to = d.join(name);
        std::fs::copy(fixtures().join(from), &to).unwrap();
        s(&to)
    };
    let w = copy("mnv1_timm_w025_96_f16/weights.safetensors", "weights.safetensors");
    let io = copy("q_mnv1_w025_96_int8/io.safetensors", "io.safetensors");
    let cal = copy("q_mnv1_w025_96_int8/calibration.safetensors", "calibration.safetensors");
    let img = s(&png_file);
    let o = s(&out_dir.join("o.safetensors"));
    let wrong_files = [s(&png_file), s(&text), s(&empty), s(&folder), s(&missing)];
    let mut cases: Vec<(String, Vec<String>)> = Vec::new();
    let mut add =
        |what: String, args: &[&str]| cases.push((what, args.iter().map(|a| a.to_string()).collect()));
    for f in &wrong_files {
        let name = Path::new(f).file_name().unwrap().to_string_lossy().to_string();
        add(format!("run --weights {name}"), &["run", "--weights", f, "--input", &io, "--output", &o]);
        add(format!("run --input {name}"), &["run", "--weights", &w, "--input", f, "--output", &o]);
        add(format!("classify --weights {name}"), &["classify", "--weights", f, &img]);
        add(format!("info --weights {name}"), &["info", "--weights", f]);
        add(format!("bench --weights {name}"), &["bench", "--weights", f, "--runs", "1"]);
        add(
            format!("quantize --weights {name}"),
            &["quantize", "--mode", "f16", "--weights", f, "--output", &o],
        );
        add(
            format!("quantize --calibration {name}"),
            &["quantize", "--mode", "int8", "--weights", &w, "--calibration", f, "--output", &o],
        );
    }
    for f in [s(&text), s(&empty), s(&folder), s(&missing), w.clone()] {
        let name = Path::new(&f).file_name().unwrap().to_string_lossy().to_string();
        add(format!("classify IMAGE={name}"), &["classify", "--weights", &w, &f]);
    }
    let dataset = d.join("dataset");
    std::fs::create_dir_all(&dataset).unwrap();
    std::fs::copy(&png_file, dataset.join("mobilenetv2_100.safetensors")).unwrap();
    add("quant-report --dataset (a PNG inside)".into(), &["quant-report", "--dataset", &s(&dataset)]);
    add("quant-report --dataset missing".into(), &["quant-report", "--dataset", &s(&missing)]);
    // Output paths: missing folder, a folder, an input of the same command.
    let no_dir = s(&d.join("no/such/dir/o.safetensors"));
    let folder_out = s(&out_dir);
    for (what, out) in [("missing folder", no_dir.as_str()), ("a folder", &folder_out)] {
        add(format!("run --output {what}"), &["run", "--weights", &w, "--input", &io, "--output", out]);
        add(
            format!("quantize --output {what}"),
            &["quantize", "--mode", "f16", "--weights", &w, "--output", out],
        );
        add(format!("quant-report --output {what}"), &["quant-report", "--output", out]);
    }
    add("run --output the input".into(), &["run", "--weights", &w, "--input", &io, "--output", &io]);
    add("run --output the weights".into(), &["run", "--weights", &w, "--input", &io, "--output", &w]);
    add(
        "quantize --output the weights".into(),
        &["quantize", "--mode", "f16", "--weights", &w, "--output", &w],
    );
    add(
        "quantize --output the calibration".into(),
        &["quantize", "--mode", "int8", "--weights", &w, "--calibration", &cal, "--output", &cal],
    );
    // Absurd counts.
    let absurd = "1000000";
    add(
        "run --threads 10^6".into(),
        &["run", "--weights", &w, "--input", &io, "--output", &o, "--threads", absurd],
    );
    add("classify --threads 10^6".into(), &["classify", "--weights", &w, &img, "--threads", absurd]);
    add("bench --threads 10^6".into(), &["bench", "--threads", absurd]);
    add(
        "quantize --threads 10^6".into(),
        &[
            "quantize",
            "--mode",
            "int8",
            "--weights",
            &w,
            "--calibration",
            &cal,
            "--output",
            &o,
            "--threads",
            absurd,
        ],
    );
    add("demo --threads 10^6".into(), &["demo", "--threads", absurd]);
    add("bench --runs 10^18".into(), &["bench", "--runs", "1000000000000000000"]);
    add("bench --runs 0".into(), &["bench", "--runs", "0"]);
    add("bench --warmup 10^18".into(), &["bench", "--warmup", "1000000000000000000"]);
    add("usage: bench --threads -1".into(), &["bench", "--threads", "-1"]);
    add("usage: info --bogus".into(), &["info", "--bogus"]);
    add("usage: run without --weights".into(), &["run", "--input", &io]);
    add("quant-report --calibration 10^9".into(), &["quant-report", "--calibration", "1000000000"]);
    add("quant-report --heldout 0".into(), &["quant-report", "--heldout", "0"]);
    add("quant-report --runs 10^12".into(), &["quant-report", "--runs", "1000000000000"]);
    add(
        "quantize --percentile 1e300".into(),
        &[
            "quantize",
            "--mode",
            "int8",
            "--weights",
            &w,
            "--calibration",
            &cal,
            "--output",
            &o,
            "--percentile",
            "1e300",
        ],
    );
    add(
        "quantize --percentile NaN".into(),
        &[
            "quantize",
            "--mode",
            "int8",
            "--weights",
            &w,
            "--calibration",
            &cal,
            "--output",
            &o,
            "--percentile",
            "NaN",
        ],
    );
    add("info --input-size 0".into(), &["info", "--weights", &w, "--input-size", "0"]);
    add("classify --input-size 0".into(), &["classify", "--weights", &w, &img, "--input-size", "0"]);
    add("bench --input-size 0".into(), &["bench", "--input-size", "0", "--runs", "1"]);

    // Huge sizes: refused by the plan's memory limit before anything is allocated.
    let cal_dir = d.join("cal");
    std::fs::create_dir_all(&cal_dir).unwrap();
    std::fs::write(cal_dir.join("one.png"), png(2)).unwrap();
    let cal_dir = s(&cal_dir);
    // (`info` describes any size without allocating it: not an error, see
    // `max_memory_refuses_a_size_before_allocating`.)
    for size in ["20000", "1000000"] {
        add(
            format!("classify --input-size {size}"),
            &["classify", "--weights", &w, &img, "--input-size", size],
        );
        add(format!("bench --input-size {size}"), &["bench", "--input-size", size, "--runs", "1"]);
        add(
            format!("quantize --input-size {size}"),
            &[
                "quantize",
                "--mode",
                "int8",
                "--weights",
                &w,
                "--calibration",
                &cal_dir,
                "--output",
                &o,
                "--input-size",
                size,
            ],
        );
    }
    let sizes: Vec<u64> = [&w, &io, &cal].iter().map(|p| std::fs::metadata(p).unwrap().len()).collect();
    let mut report = Vec::new();
    for (what, args) in &cases {
        let out = bin().args(args).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr).to_string();
        // Usage errors (malformed arguments) exit 2, the others 1; all are one line.
        let usage = what.starts_with("usage: ");
        assert!(!stderr.contains("panicked"), "{what}: {stderr}");
        assert_eq!(out.status.code(), Some(if usage { 2 } else { 1 }), "{what}: {stderr}");
        assert_eq!(stderr.trim_end().lines().count(), 1, "{what}: not one line: {stderr}");
        assert!(stderr.starts_with("stairnet: error: "), "{what}: {stderr}");
        let left: Vec<_> = std::fs::read_dir(&out_dir).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert!(left.is_empty(), "{what}: left {left:?}");
        let inputs: Vec<u64> = [&w, &io, &cal].iter().map(|p| std::fs::metadata(p).unwrap().len()).collect();
        assert_eq!(inputs, sizes, "{what}: an input file changed");
        report.push(format!("{what}: {}", stderr.trim_end().lines().next().unwrap_or_default()));
    }
    assert!(cases.len() >= 60, "{}", cases.len());
    println!("{} hostile uses, all clean:\n{}", cases.len(), report.join("\n"));
}

/// Writes the full state_dict of a temporal fixture (as `save_file(model.state_dict())`
/// would): its backbone fixture's tensors under `backbone.` (classifier dropped) and the head.
fn joined_temporal_weights(case: &str, out: &Path) {
    let read = |p: PathBuf| std::fs::read(p).unwrap();
    let head_bytes = read(fixtures().join(case).join("head.safetensors"));
    let head = safetensors::SafeTensors::deserialize(&head_bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&head_bytes).unwrap();
    let mut meta = meta.metadata().clone().unwrap_or_default();
    let backbone = meta.remove("backbone").expect("head names its backbone fixture");
    let bb_bytes = read(fixtures().join(backbone).join("weights.safetensors"));
    let bb = safetensors::SafeTensors::deserialize(&bb_bytes).unwrap();
    let mut tensors: Vec<(String, safetensors::tensor::TensorView<'_>)> = bb
        .tensors()
        .into_iter()
        .filter(|(n, _)| !n.starts_with("classifier.") && !n.starts_with("head.fc."))
        .map(|(n, t)| (format!("backbone.{n}"), t))
        .collect();
    tensors.extend(head.tensors());
    safetensors::serialize_to_file(tensors, Some(meta), out).unwrap();
}

/// `run` on a clip and `stream` over the same clip give PyTorch's logits (seq2one: the
/// whole clip; stream: the prediction after every frame, PyTorch's prefix runs).
#[test]
fn run_and_stream_a_temporal_model_match_pytorch() {
    let dir = tmpdir("temporal-run");
    let case = "tmp_mnv2_w035_lstm_48x40_t5_b2";
    let w = dir.join("w.safetensors");
    joined_temporal_weights(case, &w);
    let io = fixtures().join(case).join("io.safetensors");
    let rel = |a: &[f32], r: &[f32]| {
        let scale = r.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        a.iter().zip(r).fold(0.0f32, |m, (x, y)| m.max((x - y).abs())) / scale
    };
    let y = dir.join("y.safetensors");
    run_ok(&["run", "--weights", &s(&w), "--input", &s(&io), "--output", &s(&y)]);
    let (shape, got) = read_f32(&y, "output");
    let (wshape, want) = read_f32(&io, "output_seq2one");
    assert_eq!(shape, wshape);
    assert!(rel(&got, &want) <= 1e-4, "run: {}", rel(&got, &want));
    let ys = dir.join("ys.safetensors");
    run_ok(&["stream", "--weights", &s(&w), "--input", &s(&io), "--output", &s(&ys)]);
    let (shape, got) = read_f32(&ys, "output");
    let (wshape, want) = read_f32(&io, "output_seq2one_prefix");
    assert_eq!(shape, wshape);
    assert!(rel(&got, &want) <= 1e-4, "stream: {}", rel(&got, &want));
    // info: per-frame MACs and the stream's state.
    let out = run_ok(&["info", "--weights", &s(&w), "--json"]);
    let v = json_of(&out);
    assert_eq!(v["stream_window"], 5);
    assert_eq!(v["stream_state_bytes"], 5 * 1280 * 4);
    // A clip where an image is expected, and an image model asked to stream.
    expect_error(
        &[
            "stream",
            "--weights",
            &s(&w),
            "--input",
            &s(&fixtures().join("mnv2_timm_w100_224_f16/io.safetensors")),
            "--output",
            &s(&dir.join("bad.safetensors")),
        ],
        "stream on images",
    );
    assert!(!dir.join("bad.safetensors").exists());
    let img_w = fixtures().join("mnv2_timm_w100_224_f16/weights.safetensors");
    let e = expect_error(
        &["stream", "--weights", &s(&img_w), "--input", &s(&io), "--output", &s(&dir.join("b2.safetensors"))],
        "image model",
    );
    assert!(e.contains("not a temporal model"), "{e}");
}

#[test]
fn max_memory_refuses_a_size_before_allocating() {
    let w = fixtures().join("mnv2_timm_w100_224_f16/weights.safetensors");
    let e = expect_error(
        &["bench", "--weights", &s(&w), "--runs", "1", "--warmup", "0", "--max-memory", "8M"],
        "bench 8M",
    );
    assert!(e.contains("memory limit of 8 MiB"), "{e}");
    let out = bin().args(["bench", "--weights", &s(&w), "--max-memory", "lots"]).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "a usage error: {stderr}");
    assert!(stderr.contains("not a memory size") && stderr.trim_end().lines().count() == 1, "{stderr}");
    // info describes any size without allocating it.
    let out = run_ok(&["info", "--weights", &s(&w), "--input-size", "20000", "--json"]);
    assert!(json_of(&out)["arena_bytes"].as_u64().unwrap() > 50_000_000_000);
}
