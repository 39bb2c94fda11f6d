//! Every `avp` and `avp-hil` command line the Markdown files show parses with the CLIs' own clap
//! parsers, so a renamed or dropped flag fails here instead of in a reader's terminal.
//!
//! What counts as a command line:
//! - in a ```sh (or bash, shell, console, untitled) block: each line (with `\` continuations)
//!   that starts with `avp` or `avp-hil` and a subcommand, each part of a `&&`, `;` or `|` chain,
//!   and such a command in a trailing `#` comment (`# then: avp listen --port …`);
//! - outside blocks: each inline code span that starts so.
//!
//! The docs' notation: `[--opt V]` is optional (checked as given), `a|b` in one word is a choice
//! (each choice checked), `…` elides the rest. A command with `…`, and any inline span (often a
//! fragment: `avp-hil policy export-f16`), may leave required arguments out; every flag and
//! value it does show must still parse. Block commands are meant to be pasted, so they must
//! parse whole.

use std::path::{Path, PathBuf};

use clap::error::ErrorKind;
use clap::CommandFactory;

/// Placeholder words the docs use for numbers or addresses, with a value clap accepts.
/// Placeholders for strings (DIR, D.zarr, CKPT) need no entry.
const PLACEHOLDERS: &[(&str, &str)] = &[("N", "2"), ("S", "7"), ("NUC_ADDRESS", "192.0.2.1")];

#[derive(Debug, Clone, PartialEq)]
struct Found {
    /// `path:line` for the failure message.
    at: String,
    /// The command line as written (continuations joined).
    text: String,
    /// Required arguments may be missing (inline span or elided).
    partial: bool,
}

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ has a parent")
        .to_path_buf()
}

/// Every Markdown file of the repository, outside build output and hidden folders.
fn markdown_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.expect("directory entry").path())
        .collect();
    entries.sort();
    for path in entries {
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if name.starts_with('.') || name == "target" || name.ends_with(".zarr") {
            continue;
        }
        if path.is_dir() {
            markdown_files(&path, out);
        } else if name.ends_with(".md") {
            out.push(path);
        }
    }
}

/// The CLI named by a command's first word, if it is one of ours.
fn cli_for(program: &str) -> Option<clap::Command> {
    match program {
        "avp" => Some(avp_host::cli::Cli::command()),
        "avp-hil" => Some(avp_hil::cli::Cli::command()),
        _ => None,
    }
}

/// Whether `text` starts with one of our programs and one of its subcommands (so prose such as
/// "avp never enables it" in a comment is not taken for a command).
fn is_command(text: &str) -> bool {
    let mut words = text.split_whitespace();
    let (Some(program), Some(sub)) = (words.next(), words.next()) else {
        return false;
    };
    cli_for(program).is_some_and(|cli| cli.get_subcommands().any(|s| s.get_name() == sub))
}

/// The first command in `comment` (text after `#`), if any.
fn command_in_comment(comment: &str) -> Option<&str> {
    let mut start = 0;
    while let Some(i) = comment[start..].find("avp") {
        let at = start + i;
        let boundary = at == 0 || comment[..at].ends_with(char::is_whitespace);
        if boundary && is_command(&comment[at..]) {
            return Some(comment[at..].trim());
        }
        start = at + 3;
    }
    None
}

fn commands_in(path: &Path, text: &str) -> Vec<Found> {
    let mut found = Vec::new();
    let lines: Vec<&str> = text.lines().collect();
    let mut i = 0;
    // Inline spans are found per paragraph (a code span never crosses a blank line).
    let mut paragraph: Vec<(usize, &str)> = Vec::new();
    let flush = |paragraph: &mut Vec<(usize, &str)>, found: &mut Vec<Found>| {
        spans_in(path, paragraph, found);
        paragraph.clear();
    };
    while i < lines.len() {
        let line = lines[i];
        let fence = line.trim_start();
        if let Some(lang) = fence.strip_prefix("```") {
            flush(&mut paragraph, &mut found);
            let shell = matches!(lang.trim(), "" | "sh" | "bash" | "shell" | "console");
            i += 1;
            while i < lines.len() && !lines[i].trim_start().starts_with("```") {
                let first = i;
                let mut logical = lines[i].to_string();
                while logical.ends_with('\\') && i + 1 < lines.len() {
                    logical.pop();
                    i += 1;
                    logical.push(' ');
                    logical.push_str(lines[i].trim());
                }
                if shell {
                    shell_line(path, first + 1, &logical, &mut found);
                }
                i += 1;
            }
        } else if line.trim().is_empty() {
            flush(&mut paragraph, &mut found);
        } else {
            paragraph.push((i + 1, line));
        }
        i += 1;
    }
    flush(&mut paragraph, &mut found);
    found
}

fn shell_line(path: &Path, line_no: usize, line: &str, found: &mut Vec<Found>) {
    let at = format!("{}:{line_no}", path.display());
    let (code, comment) = match line.find('#') {
        Some(h) if h == 0 || line[..h].ends_with(char::is_whitespace) => {
            (&line[..h], Some(&line[h + 1..]))
        }
        _ => (line, None),
    };
    let parts = code
        .split("&&")
        .flat_map(|p| p.split(';'))
        .flat_map(|p| p.split('|').next());
    for part in parts {
        let part = part.trim();
        if is_command(part) {
            found.push(Found {
                at: at.clone(),
                text: normalise(part),
                partial: false,
            });
        }
    }
    if let Some(cmd) = comment.and_then(command_in_comment) {
        found.push(Found {
            at,
            text: normalise(cmd),
            partial: false,
        });
    }
}

fn normalise(text: &str) -> String {
    text.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// Inline code spans of one paragraph (`lines` with their numbers).
fn spans_in(path: &Path, lines: &[(usize, &str)], found: &mut Vec<Found>) {
    let mut open: Option<(usize, String)> = None;
    for &(no, line) in lines {
        for (k, piece) in line.split('`').enumerate() {
            if k > 0 {
                // A backtick: a span opens or closes here.
                open = match open.take() {
                    None => Some((no, String::new())),
                    Some((start, span)) => {
                        let span = span.trim();
                        if is_command(span) {
                            found.push(Found {
                                at: format!("{}:{start}", path.display()),
                                text: normalise(span),
                                partial: true,
                            });
                        }
                        None
                    }
                };
            }
            if let Some((_, span)) = open.as_mut() {
                span.push_str(piece);
            }
        }
        if let Some((_, span)) = open.as_mut() {
            span.push(' ');
        }
    }
}

/// The argument vectors a written command stands for (one per choice), and whether it elides.
fn expand(text: &str) -> (Vec<Vec<String>>, bool) {
    let mut elided = false;
    let mut words: Vec<Vec<String>> = Vec::new();
    for word in text.split_whitespace() {
        if word == "|" {
            break; // a pipe into another program
        }
        let word = word.trim_start_matches('[').trim_end_matches(']');
        if word == "…" || word == "..." {
            elided = true;
            continue;
        }
        if word.is_empty() {
            continue;
        }
        let choices = word
            .split('|')
            .map(|w| {
                let mut w = w.to_string();
                for (name, value) in PLACEHOLDERS {
                    if w == *name || w.starts_with(&format!("{name}:")) {
                        w = w.replacen(name, value, 1);
                    }
                }
                w
            })
            .collect();
        words.push(choices);
    }
    // The first choice everywhere, then each other choice of one word at a time.
    let base: Vec<String> = words.iter().map(|c| c[0].clone()).collect();
    let mut argvs = vec![base.clone()];
    for (k, choices) in words.iter().enumerate() {
        for c in &choices[1..] {
            let mut v = base.clone();
            v[k] = c.clone();
            argvs.push(v);
        }
    }
    (argvs, elided)
}

/// Parses one written command; the error says what clap said.
fn check(found: &Found) -> Result<(), String> {
    let (argvs, elided) = expand(&found.text);
    let partial = found.partial || elided;
    for argv in argvs {
        let cli = cli_for(&argv[0]).ok_or_else(|| format!("not our program: {}", argv[0]))?;
        match cli.try_get_matches_from(&argv) {
            Ok(_) => {}
            Err(e)
                if partial
                    && matches!(
                        e.kind(),
                        ErrorKind::MissingRequiredArgument
                            | ErrorKind::MissingSubcommand
                            | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand
                    ) => {}
            Err(e) => {
                let msg = e.to_string();
                let first = msg.lines().next().unwrap_or("").to_string();
                return Err(format!("`{}`: {first}", argv.join(" ")));
            }
        }
    }
    Ok(())
}

#[test]
fn every_documented_command_parses() {
    let root = workspace_root();
    let mut files = Vec::new();
    markdown_files(&root, &mut files);
    let mut all = Vec::new();
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        let rel = f.strip_prefix(&root).unwrap_or(f);
        all.extend(commands_in(rel, &text));
    }
    let failures: Vec<String> = all
        .iter()
        .filter_map(|f| check(f).err().map(|e| format!("{}: {e}", f.at)))
        .collect();
    assert!(
        failures.is_empty(),
        "{} of {} documented commands do not parse:\n{}",
        failures.len(),
        all.len(),
        failures.join("\n")
    );
    // The scan itself must be finding the commands: both CLIs, blocks and spans.
    let count = |program: &str, partial: bool| {
        all.iter()
            .filter(|f| f.partial == partial && f.text.split_whitespace().next() == Some(program))
            .count()
    };
    for program in ["avp", "avp-hil"] {
        assert!(
            count(program, false) >= 2,
            "few {program} block commands found"
        );
        assert!(
            count(program, true) >= 5,
            "few {program} inline commands found"
        );
    }
}

/// The checker rejects what the README once showed (`avp listen` has `--port` and `--audio`).
#[test]
fn a_flag_the_command_lacks_fails() {
    let found = |text: &str, partial| Found {
        at: "x".into(),
        text: text.into(),
        partial,
    };
    let err = check(&found("avp listen --device /dev/ttyACM0", true)).unwrap_err();
    assert!(err.contains("--device"), "{err}");
    assert!(check(&found("avp listen --port /dev/ttyACM0", false)).is_ok());
    // A choice is checked in every branch, not just the first.
    let err = check(&found("avp listen --duration 1|x", true)).unwrap_err();
    assert!(err.contains("'x'"), "{err}");
    // A pasted block command must be whole; a span may be a fragment.
    assert!(check(&found("avp-hil policy export-f16", false)).is_err());
    assert!(check(&found("avp-hil policy export-f16", true)).is_ok());
}

#[test]
fn the_scan_finds_blocks_spans_continuations_and_comments() {
    let md = "Intro `avp onsets IN.wav` and\n`avp-hil eval --task pour\n--episodes N` end.\n\n\
              ```sh\navp train --data d.zarr \\\n    --steps 4\nls | wc # then: avp listen --port p\n\
              # avp never runs here\n```\n\n```rust\navp listen --nope\n```\n";
    let got: Vec<(String, bool)> = commands_in(Path::new("x.md"), md)
        .into_iter()
        .map(|f| (f.text, f.partial))
        .collect();
    assert_eq!(
        got,
        [
            ("avp onsets IN.wav".to_string(), true),
            ("avp-hil eval --task pour --episodes N".to_string(), true),
            ("avp train --data d.zarr --steps 4".to_string(), false),
            ("avp listen --port p".to_string(), false),
        ]
    );
}
