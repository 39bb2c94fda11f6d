//! The workspace's crates form no cycle, dev- and build-dependencies included: each concept has
//! one owner below everything that uses it (ARCHITECTURE.md, code map). Cargo allows a
//! dev-dependency cycle, so only this test keeps one from coming back. And the replay-buffer
//! format's owner, avp-dataset, stands apart from libtorch.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

/// Workspace crate → the workspace crates it depends on, with the kind ("normal", "dev",
/// "build") of each edge.
type Graph = BTreeMap<String, Vec<(String, String)>>;

/// `cargo metadata` of the workspace's own packages: each with its direct dependencies, ours
/// and others.
fn workspace_packages() -> Vec<serde_json::Value> {
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR")).join("../Cargo.toml");
    let out = Command::new(cargo)
        .args([
            "metadata",
            "--format-version",
            "1",
            "--no-deps",
            "--offline",
        ])
        .arg("--manifest-path")
        .arg(&manifest)
        .output()
        .expect("cargo metadata runs");
    assert!(
        out.status.success(),
        "cargo metadata failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta: serde_json::Value = serde_json::from_slice(&out.stdout).expect("metadata is JSON");
    meta["packages"].as_array().expect("packages").clone()
}

/// A package's direct dependencies as (name, kind: "normal", "dev" or "build").
fn dependencies(package: &serde_json::Value) -> impl Iterator<Item = (&str, &str)> {
    package["dependencies"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|d| Some((d["name"].as_str()?, d["kind"].as_str().unwrap_or("normal"))))
}

/// The workspace's own dependency graph, from `cargo metadata`.
fn workspace_graph() -> Graph {
    let packages = workspace_packages();
    let members: Vec<&str> = packages.iter().filter_map(|p| p["name"].as_str()).collect();
    packages
        .iter()
        .map(|p| {
            let own = p["name"].as_str().unwrap_or_default();
            let deps = dependencies(p)
                // A dev-dependency on itself only turns features on for the crate's own
                // tests (avp-protocol's `auth`): no other crate is involved.
                .filter(|(name, _)| members.contains(name) && *name != own)
                .map(|(name, kind)| (name.to_string(), kind.to_string()))
                .collect();
            (own.to_string(), deps)
        })
        .collect()
}

/// A cycle in `graph` as the path of crates around it (first = last), if there is one.
fn find_cycle(graph: &Graph) -> Option<Vec<String>> {
    fn visit(node: &str, graph: &Graph, path: &mut Vec<String>, done: &mut Vec<String>) -> bool {
        if let Some(at) = path.iter().position(|n| n == node) {
            path.drain(..at);
            path.push(node.to_string());
            return true;
        }
        if done.iter().any(|n| n == node) {
            return false;
        }
        path.push(node.to_string());
        for (dep, _) in graph.get(node).into_iter().flatten() {
            if visit(dep, graph, path, done) {
                return true;
            }
        }
        path.pop();
        done.push(node.to_string());
        false
    }
    let mut done = Vec::new();
    graph.keys().find_map(|start| {
        let mut path = Vec::new();
        visit(start, graph, &mut path, &mut done).then_some(path)
    })
}

#[test]
fn no_crate_depends_on_one_that_depends_back() {
    let graph = workspace_graph();
    // The graph is read, not empty: the emulators' two users are in it.
    for user in ["avp-host", "avp-hil"] {
        assert!(
            graph[user].iter().any(|(d, _)| d == "avp-emulators"),
            "{user} should depend on avp-emulators: {:?}",
            graph[user]
        );
    }
    assert_eq!(find_cycle(&graph), None, "a dependency cycle in {graph:#?}");
}

#[test]
fn the_emulators_stand_below_host_and_hil() {
    let graph = workspace_graph();
    for (dep, kind) in &graph["avp-emulators"] {
        assert!(
            !matches!(dep.as_str(), "avp-host" | "avp-hil"),
            "avp-emulators must not depend on {dep} ({kind})"
        );
    }
}

#[test]
fn a_dev_dependency_back_is_a_cycle() {
    let edge = |to: &str, kind: &str| (to.to_string(), kind.to_string());
    let mut graph = Graph::new();
    graph.insert("a".into(), vec![edge("b", "normal")]);
    graph.insert("b".into(), vec![edge("c", "normal")]);
    graph.insert("c".into(), vec![]);
    assert_eq!(find_cycle(&graph), None);
    graph.insert("c".into(), vec![edge("a", "dev")]);
    let cycle = find_cycle(&graph).expect("the dev edge closes a cycle");
    assert_eq!(cycle, ["a", "b", "c", "a"]);
}

#[test]
fn datasets_are_read_and_written_without_libtorch() {
    let packages = workspace_packages();
    let graph = workspace_graph();
    // avp-dataset and every crate of ours it builds on, through normal dependencies.
    let mut below = vec!["avp-dataset".to_string()];
    let mut i = 0;
    while let Some(name) = below.get(i).cloned() {
        for (dep, kind) in graph.get(&name).into_iter().flatten() {
            if kind == "normal" && !below.contains(dep) {
                below.push(dep.clone());
            }
        }
        i += 1;
    }
    for p in packages
        .iter()
        .filter(|p| below.iter().any(|b| p["name"] == **b))
    {
        for (dep, kind) in dependencies(p) {
            assert!(
                kind != "normal" || !matches!(dep, "tch" | "torch-sys"),
                "{} depends on {dep}: a dataset reader would link libtorch",
                p["name"]
            );
        }
    }
    // Training reads, collect and record write, through it.
    for user in ["avp-models", "avp-hil", "avp-host"] {
        assert!(
            graph[user]
                .iter()
                .any(|(d, k)| d == "avp-dataset" && k == "normal"),
            "{user} should depend on avp-dataset: {:?}",
            graph[user]
        );
    }
}
