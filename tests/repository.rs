//! Invariants of the repository itself: shipped files name no path of the machine that built them,
//! documentation links stay inside the repository, and the layering rules of ARCHITECTURE.md that
//! a look at the sources can hold (who may know clap, the wire types, file I/O).

use cknet::checkpoint::Checkpoint;
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Files under `dir` (recursively) whose name ends with one of `exts`.
fn files(dir: &Path, exts: &[&str], out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        if path.is_dir() {
            if !name.starts_with('.') && name != "target" {
                files(&path, exts, out);
            }
        } else if exts.iter().any(|e| name.ends_with(e)) {
            out.push(path);
        }
    }
}

/// Absolute paths of a build machine: home folders, scratch and work trees.
fn machine_path(text: &str) -> Option<&'static str> {
    ["/work/", "/tmp/", "/root/", "/home/", "/Users/"]
        .into_iter()
        .find(|p| text.contains(p))
}

#[test]
fn shipped_checkpoints_and_cards_name_no_build_machine_path() {
    let mut checked = 0;
    for entry in std::fs::read_dir(root().join("models")).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "safetensors") {
            let ckpt = Checkpoint::load(&path, &candle_core::Device::Cpu).unwrap();
            let provenance = serde_json::to_string(&ckpt.provenance).unwrap();
            assert_eq!(
                machine_path(&provenance),
                None,
                "{}: {provenance}",
                path.display()
            );
            checked += 1;
        }
    }
    assert!(checked >= 3, "the three shipped models");
    let mut docs = Vec::new();
    files(&root(), &[".md", ".json", ".toml", ".yaml"], &mut docs);
    for doc in docs {
        let text = std::fs::read_to_string(&doc).unwrap();
        for (i, line) in text.lines().enumerate() {
            assert_eq!(
                machine_path(line),
                None,
                "{}:{}: {line}",
                doc.display(),
                i + 1
            );
        }
    }
}

#[test]
fn markdown_links_stay_inside_the_repository() {
    let mut docs = Vec::new();
    files(&root(), &[".md"], &mut docs);
    assert!(docs.len() >= 4);
    for doc in docs {
        let text = std::fs::read_to_string(&doc).unwrap();
        // Link targets: `](target)` of markdown links and images.
        for (at, _) in text.match_indices("](") {
            let target: String = text[at + 2..].chars().take_while(|&c| c != ')').collect();
            if target.starts_with("http") || target.starts_with('#') {
                continue;
            }
            let file = target.split('#').next().unwrap();
            let resolved = doc.parent().unwrap().join(file);
            let canonical = resolved
                .canonicalize()
                .unwrap_or_else(|_| panic!("{}: link to missing {target}", doc.display()));
            assert!(
                canonical.starts_with(root().canonicalize().unwrap()),
                "{}: {target} leaves the repository",
                doc.display()
            );
        }
        assert!(
            !text.contains("../shared"),
            "{} points outside the repository",
            doc.display()
        );
    }
}

/// The source files under `src/` that mention `needle`, relative to `src/`.
fn sources_mentioning(needle: &str) -> Vec<String> {
    let mut sources = Vec::new();
    files(&root().join("src"), &[".rs"], &mut sources);
    sources
        .iter()
        .filter(|p| std::fs::read_to_string(p).unwrap().contains(needle))
        .map(|p| {
            p.strip_prefix(root().join("src"))
                .unwrap()
                .to_string_lossy()
                .replace('\\', "/")
        })
        .collect()
}

/// ARCHITECTURE.md: the command line lives in `cli/`; library types derive no clap.
#[test]
fn only_the_command_line_knows_clap() {
    let outside: Vec<String> = sources_mentioning("clap")
        .into_iter()
        .filter(|p| !p.starts_with("cli/") && p != "main.rs")
        .collect();
    assert!(outside.is_empty(), "clap outside cli/: {outside:?}");
}

/// ARCHITECTURE.md: only `wire/`, `serve/` and the daemon's clients know the wire format, and the
/// client builds on `wire/`, not on the server.
#[test]
fn only_the_daemon_and_its_clients_know_the_wire_types() {
    let allowed = |p: &str| {
        p.starts_with("wire/")
            || p.starts_with("serve/")
            || p.starts_with("bench/")
            || p == "client.rs"
    };
    let mut users = sources_mentioning("wire::pb");
    users.extend(sources_mentioning("serve::pb"));
    assert!(users.iter().any(|p| p == "client.rs"), "{users:?}");
    let outside: Vec<&String> = users.iter().filter(|p| !allowed(p)).collect();
    assert!(outside.is_empty(), "wire types outside serve/: {outside:?}");
    let client_on_server = sources_mentioning("crate::serve");
    assert!(
        !client_on_server.iter().any(|p| p == "client.rs"),
        "client.rs depends on the server: {client_on_server:?}"
    );
}

/// ARCHITECTURE.md: the model code does no I/O.
#[test]
fn the_model_code_does_no_io() {
    let io: Vec<String> = ["std::fs", "File::", "fsio::"]
        .iter()
        .flat_map(|needle| sources_mentioning(needle))
        .filter(|p| p.starts_with("model/"))
        .collect();
    assert!(io.is_empty(), "file I/O in model/: {io:?}");
}
