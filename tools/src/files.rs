//! File arguments: reading weights and images with errors that name the file, and walking
//! folders of images.

use crate::cli::CliError;
use stairnet_engine::image_input::{self, DecodedImage, DetectedFormat, ImageLimits};
use stairnet_engine::weight_file::{WeightFile, WeightFileError};
use std::fmt::Display;
use std::path::{Path, PathBuf};

/// `"{path}: {e}"`, unless the message already names the path.
pub fn in_file(path: &Path, e: impl Display) -> CliError {
    let shown = path.display().to_string();
    let msg = e.to_string();
    if msg.contains(&shown) {
        CliError(msg)
    } else {
        CliError(format!("{shown}: {msg}"))
    }
}

/// What a file that failed to parse as safetensors looks like, from its first bytes.
fn looks_like(path: &Path) -> Option<String> {
    use std::io::Read;
    let mut head = [0u8; 64];
    let n = std::fs::File::open(path).and_then(|mut f| f.read(&mut head)).ok()?;
    match image_input::detect_format(&head[..n]) {
        DetectedFormat::Supported(f) => Some(format!("a {} image", f.name())),
        DetectedFormat::Unsupported(name) => Some(format!("a {name} image")),
        DetectedFormat::Unknown if n == 0 => Some("empty".into()),
        DetectedFormat::Unknown => None,
    }
}

/// Reads a safetensors file given as `--{role}`. Errors name the file; a file that is not
/// safetensors at all (an image, text, an empty file) says so, and which argument it was,
/// instead of quoting a header length.
pub fn read_weights(path: &Path, role: &str) -> Result<WeightFile, CliError> {
    WeightFile::read(path).map_err(|e| {
        let not_safetensors = matches!(
            e,
            WeightFileError::HeaderTooSmall { .. }
                | WeightFileError::HeaderTooLarge { .. }
                | WeightFileError::InvalidHeaderLength { .. }
                | WeightFileError::InvalidUtf8 { .. }
                | WeightFileError::HeaderMustStartWithBrace
        );
        match (not_safetensors, looks_like(path)) {
            (true, Some(what)) => {
                CliError(format!("--{role} {}: not a safetensors file ({what})", path.display()))
            }
            (true, None) => CliError(format!("--{role} {}: not a safetensors file ({e})", path.display())),
            _ => in_file(path, e),
        }
    })
}

/// Reads and decodes one image; errors name the file.
pub fn read_image(path: &Path, limits: &ImageLimits) -> Result<DecodedImage, CliError> {
    image_input::read_image(path, limits).map_err(|e| in_file(path, e))
}

/// Image files under `dir`, recursively, sorted by path; the second value counts the
/// regular files skipped because their first bytes are not an image. Symbolic links to
/// folders are not followed (no cycles).
pub fn walk_images(dir: &Path) -> Result<(Vec<PathBuf>, usize), CliError> {
    let mut images = Vec::new();
    let mut skipped = 0;
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let entries = std::fs::read_dir(&d).map_err(|e| in_file(&d, e))?;
        for entry in entries {
            let entry = entry.map_err(|e| in_file(&d, e))?;
            let path = entry.path();
            let kind = entry.file_type().map_err(|e| in_file(&path, e))?;
            if kind.is_dir() {
                stack.push(path);
            } else if path.is_file() {
                if looks_like(&path).is_some_and(|w| w.ends_with("image")) {
                    images.push(path);
                } else {
                    skipped += 1;
                }
            }
        }
    }
    images.sort();
    Ok((images, skipped))
}

/// "1 image", "2 images".
pub fn plural(n: usize, one: &str, many: &str) -> String {
    format!("{n} {}", if n == 1 { one } else { many })
}
