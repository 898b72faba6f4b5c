//! Every binary explains itself (#34 item 5): each subcommand, argument and flag of every shipped binary has a help
//! text. The test walks each binary's `-h` tree as a user would read it.

use failrag_tests::*;
use std::process::Command;

/// The undocumented arguments and flags of `bin args… -h`, recursing into its subcommands.
fn undocumented(bin: &std::path::Path, path: &[String], found: &mut Vec<String>) {
    // `-h`: one paragraph per entry, on the entry's line or, when the texts are long, on the lines below it.
    let out = Command::new(bin).args(path).arg("-h").output().expect("runs");
    let help = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(out.status.success(), "{} {path:?} -h: {}", bin.display(), String::from_utf8_lossy(&out.stderr));
    let lines: Vec<&str> = help.lines().collect();
    let indent = |l: &str| l.len() - l.trim_start().len();
    let mut section = "";
    let mut commands = Vec::new();
    for (i, line) in lines.iter().enumerate() {
        if !line.starts_with(' ') && line.ends_with(':') {
            section = line;
            continue;
        }
        let text = line.trim();
        // Entries start at two to six spaces; their descriptions are indented to a column further right.
        if text.is_empty() || indent(line) > 6 {
            continue;
        }
        let (spec, inline) = match text.split_once("  ") {
            Some((s, d)) => (s.trim(), d.trim()),
            None => (text, ""),
        };
        let below = lines.get(i + 1).map(|n| (indent(n), n.trim())).filter(|(n, t)| *n > 6 && !t.is_empty());
        let documented =
            (!inline.is_empty() && !inline.starts_with('[')) || below.is_some_and(|(_, t)| !t.starts_with('['));
        match section {
            "Commands:" if spec != "help" => {
                commands.push(spec.to_string());
                if !documented {
                    found.push(format!("{} {} (command)", path.join(" "), spec));
                }
            }
            "Arguments:" | "Options:" if !documented => found.push(format!("{} {spec}", path.join(" "))),
            _ => {}
        }
    }
    for c in commands {
        let mut sub = path.to_vec();
        sub.push(c);
        undocumented(bin, &sub, found);
    }
}

#[test]
fn every_command_argument_and_flag_has_help() {
    let mut found = Vec::new();
    for name in [
        "failrag-agent",
        "failrag-camera-bridge",
        "failrag-watch",
        "failrag-mqtt",
        "failrag-opcua",
        "failrag-ollama-emulator",
    ] {
        let bin = binary(name).expect("built");
        let mut missing = Vec::new();
        undocumented(&bin, &[], &mut missing);
        found.extend(missing.into_iter().map(|m| format!("{name} {m}")));
    }
    assert!(found.is_empty(), "{} without help:\n{}", found.len(), found.join("\n"));
}
