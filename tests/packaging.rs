//! Cargo habits (#18): the root package builds, runs and installs the `stairnet` binary, the
//! release profile carries no debug info, and a library user can leave out the CLI and the
//! image decoders.

use std::path::Path;
use std::process::Command;

fn cargo(args: &[&str]) -> String {
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let out =
        Command::new(cargo).args(args).current_dir(env!("CARGO_MANIFEST_DIR")).output().expect("cargo runs");
    assert!(out.status.success(), "cargo {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

/// `cargo run --release`, `cargo install --path .` and `cargo uninstall stairnet` need the
/// root package to be `stairnet` with a `stairnet` bin that the default features build.
#[test]
fn the_root_package_is_stairnet_with_its_binary() {
    let meta: serde_json::Value =
        serde_json::from_str(&cargo(&["metadata", "--no-deps", "--format-version", "1", "--offline"]))
            .unwrap();
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("Cargo.toml");
    let pkg = meta["packages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| Path::new(p["manifest_path"].as_str().unwrap()) == root)
        .expect("a root package");
    assert_eq!(pkg["name"], "stairnet");
    let bins: Vec<&serde_json::Value> = pkg["targets"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|t| t["kind"].as_array().unwrap().iter().any(|k| k == "bin"))
        .collect();
    assert_eq!(bins.len(), 1, "one binary, so `cargo run` needs no --bin");
    assert_eq!(bins[0]["name"], "stairnet");
    let default: Vec<&serde_json::Value> = pkg["features"]["default"].as_array().unwrap().iter().collect();
    for f in bins[0]["required-features"].as_array().into_iter().flatten() {
        assert!(default.contains(&f), "the binary needs feature {f}, which is not default");
    }
}

/// The installed binary is not full of debug info; a separate profile keeps line tables.
#[test]
fn release_profile_has_no_debug_info() {
    let toml = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("Cargo.toml")).unwrap();
    let section = |name: &str| -> Vec<String> {
        let header = format!("[profile.{name}]");
        let start = toml.find(&header).unwrap_or_else(|| panic!("no {header}"));
        toml[start + header.len()..]
            .lines()
            .take_while(|l| !l.starts_with('['))
            .map(|l| l.split('#').next().unwrap().trim().replace(' ', ""))
            .filter(|l| !l.is_empty())
            .collect()
    };
    let release = section("release");
    assert!(
        !release.iter().any(|l| l.starts_with("debug=") && l != "debug=0" && l != "debug=false"),
        "{release:?}"
    );
    let profiling = section("profiling");
    assert!(
        profiling.contains(&"inherits=\"release\"".to_string()) && profiling.contains(&"debug=1".to_string())
    );
}

/// Without default features the facade pulls in neither the CLI's crates nor the `image`
/// decoders.
#[test]
fn without_default_features_there_is_no_cli_and_no_image_decoder() {
    let tree = cargo(&[
        "tree",
        "-p",
        "stairnet",
        "--no-default-features",
        "-e",
        "normal",
        "--prefix",
        "none",
        "--offline",
    ]);
    let names: Vec<&str> = tree.lines().filter_map(|l| l.split_whitespace().next()).collect();
    assert!(names.contains(&"stairnet-engine"), "{tree}");
    for absent in ["image", "png", "zune-jpeg", "clap", "stairnet-tools"] {
        assert!(!names.contains(&absent), "{absent} in:\n{tree}");
    }
    let full = cargo(&["tree", "-p", "stairnet", "-e", "normal", "--prefix", "none", "--offline"]);
    assert!(full.lines().any(|l| l.starts_with("image ")), "the default build decodes images:\n{full}");
}
