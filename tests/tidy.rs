//! The map checked against the territory, as rust-analyzer's tidy tests do:
//! no crate depends on one that ARCHITECTURE.md's dependency rules forbid,
//! every path ARCHITECTURE.md names exists, and every crate root forbids
//! unsafe code unless it is on the list below with its reason.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn architecture() -> String {
    std::fs::read_to_string(root().join("ARCHITECTURE.md")).unwrap()
}

/// Every workspace package: its name and its manifest's directory.
fn packages() -> BTreeMap<String, PathBuf> {
    let manifest: toml::Table = std::fs::read_to_string(root().join("Cargo.toml")).unwrap().parse().unwrap();
    let members = manifest["workspace"]["members"].as_array().unwrap();
    let dirs = std::iter::once(root()).chain(members.iter().map(|m| root().join(m.as_str().unwrap())));
    dirs.map(|dir| {
        let package: toml::Table = std::fs::read_to_string(dir.join("Cargo.toml")).unwrap().parse().unwrap();
        (package["package"]["name"].as_str().unwrap().to_string(), dir)
    })
    .collect()
}

/// The crates `dir`'s package depends on to build and run (not its tests).
fn dependencies(dir: &Path) -> Vec<String> {
    let package: toml::Table = std::fs::read_to_string(dir.join("Cargo.toml")).unwrap().parse().unwrap();
    ["dependencies", "build-dependencies"]
        .iter()
        .filter_map(|section| package.get(*section).and_then(|t| t.as_table()))
        .flat_map(|table| table.keys().cloned())
        .collect()
}

/// The rows of ARCHITECTURE.md's dependency rules: a crate and the crates
/// it must not depend on.
fn rules(text: &str) -> Vec<(String, Vec<String>)> {
    let section =
        text.split("## Dependency rules").nth(1).expect("ARCHITECTURE.md has a `## Dependency rules` section");
    let names = |cell: &str| -> Vec<String> {
        cell.split(',').map(|n| n.trim().trim_matches('`').to_string()).filter(|n| !n.is_empty()).collect()
    };
    section
        .lines()
        .take_while(|line| !line.starts_with("## "))
        .filter(|line| line.starts_with("| `"))
        .map(|line| {
            let cells: Vec<&str> = line.trim_matches('|').split('|').collect();
            (names(cells[0]).remove(0), names(cells[1]))
        })
        .collect()
}

/// The dependencies of each package that break `rules`.
fn violations(rules: &[(String, Vec<String>)], deps_of: impl Fn(&str) -> Vec<String>) -> Vec<String> {
    let mut broken = Vec::new();
    for (krate, forbidden) in rules {
        for dependency in deps_of(krate) {
            if forbidden.contains(&dependency) {
                broken.push(format!("{krate} depends on {dependency}, which ARCHITECTURE.md forbids"));
            }
        }
    }
    broken
}

#[test]
fn no_crate_depends_on_one_the_architecture_forbids() {
    let packages = packages();
    let rules = rules(&architecture());
    for (krate, _) in &rules {
        assert!(packages.contains_key(krate), "ARCHITECTURE.md has a rule for {krate}, which is no package");
    }
    for name in packages.keys() {
        assert!(rules.iter().any(|(k, _)| k == name), "ARCHITECTURE.md has no dependency rule for {name}");
    }
    let broken = violations(&rules, |krate| dependencies(&packages[krate]));
    assert!(broken.is_empty(), "{broken:#?}");
}

#[test]
fn a_forbidden_dependency_is_caught() {
    let rules = rules(&architecture());
    // What the check says if the simulation took on protobuf, or actors libtorch.
    let added = |krate: &str| match krate {
        "cusgail-sim" => vec!["cusgail-proto".to_string()],
        "cusgail-actor" | "cusgail-policy" => vec!["tch".to_string()],
        _ => Vec::new(),
    };
    let broken = violations(&rules, added);
    assert_eq!(
        broken,
        [
            "cusgail-sim depends on cusgail-proto, which ARCHITECTURE.md forbids",
            "cusgail-policy depends on tch, which ARCHITECTURE.md forbids",
            "cusgail-actor depends on tch, which ARCHITECTURE.md forbids",
        ]
    );
}

/// Every file and folder name under `dir`, recursively.
fn names_under(dir: &Path, names: &mut Vec<String>) {
    for entry in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let name = entry.file_name().to_string_lossy().to_string();
        if entry.path().is_dir() {
            names_under(&entry.path(), names);
            names.push(format!("{name}/"));
        } else {
            names.push(name);
        }
    }
}

#[test]
fn every_path_named_in_the_architecture_exists() {
    let text = architecture();
    // Build outputs (`/target`, `/out`, ...) are named as what a command
    // makes, not as what the tree holds.
    let ignored: Vec<String> = std::fs::read_to_string(root().join(".gitignore"))
        .unwrap()
        .lines()
        .filter_map(|l| l.strip_prefix('/'))
        .map(|l| format!("{}/", l.trim_end_matches('/')))
        .collect();
    let top: Vec<String> = std::fs::read_dir(root())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_dir())
        .map(|e| format!("{}/", e.file_name().to_string_lossy()))
        .filter(|dir| !ignored.contains(dir))
        .collect();
    let (mut missing, mut checked) = (Vec::new(), 0);
    // The crate whose section a name appears in: `### `sim/` ...` headings.
    let mut section: Option<(String, Vec<String>)> = None;
    for line in text.lines() {
        if let Some(heading) = line.strip_prefix("### `") {
            let dir = heading.split('`').next().unwrap_or_default();
            section = top.iter().any(|t| t == dir).then(|| {
                let mut names = Vec::new();
                names_under(&root().join(dir), &mut names);
                (dir.to_string(), names)
            });
            continue;
        }
        for (k, span) in line.split('`').enumerate() {
            // Odd pieces are inside backticks.
            if k % 2 == 0 || span.contains(' ') || span.contains('*') {
                continue;
            }
            if top.iter().any(|t| span.starts_with(t.as_str())) {
                // A path from the repository's root.
                checked += 1;
                if !root().join(span.split(':').next().unwrap()).exists() {
                    missing.push(span.to_string());
                }
            } else if let Some((dir, names)) = &section
                && (span.ends_with(".rs") || span.ends_with(".proto"))
                && !span.starts_with('.')
                && !span.contains('/')
            {
                // A file named in its crate's section.
                checked += 1;
                if !names.iter().any(|n| n == span) {
                    missing.push(format!("{span} (in the section of {dir})"));
                }
            }
        }
    }
    assert!(checked > 60, "only {checked} paths found: is the parsing still right?");
    assert!(missing.is_empty(), "ARCHITECTURE.md names paths that do not exist: {missing:?}");
}

/// Crate roots that may contain unsafe code, and why.
const UNSAFE_ALLOWED: &[(&str, &str)] = &[
    ("policy/src/lib.rs", "the gemm crate's matrix-product kernel takes raw pointers (policy.rs)"),
    ("src/main.rs", "kill(2) and prctl(PR_SET_PDEATHSIG) on child processes (process.rs)"),
];

#[test]
fn every_crate_root_forbids_unsafe_code_unless_listed() {
    let mut roots = Vec::new();
    for dir in packages().values() {
        for root_file in ["src/lib.rs", "src/main.rs"] {
            let path = dir.join(root_file);
            if path.exists() {
                roots.push(path);
            }
        }
    }
    let mut lacking = Vec::new();
    for path in &roots {
        let relative = path.strip_prefix(root()).unwrap().to_string_lossy().to_string();
        let forbids = std::fs::read_to_string(path).unwrap().contains("#![forbid(unsafe_code)]");
        let allowed = UNSAFE_ALLOWED.iter().any(|(p, _)| *p == relative);
        if allowed && forbids {
            lacking.push(format!("{relative} forbids unsafe code: take it off UNSAFE_ALLOWED"));
        }
        if !allowed && !forbids {
            lacking.push(format!("{relative} lacks #![forbid(unsafe_code)]"));
        }
    }
    assert!(roots.len() >= 10, "{roots:?}");
    assert!(lacking.is_empty(), "{lacking:#?}");
}
